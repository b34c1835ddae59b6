"""Image pairs for the perception study (the paper's section 4.1).

For photos with known cameras (a labelled folder), objects are inserted twice: with the true
camera and with a distorted one (pitch +-U[1, 30] deg, roll +-U[0.5, 20] deg, vFoV +-U[5, 55] deg;
one parameter, or several). Under the distorted camera each object is moved and scaled so that it
appears at the same image location and size; each object is turned randomly about its vertical
axis; several objects go into each image. A share of the pairs are sentinels: distortions nobody
attentive misses (roll 25-35 deg and pitch 20-30 deg off), used to screen participants.

OUT/manifest.jsonl holds one line per pair with every parameter (and the measured object
positions and sizes in both images); OUT/images/ the composites. Pair ``i`` is drawn from its own
seed, so the set is reproducible, and a rerun only makes the pairs still missing.
"""

from __future__ import annotations

import itertools
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..camera import Camera

__all__ = ["PairConfig", "make_pairs", "distort", "matching_height"]

OBJECTS = ("sphere", "cone", "rocket", "barrel", "tower", "bunny", "cow")


@dataclass
class PairConfig:
    n: int = 200
    seed: int = 0
    size: tuple[int, int] = (480, 360)  # width, height of the study images
    spp: int = 16
    denoise: bool = True  # Intel Open Image Denoise on each render (pyoidn)
    objects_per_image: int = 2
    sentinel_every: int = 10  # every 10th pair is a sentinel
    single_share: float = 0.42  # share of pairs with one distorted parameter (paper: 4319/10266)
    camera_height: float = 1.6
    objects: tuple[str, ...] = field(default_factory=lambda: OBJECTS)
    # An object must stand at least this tall in the study image to be judged (pixels).
    min_object_px: int = 24
    min_sentinel_object_px: int = 40

    def to_json(self) -> dict:
        d = asdict(self)
        d["size"], d["objects"] = list(self.size), list(self.objects)
        return d


def distort(
    truth: tuple[float, float, float],
    rng: np.random.Generator,
    which: list[str],
    sentinel: bool = False,
) -> tuple[float, float, float]:
    """A distorted ``(vfov, pitch, roll)`` (degrees) changing the parameters in ``which``."""
    v, p, r = truth
    sign = lambda: rng.choice((-1.0, 1.0))  # noqa: E731
    if sentinel:
        return (
            v,
            float(np.clip(p + sign() * rng.uniform(20, 30), -80, 80)),
            r + sign() * rng.uniform(25, 35),
        )
    for _ in range(100):
        dv = sign() * rng.uniform(5, 55) if "vfov" in which else 0.0
        dp = sign() * rng.uniform(1, 30) if "pitch" in which else 0.0
        dr = sign() * rng.uniform(0.5, 20) if "roll" in which else 0.0
        if 5 <= v + dv <= 150 and abs(p + dp) < 80:
            return v + dv, p + dp, r + dr
    raise ValueError(f"cannot distort camera {truth}")


def _projected(
    camera: Camera, x: float, y: float, vertices: np.ndarray, yaw_deg: float, camera_height: float
) -> np.ndarray:
    """``(N, 2)`` pixels of an object's vertices (metres, standing on y = 0) placed at pixel
    ``(x, y)`` and turned ``yaw_deg`` about the vertical as
    :func:`~photocal.apps.insert.insert_object` places it."""
    from ..apps.insert import ground_point
    from ..spherical import yaw_matrix  # Mitsuba's rotate about +y, the same turn

    p = ground_point(camera, x, y, camera_height)
    turn = yaw_matrix(math.radians(yaw_deg))
    return camera.world_to_pixels(vertices @ turn.T + p - np.array([0.0, camera_height, 0.0]))


def _box_height(uv: np.ndarray) -> float:
    """The vertical extent of projected vertices: a triangle's projection lies within its
    corners', so this is the silhouette's."""
    return float(uv[:, 1].max() - uv[:, 1].min())


