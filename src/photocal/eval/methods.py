"""Calibration methods behind one adapter, so ``photocal evaluate`` can put them side by side.

A method turns image paths into predictions ``{"vfov_deg", "pitch_deg", "roll_deg"}`` (``None``
for a parameter it could not estimate: a failure, scored as an infinite error) plus an optional
``"error"`` text. Built in: ``photocal`` (the default pipeline, line refinement included),
``photocal-raw`` (the network alone), ``constant`` (the training set's mean camera) and ``vp``
(line segments and vanishing points). Users add theirs with an entry point
in the ``photocal.methods`` group naming a :class:`Method` subclass (or a factory taking the same
keyword arguments)::

    [project.entry-points."photocal.methods"]
    mymethod = "mypackage.calib:MyMethod"
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

from ..registry import sha256_file

__all__ = ["Method", "available_methods", "make_method"]

PARAMS = ("vfov_deg", "pitch_deg", "roll_deg")


def _failure(message: str) -> dict:
    return {**dict.fromkeys(PARAMS), "error": message}


class Method:
    """Base class. Subclasses set ``name`` and implement :meth:`predict_one` (or ``predict``)."""

    name = "method"
    batch_size = 1

    def fingerprint(self) -> str:
        """Changes whenever the method's answers would: cached predictions are then redone."""
        return self.name

    def predict_one(self, path: Path) -> dict:
        raise NotImplementedError

    def predict(self, paths: Sequence[Path]) -> list[dict]:
        out = []
        for p in paths:
            try:
                out.append(self.predict_one(p))
            except ValueError as exc:  # unreadable image etc.: this one fails, the rest go on
                out.append(_failure(str(exc)))
        return out


def _file_digest(path: Path) -> str:
    return sha256_file(Path(path))[:16]


class PhotocalMethod(Method):
    """The shipped calibrator (or ``model``), exactly as ``photocal calibrate`` runs it."""

    name = "photocal"
    batch_size = 16
    refine = True

    def __init__(self, model: str | None = None, **_):
        from ..calibrator import Calibrator, model_file

        self.model_path = model_file(model)
        self.calib = Calibrator.load(self.model_path, refine=self.refine)

    def fingerprint(self) -> str:
        from .. import refine

        code = _file_digest(Path(refine.__file__)) if self.refine else "-"
        return (
            f"{self.name}:{_file_digest(self.model_path)}:tta={self.calib.flip_tta}:refine={code}"
        )

    def predict(self, paths):
        try:
            ests = self.calib.calibrate_batch(paths)
        except ValueError:  # one bad image in the batch: redo it one by one
            return super().predict(paths)
        return [
            {
                "vfov_deg": e.vfov_deg,
                "pitch_deg": e.pitch_deg,
                "roll_deg": e.roll_deg,
                **({"error": "; ".join(e.warnings)} if e.pitch_deg is None else {}),
            }
            for e in ests
        ]

    def predict_one(self, path):
        e = self.calib.calibrate(path)
        return {"vfov_deg": e.vfov_deg, "pitch_deg": e.pitch_deg, "roll_deg": e.roll_deg}


class PhotocalRawMethod(PhotocalMethod):
    """The network alone (``photocal calibrate --no-refine``)."""

    name = "photocal-raw"
    refine = False


class ConstantMethod(Method):
    """Always the same camera: the training split's mean (stored with the model), or ``camera``
    given as ``(vfov_deg, pitch_deg, roll_deg)``."""

    name = "constant"

    def __init__(self, model: str | None = None, constant: Sequence[float] | None = None, **_):
        if constant is None:
            from ..calibrator import model_file
            from ..runtime import read_checkpoint_info

            info = read_checkpoint_info(model_file(model))
            cam = info.get("train_mean_camera")
            if not cam:
                raise ValueError(
                    "the model does not record its training set's mean camera; "
                    "give the constant camera with --constant VFOV,PITCH,ROLL"
                )
            constant = (cam["vfov_deg"], cam["pitch_deg"], cam["roll_deg"])
        self.camera = dict(zip(PARAMS, (float(c) for c in constant)))

    def fingerprint(self) -> str:
        return f"{self.name}:{self.camera}"

    def predict_one(self, path):
        from ..imageio import check_image_file

        check_image_file(Path(path))
        return dict(self.camera)


class VanishingPointMethod(Method):
    """Upright-style geometry: LSD segments, vertical and horizontal vanishing points."""

    name = "vp"

    def __init__(self, **_):
        pass

    def fingerprint(self) -> str:
        return f"{self.name}:1"

    def predict_one(self, path):
        from ..imageio import read_rgb
        from ..lines import calibrate_from_lines

        res = calibrate_from_lines(read_rgb(path))

        def deg(v):
            return None if v is None else math.degrees(v)

        out = {"vfov_deg": deg(res.vfov), "pitch_deg": deg(res.pitch), "roll_deg": deg(res.roll)}
        if res.reason:
            out["error"] = res.reason
        return out


BUILTIN: dict[str, Callable[..., Method]] = {
    "photocal": PhotocalMethod,
    "photocal-raw": PhotocalRawMethod,
    "constant": ConstantMethod,
    "vp": VanishingPointMethod,
}


def available_methods() -> dict[str, Callable[..., Method]]:
    """Built-in methods plus those registered under the ``photocal.methods`` entry point."""
    from importlib.metadata import entry_points

    found = dict(BUILTIN)
    for ep in entry_points(group="photocal.methods"):
        found.setdefault(ep.name, ep)
    return found


def make_method(name: str, **options) -> Method:
    methods = available_methods()
    if name not in methods:
        raise ValueError(f"unknown method {name!r}; available: {', '.join(sorted(methods))}")
    factory = methods[name]
    if hasattr(factory, "load"):  # an entry point
        factory = factory.load()
    method = factory(**options)
    if not getattr(method, "name", None) or method.name == Method.name:
        method.name = name
    return method
