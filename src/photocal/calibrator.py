"""The public calibration API.

>>> from photocal import Calibrator
>>> calib = Calibrator.load()  # the shipped default model
>>> est = calib.calibrate(example_photo_path())  # a path, PIL image or RGB array
>>> 45 < est.vfov_deg < 65 and 0 < est.pitch_deg < 15  # the example: 55, 8 degrees
True
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .bins import Bins
from .camera import (
    Camera,
    check_given,
    focal_to_vfov,
    rho_to_pitch,
    vfov_to_focal,
)
from .decode import decode_distributions
from .exif import EXIF_FOCAL_REL_STD, exif_prior
from .imageio import open_photo

__all__ = [
    "Calibrator",
    "CameraEstimate",
    "LoadedImage",
    "default_model_path",
    "example_photo_path",
    "model_file",
]

# The network's (calibrated) pitch sigma above which the pitch is flagged, for a checkpoint
# that does not carry its own (``low_confidence_pitch_std_deg``, fitted by ``photocal model
# fit-uncertainty`` on steep crops of the validation panoramas). Each model's sigmas differ,
# so a threshold belongs to its checkpoint.
LOW_CONFIDENCE_PITCH_STD_DEG = 9.0
REFINE_HEIGHT = 480  # pixels of height the line refinement decodes (JPEG draft)
WIDE_VFOV = math.radians(95.0)
UNCERTAIN_VFOV_DEG = 10.0  # a reported vFoV sigma above this is said in words
MIN_SIDE = 32  # pixels: a smaller image holds no camera to speak of


BACKENDS = ("torch", "onnx")


UNCALIBRATED = (
    "its sigmas are not calibrated ('photocal model fit-uncertainty' fits them): +-1 sigma "
    "need not hold the truth 68 % of the time"
)


def sigmas_calibrated(info: Mapping) -> bool:
    """Whether a checkpoint's ``info`` calibrates its sigmas; one without (a new training run,
    a pair) reports them raw."""
    return bool(info.get("uncertainty_scale") or info.get("uncertainty_floor_deg"))


def check_min_side(width: int, height: int, name: str, task: str = "calibrate") -> None:
    """ValueError naming ``name`` when a ``width x height`` image is under ``MIN_SIDE``."""
    if min(width, height) < MIN_SIDE:
        raise ValueError(
            f"{name}: {width}x{height} px is too small to {task} (the short side needs at "
            f"least {MIN_SIDE} px)"
        )


def default_model_path(backend: str = "torch") -> Path:
    """The shipped model: its safetensors checkpoint, or the same network exported to ONNX."""
    suffix = {"torch": "safetensors", "onnx": "onnx"}[backend]
    return Path(__file__).parent / "models" / f"default.{suffix}"


def model_file(path: str | Path | None = None) -> Path:
    """The file a model runs from: ``path`` itself, or the shipped model's file on the backend
    it runs on by default (ONNX Runtime), so that what is named in a record (a catalogue's or
    an evaluation's digest) is what calibrated."""
    return Path(path) if path is not None else default_model_path(default_backend(None))


def default_backend(path: str | Path | None = None) -> str:
    """The backend a model runs on unless one is named: PyTorch for a ``.safetensors``
    checkpoint, ONNX Runtime (a core dependency, and about five times faster for the network,
    docs/BENCHMARKS.md) for the shipped model and any ``.onnx`` file."""
    return "torch" if path is not None and Path(path).suffix == ".safetensors" else "onnx"


def example_photo_path() -> Path:
    """The bundled example: a 800x600 crop of a CC0 panorama held out from training (Blender's
    'courtyard' world, Poly Haven), vfov 55, pitch 8, roll -4 degrees."""
    return Path(__file__).parent / "assets" / "example.jpg"


@dataclass(frozen=True)
class CameraEstimate:
    """A camera estimated from one image, with its uncertainty and where it came from; a value.

    Angles in radians, lengths in pixels of the image (its original size). ``pitch`` (and the
    horizon) are ``None`` when the horizon lies beyond what the network can express (camera
    pointing far up or down); ``warnings`` says why. Each stage of the calibrator (network,
    priors, refinement) returns a new estimate (:meth:`replace`); the geometry (focal length,
    K, R, horizon) is :class:`photocal.Camera`'s.
    """

    width: int
    height: int
    vfov: float
    pitch: float | None
    roll: float
    vfov_std: float
    pitch_std: float | None
    roll_std: float
    rho: float
    warnings: tuple[str, ...] = ()
    distributions: Mapping[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)
    path: str | None = None
    vfov_source: str = "network"
    # The model of the lines that changed the network's answer (``photocal.refine.MODELS``:
    # "manhattan", "atlanta", "horizon") or None; the JSON says it in ``fusion``.
    refined_by: str | None = field(default=None, repr=False)
    # The fusion's choice and its support: {"model": ..., "inliers": segments on its vanishing
    # points}; "network" and 0 when the lines lost or were not looked at.
    fusion: Mapping = field(default_factory=lambda: {"model": "network", "inliers": 0})

    def replace(self, **changes) -> CameraEstimate:
        """A copy with ``changes`` (field names as above)."""
        return dataclasses.replace(self, **changes)

    def warned(self, *messages: str) -> CameraEstimate:
        """A copy with ``messages`` added to its warnings."""
        return self.replace(warnings=(*self.warnings, *messages))

    @property
    def refined(self) -> bool:
        return self.refined_by is not None

    @property
    def focal_px(self) -> float:
        return float(vfov_to_focal(self.vfov, self.height))

    @property
    def vfov_deg(self) -> float:
        return math.degrees(self.vfov)

    @property
    def pitch_deg(self) -> float | None:
        return None if self.pitch is None else math.degrees(self.pitch)

    @property
    def roll_deg(self) -> float:
        return math.degrees(self.roll)

    @property
    def camera(self) -> Camera | None:
        """The estimate as a :class:`photocal.Camera` (None without a pitch)."""
        if self.pitch is None:
            return None
        return Camera(self.width, self.height, self.focal_px, self.pitch, self.roll)

    @property
    def horizon_offset(self) -> float | None:
        """Signed distance of the horizon from the centre in image heights, > 0 above."""
        cam = self.camera
        return None if cam is None else cam.horizon_offset

    def horizon_endpoints(self):
        """``((0, v_left), (width, v_right))`` in pixels, or None."""
        cam = self.camera
        if cam is None or abs(math.cos(self.roll)) < 1e-6:
            return None
        (x0, y0), (x1, y1) = cam.horizon_endpoints()
        return (float(x0), float(y0)), (float(x1), float(y1))

    @classmethod
    def from_json(cls, row: Mapping) -> CameraEstimate:
        """The estimate back from its :meth:`to_json` object (without the distributions).

        >>> est = CameraEstimate(640, 480, 1.0, 0.1, 0.02, 0.05, 0.02, 0.01, -0.3, path="a.jpg")
        >>> back = CameraEstimate.from_json(est.to_json())
        >>> [round(v, 4) for v in (back.vfov, back.pitch, back.roll, back.roll_std)]
        [1.0, 0.1, 0.02, 0.01]
        >>> back.to_json()["horizon_left_px"] == est.to_json()["horizon_left_px"]
        True
        """

        def rad(key):
            return None if row.get(key) is None else math.radians(row[key])

        return cls(
            int(row["width"]),
            int(row["height"]),
            rad("vfov_deg"),
            rad("pitch_deg"),
            rad("roll_deg"),
            rad("vfov_std_deg"),
            rad("pitch_std_deg"),
            rad("roll_std_deg"),
            2.0 * row["horizon_offset"] if row.get("horizon_offset") is not None else 0.0,
            tuple(row.get("warnings", ())),
            path=row.get("path"),
            vfov_source=row.get("vfov_source", "network"),
            refined_by=None
            if row.get("fusion", {}).get("model", "network") == "network"
            else row["fusion"]["model"],
            fusion=dict(row.get("fusion", {"model": "network", "inliers": 0})),
        )

    def to_json(self) -> dict:
        """The JSON object of docs/CONVENTIONS.md (degrees at the edge, never NaN)."""
        ends = self.horizon_endpoints()
        cam = self.camera
        f = self.focal_px
        k = [[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]]
        return {
            "path": self.path,
            "width": self.width,
            "height": self.height,
            "vfov_deg": round(self.vfov_deg, 4),
            "pitch_deg": None if self.pitch is None else round(self.pitch_deg, 4),
            "roll_deg": round(self.roll_deg, 4),
            "focal_px": round(f, 3),
            "horizon_offset": None if cam is None else round(cam.horizon_offset, 5),
            "horizon_left_px": None if ends is None else [round(v, 2) for v in ends[0]],
            "horizon_right_px": None if ends is None else [round(v, 2) for v in ends[1]],
            "K": k,
            "R": None if cam is None else np.round(cam.R, 6).tolist(),
            "vfov_std_deg": round(math.degrees(self.vfov_std), 4),
            "pitch_std_deg": None
            if self.pitch_std is None
            else round(math.degrees(self.pitch_std), 4),
            "roll_std_deg": round(math.degrees(self.roll_std), 4),
            "vfov_source": self.vfov_source,
            "refined": self.refined,
            "fusion": dict(self.fusion),
            "warnings": list(self.warnings),
        }


@dataclass(frozen=True)
class LoadedImage:
    """An input ready for the network: its pixels (uint8 RGB, possibly decoded smaller than the
    file), the file's own size, the EXIF field of view where usable, and what loading noted."""

    pixels: np.ndarray
    width: int
    height: int
    exif_vfov: float | None = None
    path: str | None = None
    notes: tuple[str, ...] = ()


def _gaussian_on_bins(bins: Bins, mean: float, sigma: float) -> np.ndarray:
    p = np.exp(-0.5 * ((bins.centers - mean) / sigma) ** 2) * np.diff(bins.edges)
    return p / p.sum() if p.sum() > 0 else np.full(bins.n, 1.0 / bins.n)


class Calibrator:
    """Loads a checkpoint and estimates cameras from images."""

    def __init__(
        self,
        model,
        bins: dict[str, Bins],
        preprocess,
        info: dict | None = None,
        device="cpu",
        flip_tta: bool = True,
        refine: bool = True,
    ):
        from .runtime import TorchNet

        # ``model``: a CalibrationNet (kept as .model, e.g. for photocal explain) or a runtime
        # network callable (photocal.runtime.OnnxNet)
        self.model = model if hasattr(model, "state_dict") else None
        self.net = TorchNet(model, device) if self.model is not None else model
        self.bins, self.preprocess = bins, preprocess
        self.info, self.flip_tta = info or {}, flip_tta
        self.refine = refine
        # The sigma calibration making +-1 sigma hold the truth 68 % of the time, per source of
        # the answer ("network" or a model of the lines; "refined": the pooled fit a model
        # without its own falls back to) and parameter: a scale on the raw sigma and degrees
        # added in quadrature (photocal.eval.uncertainty, stored in the checkpoint).
        self.std_scale = (info or {}).get("uncertainty_scale", {})
        self.std_floor = (info or {}).get("uncertainty_floor_deg", {})
        # A calibrated pitch sigma above this (radians) earns the "low confidence" warning.
        self.low_confidence_pitch_std = math.radians(
            float((info or {}).get("low_confidence_pitch_std_deg", LOW_CONFIDENCE_PITCH_STD_DEG))
        )
        psi = bins["psi"].edges
        if flip_tta and not np.allclose(psi, -psi[::-1]):
            raise ValueError("mirror averaging needs slope bins symmetric about zero")

    @property
    def sigmas_calibrated(self) -> bool:
        """Whether its checkpoint calibrates the sigmas (else they are reported raw)."""
        return sigmas_calibrated(self.info)

    @classmethod
    def load(
        cls,
        path: str | Path | None = None,
        device: str = "cpu",
        flip_tta: bool = True,
        refine: bool = True,
        backend: str | None = None,
        threads: int = 0,
    ) -> Calibrator:
        """The shipped default model, a ``.safetensors`` checkpoint from ``photocal train`` or an
        ``.onnx`` export (``photocal model export-onnx``).

        ``refine`` (default) fits the estimate to the image's lines where it has enough of them
        (``photocal.refine``); ``False`` gives the network alone. ``backend`` "torch" or "onnx"
        (ONNX Runtime, no torch needed); by default a ``.safetensors`` checkpoint runs on
        PyTorch, the shipped model and an ``.onnx`` path on ONNX Runtime (``default_backend``).
        ``threads`` caps ONNX Runtime's threads (0: its default, every core).
        """
        if backend is not None and backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if path is not None and Path(path).suffix == ".pt":
            raise ValueError(
                f"{path}: a training run's state, not a model: give the run's best.safetensors"
            )
        if path is not None and Path(path).suffix == ".onnx":
            if backend == "torch":
                raise ValueError(f"{path}: an ONNX model runs on the onnx backend")
            backend = "onnx"
        backend = backend or default_backend(path)
        if backend == "onnx":
            from .runtime import load_onnx

            if path is not None and Path(path).suffix != ".onnx":
                raise ValueError(
                    f"{path}: the onnx backend runs .onnx models (photocal model export-onnx)"
                )
            net, bins, pre, info = load_onnx(path or default_model_path("onnx"), threads=threads)
            return cls(net, bins, pre, info, device, flip_tta, refine)
        from .extras import require

        require(
            "torch",
            "running on PyTorch (a .safetensors checkpoint, or --backend torch; an ONNX export "
            "runs without it: --backend onnx)",
        )
        from .model import load_checkpoint

        model, bins, pre, info = load_checkpoint(path or default_model_path(), device)
        return cls(model, bins, pre, info, device, flip_tta, refine)

    # ------------------------------------------------------------------ inputs
    def _load(self, image, refine: bool | None = None) -> LoadedImage:
        """A path, PIL image or uint8 RGB array -> :class:`LoadedImage` (too small: ValueError),
        a file decoded at the resolution ``refine`` (default: the calibrator's) needs."""
        loaded = self._read(image, self.refine if refine is None else refine)
        check_min_side(loaded.width, loaded.height, loaded.path or "image")
        return loaded

    def _read(self, image, refine: bool) -> LoadedImage:
        if isinstance(image, np.ndarray):
            if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
                raise ValueError(
                    f"expected an (H, W, 3) uint8 RGB array, got {image.shape} {image.dtype}"
                )
            return LoadedImage(image, image.shape[1], image.shape[0])
        if hasattr(image, "convert") and hasattr(image, "size"):  # a PIL image
            arr = np.asarray(image.convert("RGB"))
            return LoadedImage(arr, arr.shape[1], arr.shape[0])
        path = image if isinstance(image, (bytes, bytearray)) else Path(image)
        # The network needs little resolution; line refinement wants a few hundred pixels.
        target = REFINE_HEIGHT if refine else 4 * self.preprocess.effective_height
        pil, (w, h), exif = open_photo(path, draft_height=target, with_exif=True)
        exif_v, note = exif_prior(exif, w, h)
        name = None if isinstance(path, (bytes, bytearray)) else str(path)
        return LoadedImage(np.asarray(pil), w, h, exif_v, name, (note,) if note else ())

    # ------------------------------------------------------------------ inference
    def predict_distributions(self, images: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
        """uint8 RGB images -> softmax distributions ``{head: (B, n)}``.

        With ``flip_tta`` (default) each image is also seen mirrored; the mirrored slope
        distribution is reversed (the psi bins are symmetric, a mirror negates the roll) and the
        two predictions are averaged (what it gains: docs/BENCHMARKS.md, "Speed and memory").
        """
        batch = np.stack([self.preprocess(im) for im in images])
        if self.flip_tta:
            batch = np.concatenate([batch, batch[..., ::-1]])
        probs = self.net.probabilities(np.ascontiguousarray(batch))
        if self.flip_tta:
            n = len(images)
            probs = {
                k: 0.5 * (p[:n] + (p[n:, ::-1] if k == "psi" else p[n:])) for k, p in probs.items()
            }
        return probs

    def calibrate(
        self,
        image,
        use_exif: bool = True,
        vfov: float | None = None,
        focal_px: float | None = None,
        roll: float | None = None,
        pitch: float | None = None,
        refine: bool | None = None,
    ) -> CameraEstimate:
        """One image (path, file bytes, PIL image or uint8 RGB array) -> :class:`CameraEstimate`.

        ``use_exif`` (default) takes the focal length from the photo's EXIF as a prior (sigma
        2 % of it; the lines may move it within that) where the file is consistent with it
        (``photocal.exif.exif_prior``), with a warning where it is not used or where the
        network's belief puts it beyond 3 sigma (the photo may be cropped, or its EXIF wrong);
        ``vfov`` (radians) or ``focal_px`` fix the field of view; ``roll`` / ``pitch`` (radians,
        e.g. gravity from a phone's IMU) fix those. What is fixed constrains the rest through
        the line refinement. ``refine`` overrides the calibrator's setting for this call.
        """
        return self.calibrate_batch(
            [image],
            use_exif=use_exif,
            vfov=vfov,
            focal_px=focal_px,
            roll=roll,
            pitch=pitch,
            refine=refine,
        )[0]

    def calibrate_json(
        self,
        image,
        path: str | None = None,
        use_exif: bool = True,
        vfov_deg: float | None = None,
        focal_px: float | None = None,
        roll_deg: float | None = None,
        pitch_deg: float | None = None,
        refine: bool | None = None,
    ) -> dict:
        """One image -> the JSON object of ``photocal calibrate --json`` (angles given in
        degrees, as at the edges), its ``path`` set to ``path``; a bad image gives
        ``{"path", "error"}`` instead of raising, the error naming ``path`` where one is given
        (the file's bytes are otherwise just "image")."""
        try:
            est = self.calibrate(
                image,
                use_exif=use_exif,
                vfov=math.radians(vfov_deg) if vfov_deg else None,
                focal_px=focal_px,
                roll=math.radians(roll_deg) if roll_deg is not None else None,
                pitch=math.radians(pitch_deg) if pitch_deg is not None else None,
                refine=refine,
            )
        except ValueError as exc:
            message = str(exc)
            if message.startswith("image: "):
                message = (f"{path}: " if path else "") + message[len("image: ") :]
            return {"path": path, "error": message}
        return {**est.to_json(), "path": path}

    def calibrate_batch(
        self,
        images: Iterable,
        use_exif: bool = True,
        vfov: float | None = None,
        focal_px: float | None = None,
        roll: float | None = None,
        pitch: float | None = None,
        refine: bool | None = None,
    ) -> list[CameraEstimate]:
        refine = self.refine if refine is None else refine
        check_given(vfov=vfov, focal_px=focal_px, roll=roll, pitch=pitch)
        loaded = [self._load(im, refine) for im in images]
        if not loaded:
            return []
        probs = self.predict_distributions([x.pixels for x in loaded])
        out = []
        for i, image in enumerate(loaded):
            p = {k: v[i : i + 1] for k, v in probs.items()}
            given = vfov if focal_px is None else float(focal_to_vfov(focal_px, image.height))
            if given is not None:
                est = self._estimate(p, image, float(given), 0.0, "given")
            else:
                est = self._estimate(p, image)  # the network alone
                if use_exif and image.exif_vfov is not None:  # decoded again with EXIF's
                    est = self._estimate(p, image, *self._exif_prior(est, image))
            if roll is not None:
                est = est.replace(roll=float(roll), roll_std=0.0)
            if pitch is not None:  # a given pitch stands even where the horizon cannot
                est = est.replace(pitch=float(pitch), pitch_std=0.0)
            if refine and est.pitch is not None:
                est = self._refined(
                    est,
                    image.pixels,
                    fixed_vfov=est.vfov_source == "given",
                    fixed_roll=roll is not None,
                    fixed_pitch=pitch is not None,
                )
            if math.degrees(est.vfov_std) > UNCERTAIN_VFOV_DEG:
                est = est.warned(f"field of view uncertain: ±{math.degrees(est.vfov_std):.0f}°")
            out.append(est)
        return out

    def _exif_prior(self, net: CameraEstimate, image: LoadedImage):
        """(vfov, sigma, "exif", notes) of the EXIF field of view, with a note where the
        network's estimate ``net`` puts it beyond 3 sigma — in log focal length, where a crop
        is a factor (sigma_log_f = sigma_vfov / sin(vfov)): 3 sigma of vFoV reach from a wide
        answer to any telephoto value and end short of a few degrees wider."""
        exif_v = image.exif_vfov
        notes = ()
        log_ratio = math.log(math.tan(net.vfov / 2) / math.tan(exif_v / 2))
        if abs(log_ratio) > 3 * net.vfov_std / math.sin(net.vfov):
            notes = (
                f"the EXIF field of view ({math.degrees(exif_v):.1f}°) is beyond 3σ of what "
                f"the photo shows ({net.vfov_deg:.0f}° ± {math.degrees(net.vfov_std):.0f}°): "
                "the photo may be cropped (or its EXIF wrong)",
            )
        # sigma of the focal length 2 %: d vfov = sin(vfov) d log f
        return exif_v, EXIF_FOCAL_REL_STD * math.sin(exif_v), "exif", notes

    def sigma_calibration(self, source: str) -> tuple[dict, dict]:
        """The checkpoint's sigma calibration for a source of the answer ("network" or a model
        of the lines): ``({parameter: scale}, {parameter: floor_deg})``, the reported sigma
        being ``hypot(scale * raw, floor)``. A model of the lines without its own values takes
        the pooled "refined" ones; a parameter missing from either keeps its raw sigma."""

        def values(table: dict) -> dict:
            if source in table or source == "network":
                return table.get(source, {})
            return table.get("refined", {})

        return values(self.std_scale), values(self.std_floor)

    def _calibrated_std(self, source: str, **stds) -> dict:
        """``{name_std: sigma}`` as reported (:meth:`sigma_calibration`); None (no pitch) and 0
        (a given parameter) stay as they are."""
        scale, floor = self.sigma_calibration(source)
        return {
            f"{k}_std": math.hypot(sd * scale.get(k, 1.0), math.radians(floor.get(k, 0.0)))
            if sd
            else sd
            for k, sd in stds.items()
        }

    def _refined(
        self,
        est: CameraEstimate,
        image: np.ndarray,
        fixed_vfov: bool,
        fixed_roll: bool,
        fixed_pitch: bool,
    ) -> CameraEstimate:
        """The estimate fused with the image's lines (``photocal.refine``)."""
        from .refine import Belief, refine_camera

        belief = Belief.from_distributions(est.distributions, self.bins)
        if est.vfov_source == "exif":
            belief = belief.with_vfov(est.vfov, est.vfov_std)
        r = refine_camera(
            image,
            belief,
            est.roll,
            est.pitch,
            est.vfov,
            fix_vfov=fixed_vfov,
            fix_roll=fixed_roll,
            fix_pitch=fixed_pitch,
        )
        fusion = {"model": r.model, "inliers": r.inliers}
        if not r.refined:
            return est.replace(fusion=fusion)
        stds = self._calibrated_std(r.model, roll=r.roll_std, pitch=r.pitch_std, vfov=r.vfov_std)
        if est.vfov_source == "exif":  # the calibration is the lines' focal error; this is EXIF's
            stds["vfov_std"] = r.vfov_std
        source = est.vfov_source
        if r.focal_from_lines and source == "network":
            source = "lines"
        return est.replace(
            roll=r.roll,
            pitch=r.pitch,
            vfov=r.vfov,
            refined_by=r.model,
            fusion=fusion,
            vfov_source=source,
            **stds,
        )

    def _estimate(
        self,
        probs,
        image: LoadedImage,
        prior: float | None = None,
        prior_std: float = 0.0,
        source: str = "network",
        notes: tuple[str, ...] = (),
    ) -> CameraEstimate:
        """The camera the distributions say (with ``prior``, a known field of view, in place of
        the network's), its calibrated sigmas and the warnings they earn."""
        w, h = image.width, image.height
        warnings = [*image.notes, *notes]
        if prior is not None:
            if not 0 < prior < math.pi:
                raise ValueError(f"field of view prior {math.degrees(prior):g} deg is impossible")
            probs = dict(probs)
            probs["vfov"] = _gaussian_on_bins(self.bins["vfov"], prior, max(prior_std, 1e-3))[None]
        d = decode_distributions(probs, self.bins)
        vfov = float(prior) if prior is not None else float(d["vfov"][0])
        pitch_std = float(d["pitch_std"][0])
        pitch = float(rho_to_pitch(d["rho"][0], vfov))
        if bool(d["rho_saturated"][0]):
            side = "up" if d["rho"][0] < 0 else "down"
            warnings.append(
                f"the horizon lies far outside the image (camera pointing far {side}):"
                " pitch cannot be estimated from the horizon"
            )
            pitch, pitch_std = None, None
        if vfov > WIDE_VFOV:
            warnings.append(
                "very wide field of view: the lens may be strongly distorted "
                "(fisheye), where the pinhole model does not hold"
            )
        aspect = w / h
        if not 1 / 2.4 <= aspect <= 2.4:
            warnings.append(
                f"unusual aspect ratio {aspect:.2f}: the photo looks cropped or "
                "stitched, so its principal point may not be at the centre"
            )
        stds = self._calibrated_std(
            "network",
            roll=float(d["roll_std"][0]),
            pitch=pitch_std,
            vfov=float(d["vfov_std"][0]),
        )
        if prior is not None:  # given or EXIF: its own sigma, not the network's
            stds["vfov_std"] = prior_std
        if stds["pitch_std"] is not None and stds["pitch_std"] > self.low_confidence_pitch_std:
            alone = math.degrees(stds["pitch_std"])
            warnings.append(
                f"low confidence in pitch (the network's alone ±{alone:.0f}°, before the "
                "lines): the camera may point far up or down, beyond what the "
                "horizon model can express, or the photo be turned on its side or upside down"
            )
        return CameraEstimate(
            width=w,
            height=h,
            vfov=vfov,
            pitch=pitch,
            roll=float(d["roll"][0]),
            rho=float(d["rho"][0]),
            warnings=tuple(warnings),
            distributions={k: v[0] for k, v in probs.items()},
            path=image.path,
            vfov_source=source,
            **stds,
        )