def _drawn_height(uv: np.ndarray, supersample: int = 4) -> float:
    """Rows (px) where an object covers more than half a pixel, the height of its rendered
    mask (``_bbox``): the convex hull of its projected vertices ``uv``, rasterised at
    ``supersample`` times the resolution (within a pixel of the render for the meshes
    shipped)."""
    origin = np.floor(uv.min(0)) - 1
    size = (np.ceil(uv.max(0)) + 1 - origin).astype(int)
    k = supersample
    canvas = np.zeros((size[1] * k, size[0] * k), np.uint8)
    outline = cv2.convexHull(np.round((uv - origin) * k * 4).astype(np.int32))
    cv2.fillConvexPoly(canvas, outline, 1, lineType=cv2.LINE_8, shift=2)
    cover = canvas.reshape(size[1], k, size[0], k).mean((1, 3))
    rows = np.flatnonzero(cover.max(1) > 0.5)
    return float(rows.max() + 1 - rows.min()) if len(rows) else 0.0


def _matching_factor(height, truth: Camera, distorted: Camera, iterations: int) -> float:
    """The scale ``k`` of an object for which ``height(distorted, k)`` (px) is what
    ``height(truth, 1)`` is: the silhouette's height is nearly proportional to the object's,
    so a few proportional corrections settle it."""
    target, k = height(truth, 1.0), 1.0
    for _ in range(iterations):
        got = height(distorted, k)
        if got <= 0 or target <= 0:
            break
        k *= target / got
    return k


def matching_height(
    truth: Camera,
    distorted: Camera,
    x: float,
    y: float,
    mesh,
    yaw_deg: float,
    camera_height: float = 1.6,
) -> float:
    """Height (m) of ``mesh`` under ``distorted`` whose silhouette at ``(x, y)`` is as tall in
    the image as that of the mesh, at its own height, under ``truth``."""
    hull = np.asarray(mesh.convex_hull.vertices)

    def drawn(camera, k):
        return _drawn_height(_projected(camera, x, y, k * hull, yaw_deg, camera_height))

    return _matching_factor(drawn, truth, distorted, 3) * float(mesh.extents[1])


def _matching_scale(
    truth: Camera, distorted: Camera, x: float, y: float, vertices, yaw_deg, camera_height
) -> float:
    """The factor on ``vertices`` that makes the object's extent under ``distorted`` what it
    is, unscaled, under ``truth`` (the quick, geometric form of :func:`matching_height`)."""

    def extent(camera, k):
        return _box_height(_projected(camera, x, y, k * vertices, yaw_deg, camera_height))

    return _matching_factor(extent, truth, distorted, 4)


def _bbox(mask: np.ndarray) -> dict:
    ys, xs = np.nonzero(mask > 0.5)
    if not len(ys):
        return {"visible": False}
    return {
        "visible": True,
        "bottom": float(ys.max() + 1),
        "top": float(ys.min()),
        "centre_x": float(xs.mean() + 0.5),
        "height_px": float(ys.max() + 1 - ys.min()),
    }


def _make_pair(
    i: int,
    record: dict,
    folder: Path,
    out: Path,
    cfg: PairConfig,
    meshes_by_name: dict,
    attempt: int = 0,
) -> dict:
    from ..apps.insert import ground_point, insert_object
    from ..imageio import read_rgb, write_image

    rng = np.random.default_rng([cfg.seed, i] + ([attempt] if attempt else []))
    w, h = cfg.size
    photo = cv2.resize(read_rgb(folder / record["file"]), (w, h), interpolation=cv2.INTER_AREA)
    truth = (record["vfov_deg"], record["pitch_deg"], record["roll_deg"])
    sentinel = cfg.sentinel_every > 0 and i % cfg.sentinel_every == cfg.sentinel_every - 1
    params = ["vfov", "pitch", "roll"]
    if sentinel:
        which = ["pitch", "roll"]
    elif rng.random() < cfg.single_share:
        which = [params[rng.integers(3)]]
    else:
        which = [p for p in params if rng.random() < 0.6] or params[:]
        if len(which) == 1:
            which.append(next(p for p in params if p not in which))
    cam_t = Camera.from_vfov(w, h, *(math.radians(a) for a in truth))
    names = [str(rng.choice(list(cfg.objects))) for _ in range(cfg.objects_per_image)]
    meshes = [meshes_by_name[n].copy() for n in names]
    hulls = [np.asarray(m.convex_hull.vertices) for m in meshes]
    yaws = [float(rng.uniform(0, 360)) for _ in meshes]
    min_px = cfg.min_sentinel_object_px if sentinel else cfg.min_object_px

    def fits(uv: np.ndarray) -> None:
        """The whole silhouette (projected vertices ``uv``) in the picture, a margin left, and
        tall enough to judge."""
        box = np.r_[uv.min(0), uv.max(0)]
        if not (0.03 * h < box[1] and 0.02 * w < box[0] and box[2] < 0.98 * w and box[3] < h):
            raise ValueError("object leaves the image")
        if box[3] - box[1] < 1.05 * min_px:
            raise ValueError("object too small to judge")

    scales = (1.0, 0.7, 0.5, 0.35)  # smaller where a big one would not fit
    nowhere = f"{record['file']}: no ground visible where an object fits, tall enough to judge"

    def stands(cam: Camera, x: float, y: float, hull: np.ndarray, yaw: float) -> None:
        """An object (its hull) standing at pixel ``(x, y)`` under ``cam``: on ground near
        enough, and fitting the picture (``ValueError`` otherwise)."""
        p = ground_point(cam, x, y, cfg.camera_height)
        if np.hypot(p[0], p[2]) > 40:
            raise ValueError("too far")
        fits(_projected(cam, x, y, hull, yaw, cfg.camera_height))

    def fits_truth(x: float, y: float, scale: float) -> bool:
        try:
            stands(cam_t, x, y, scale * hulls[0], yaws[0])
        except ValueError:
            return False
        return True

    # The distorted camera only adds conditions: where the first object fits nowhere under the
    # true camera (a grid of the spots drawn below), no distortion drawn again will help.
    grid = itertools.product(
        np.linspace(0.12 * w, 0.88 * w, 33), np.linspace(0.55 * h, 0.95 * h, 17), scales
    )
    if not any(fits_truth(x, y, s) for x, y, s in grid):
        raise ValueError(nowhere + ", under the true camera")
    best = (None, [])
    for _ in range(50):
        est = distort(truth, rng, which, sentinel)
        cam_d = Camera.from_vfov(w, h, *(math.radians(a) for a in est))
        spots = []
        for _ in range(200):  # ground points below the horizon of both cameras
            x, y = rng.uniform(0.12 * w, 0.88 * w), rng.uniform(0.55 * h, 0.95 * h)
            k, yaw = len(spots), yaws[len(spots)]
            for scale in scales:
                try:
                    hull = scale * hulls[k]
                    stands(cam_t, x, y, hull, yaw)
                    matched = hull * _matching_scale(
                        cam_t, cam_d, x, y, hull, yaw, cfg.camera_height
                    )
                    stands(cam_d, x, y, matched, yaw)
                except ValueError:
                    continue
                if all(abs(x - sx) > 0.2 * w for sx, _, _ in spots):
                    spots.append((x, y, scale))
                break
            if len(spots) == cfg.objects_per_image:
                break
        if len(spots) > len(best[1]):
            best = (est, spots)
        if len(spots) == cfg.objects_per_image:
            break
    est, spots = best  # fewer objects where the ground leaves no room for all of them
    if not spots:
        raise ValueError(nowhere + ", under both cameras")
    names, meshes = names[: len(spots)], meshes[: len(spots)]
    objects = []
    img_t, img_d = photo, photo
    for (x, y, scale), name, mesh, yaw in zip(spots, names, meshes, yaws, strict=False):
        mesh = mesh.copy().apply_scale(scale)
        height = float(mesh.extents[1])
        h_d = matching_height(cam_t, cam_d, x, y, mesh, yaw, cfg.camera_height)
        rt = insert_object(img_t, cam_t, (x, y), mesh, cfg.camera_height, yaw, spp=cfg.spp,
                           seed=i, denoise=cfg.denoise)  # fmt: skip
        rd = insert_object(
            img_d,
            cam_d,
            (x, y),
            mesh.copy().apply_scale(h_d / height),
            cfg.camera_height,
            yaw,
            spp=cfg.spp,
            seed=i,
            denoise=cfg.denoise,
        )
        img_t, img_d = rt.image, rd.image
        for mask in (rt.mask, rd.mask):
            box = _bbox(mask)
            edge = max(mask[0].max(), mask[-1].max(), mask[:, 0].max(), mask[:, -1].max())
            if not box["visible"] or box["height_px"] < min_px or edge > 0.5:
                raise ValueError(
                    f"{record['file']}: an object would be under {min_px} px tall or run off "
                    "the frame"
                )
        objects.append(
            {
                "mesh": name,
                "x": x,
                "y": y,
                "yaw_deg": yaw,
                "height_m": height,
                "distorted_height_m": h_d,
                "truth_mask": _bbox(rt.mask),
                "distorted_mask": _bbox(rd.mask),
            }
        )
    (out / "images").mkdir(parents=True, exist_ok=True)
    files = {
        "truth_file": f"images/{i:05d}_truth.jpg",
        "distorted_file": f"images/{i:05d}_distorted.jpg",
    }
    write_image(out / files["truth_file"], img_t)
    write_image(out / files["distorted_file"], img_d)
    return {
        "pair_id": i,
        "source": record["file"],
        "scene": record.get("scene"),
        "truth": dict(zip(("vfov_deg", "pitch_deg", "roll_deg"), truth)),
        "distorted": dict(zip(("vfov_deg", "pitch_deg", "roll_deg"), est)),
        "distorted_params": which,
        "sentinel": sentinel,
        "objects": objects,
        **files,
    }


def make_pairs(
    folder: str | Path, out: str | Path, cfg: PairConfig | None = None, progress: bool = True
) -> list[dict]:
    """Make (or finish making) the study pairs; returns the manifest records."""
    from tqdm import tqdm

    from ..data.labels import load_labels

    cfg = cfg or PairConfig()
    folder, out = Path(folder), Path(out)
    records = load_labels(folder, ignore=out)
    from ..apps.meshes import load_mesh

    # Loaded once (a mesh that is not at hand fails here, not in pair 37).
    meshes_by_name = {name: load_mesh(name) for name in cfg.objects}
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.json"
    if cfg_path.exists():
        # pair i depends on the seed and i alone, so a set may grow; anything else is another set
        saved, now = json.loads(cfg_path.read_text()), cfg.to_json()
        differ = sorted(k for k in saved.keys() | now.keys() if saved.get(k) != now.get(k))
        if differ == ["n"] and now["n"] > saved["n"]:
            differ = []
        if differ:
            raise ValueError(
                f"{out}: holds pairs made with another configuration ({', '.join(differ)}; a "
                "set may only grow in n); choose a new folder"
            )
    cfg_path.write_text(json.dumps(cfg.to_json(), indent=1) + "\n")
    manifest = out / "manifest.jsonl"
    done = {}
    if manifest.exists():
        for line in manifest.read_text().splitlines():
            try:
                d = json.loads(line)
            except json.JSONDecodeError:
                continue
            if (out / d["truth_file"]).exists() and (out / d["distorted_file"]).exists():
                done[d["pair_id"]] = d
    todo = [i for i in range(cfg.n) if i not in done]
    failures = []
    with open(manifest, "a") as f:
        for i in tqdm(todo, desc="pairs", unit="pair", disable=not progress, file=sys.stderr):
            d, errors = None, []
            for attempt in range(10):  # a photo without ground in view: draw another photo
                pick = np.random.default_rng([cfg.seed, i, 1, attempt]).integers(len(records))
                try:
                    d = _make_pair(i, records[int(pick)], folder, out, cfg, meshes_by_name, attempt)
                    break
                except ValueError as exc:
                    errors.append(str(exc))
            if d is None:
                failures.append(f"pair {i}: {errors[-1]}")
                continue
            done[i] = d
            f.write(json.dumps(d) + "\n")
            f.flush()
    for msg in failures:
        print(f"photocal: skipped {msg}", file=sys.stderr)
    return [done[i] for i in sorted(done)]
