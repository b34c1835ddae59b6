"""Line segments and vanishing points: the classical, geometric route to a camera.

An Upright-style calibration (Lee et al., "Automatic upright adjustment of photographs"): OpenCV's
LSD finds line segments; RANSAC finds the vertical vanishing point among near-vertical segments
and up to three horizontal ones among the rest; the focal length follows from the orthogonality of
two vanishing points (two horizontal ones, or one horizontal one and the vertical one), and roll
and pitch from the direction of the vertical vanishing point. No line, no answer: the parameters
the lines cannot give are reported as failures (``None``), never guessed.

Coordinates: segments are in pixels (u right, v down); internally the image is centred on the
principal point and divided by ``s = max(W, H) / 2``. A vanishing point is a homogeneous 3-vector
``(x, y, w)`` in those units (``w = 0`` at infinity); its camera ray is ``(x, -y, f w)`` (camera y
up, docs/CONVENTIONS.md) with ``f`` the focal length in the same units.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import cv2
import numpy as np

from .camera import focal_to_vfov, vfov_to_focal

__all__ = [
    "detect_segments",
    "LineCalibration",
    "calibrate_from_lines",
    "fit_vanishing_point",
    "normalise_segments",
    "homogeneous_lines",
    "ransac_vanishing_point",
    "vanishing_ray",
    "orthogonal_focal_squared",
]

MAX_SIDE = 1024  # LSD runs on at most this long side; angles do not change with the scale
DETECTORS = ("lsd", "fld")
# The Canny thresholds of the fast line detector's edges (on 0-255 grey levels; OpenCV's
# default is 50, which misses the edges of soft photos): chosen on validation scenes
# (docs/BENCHMARKS.md, "Which detector").
FLD_CANNY = 30
_DETECTORS = threading.local()  # one detector of each kind a thread: each keeps its buffers


def _detector(kind: str):
    """A function of a grey uint8 image giving its segments as float32 rows of ``x1, y1, x2,
    y2`` (``(N, 1, 4)``, as OpenCV gives them), or None when there are none."""
    found = getattr(_DETECTORS, kind, None)
    if found is not None:
        return found
    if kind == "lsd":
        lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)
        found = lambda gray: lsd.detect(gray)[0]  # noqa: E731
    elif kind == "fld":
        if not hasattr(cv2, "ximgproc"):
            raise RuntimeError(
                "the fast line detector needs OpenCV's contrib modules (cv2.ximgproc), which "
                "another OpenCV wheel has hidden: pip uninstall -y opencv-python "
                "opencv-python-headless opencv-contrib-python-headless && pip install "
                "opencv-contrib-python-headless"
            )
        found = cv2.ximgproc.createFastLineDetector(canny_th1=FLD_CANNY, canny_th2=FLD_CANNY).detect
    else:
        raise ValueError(f"unknown line detector {kind!r} (one of {', '.join(DETECTORS)})")
    setattr(_DETECTORS, kind, found)
    return found


def detect_segments(
    image: np.ndarray,
    min_length: float = 0.03,
    max_segments: int = 500,
    max_side: int = MAX_SIDE,
    detector: str = "lsd",
) -> tuple[np.ndarray, float]:
    """Line segments ``(N, 4)`` as ``x1, y1, x2, y2`` in pixels of ``image``, longest first.

    ``detector``: ``"lsd"`` (OpenCV's LSD, von Gioi et al.: each segment validated against
    chance, the classical reference) or ``"fld"`` (OpenCV's fast line detector, Lee et al.
    2014: straight runs of Canny edges, several times faster, and it finds the edges of soft
    photos that LSD rejects). Keeps segments at least ``min_length`` of the image diagonal
    long. Returns the segments and the scale at which they were detected (1 unless the
    image's long side exceeds ``max_side``).
    """
    detect = _detector(detector)
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h, w = gray.shape
    scale = min(1.0, max_side / max(h, w))
    if scale < 1.0:
        gray = cv2.resize(gray, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    found = detect(gray)
    if found is None or not len(found):
        return np.zeros((0, 4)), scale
    seg = found.reshape(-1, 4).astype(float) / scale
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    keep = length >= min_length * math.hypot(w, h)
    seg, length = seg[keep], length[keep]
    return seg[np.argsort(-length)][:max_segments], scale


def normalise_segments(seg: np.ndarray, width: int, height: int) -> np.ndarray:
    """Segments in pixels -> centred coordinates in units of half the long side, y down."""
    s = max(width, height) / 2.0
    out = seg.astype(float).copy()
    out[:, [0, 2]] = (out[:, [0, 2]] - width / 2.0) / s
    out[:, [1, 3]] = (out[:, [1, 3]] - height / 2.0) / s
    return out


def homogeneous_lines(seg: np.ndarray) -> np.ndarray:
    """The homogeneous line ``(a, b, c)`` through each segment, ``(a, b)`` of unit length."""
    p1 = np.c_[seg[:, :2], np.ones(len(seg))]
    p2 = np.c_[seg[:, 2:], np.ones(len(seg))]
    lines = np.cross(p1, p2)
    return lines / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)


def _residuals(vps: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """``(K, N)`` sine of the angle between each segment and the ray from its midpoint to each
    vanishing point (0 when the segment points at it)."""
    mid = 0.5 * (seg[:, :2] + seg[:, 2:])
    d = seg[:, 2:] - seg[:, :2]
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    to_vp = vps[:, None, :2] - vps[:, None, 2:3] * mid[None]  # (K, N, 2)
    norm = np.linalg.norm(to_vp, axis=-1)
    cross = np.abs(to_vp[..., 0] * d[None, :, 1] - to_vp[..., 1] * d[None, :, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        r = cross / norm
    return np.where(norm > 1e-12, r, 1.0)


def fit_vanishing_point(lines: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Least-squares vanishing point of homogeneous lines: the unit ``v`` minimising
    ``sum w (l . v)^2``."""
    m = (lines * weights[:, None]).T @ lines
    v = np.linalg.eigh(m)[1][:, 0]
    return v / np.linalg.norm(v)


def ransac_vanishing_point(seg, lines, weights, candidates, rng, iters, thresh):
    """Best-supported vanishing point among ``candidates`` (indices) -> (vp, inlier mask)."""
    idx = np.flatnonzero(candidates)
    if len(idx) < 2:
        return None, np.zeros(len(seg), bool)
    pairs = rng.integers(0, len(idx), size=(iters, 2))
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    vps = np.cross(lines[idx[pairs[:, 0]]], lines[idx[pairs[:, 1]]])
    n = np.linalg.norm(vps, axis=1)
    vps = vps[n > 1e-12] / n[n > 1e-12, None]
    if not len(vps):
        return None, np.zeros(len(seg), bool)
    inl = _residuals(vps, seg[idx]) < thresh
    best = int(np.argmax(inl.astype(float) @ weights[idx]))
    mask = np.zeros(len(seg), bool)
    mask[idx[inl[best]]] = True
    vp = fit_vanishing_point(lines[mask], weights[mask])
    # Re-collect the inliers of the refined point among the candidates.
    mask = np.zeros(len(seg), bool)
    mask[idx[_residuals(vp[None], seg[idx])[0] < thresh]] = True
    return vp, mask


def vanishing_ray(vp: np.ndarray, f: float) -> np.ndarray:
    """The unit camera-frame direction (x right, y up, z forward) of a homogeneous vanishing
    point in normalised coordinates, for focal length ``f`` in the same units."""
    d = np.array([vp[0], -vp[1], f * vp[2]])
    return d / np.linalg.norm(d)


def orthogonal_focal_squared(a: np.ndarray, b: np.ndarray) -> float:
    """Focal length squared making the rays of two vanishing points orthogonal (NaN if none)."""
    den = a[2] * b[2]
    if abs(den) < 1e-9:
        return float("nan")
    f2 = -(a[0] * b[0] + a[1] * b[1]) / den
    return f2 if f2 > 0 else float("nan")


@dataclass
class LineCalibration:
    """What the lines say. Angles in radians; ``None`` where the lines cannot tell."""

    roll: float | None
    pitch: float | None
    vfov: float | None
    focal_px: float | None
    n_segments: int
    n_vertical: int = 0
    n_horizontal: list[int] = field(default_factory=list)
    reason: str | None = None  # why something is None

    @property
    def ok(self) -> bool:
        return self.roll is not None and self.pitch is not None and self.vfov is not None


def calibrate_from_lines(
    image: np.ndarray,
    seed: int = 0,
    min_inliers: int = 5,
    thresh_deg: float = 1.5,
    iters: int = 600,
    vertical_deg: float = 35.0,
    vfov_range_deg: tuple[float, float] = (10.0, 140.0),
) -> LineCalibration:
    """Roll, pitch and vertical field of view of an RGB (or grey) uint8 image from its lines."""
    h, w = image.shape[:2]
    s = max(w, h) / 2.0
    seg_px, _ = detect_segments(image)
    n = len(seg_px)
    if n < 2 * min_inliers:
        return LineCalibration(None, None, None, None, n, reason=f"only {n} line segments")
    seg = normalise_segments(seg_px, w, h)
    lines = homogeneous_lines(seg)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    rng = np.random.default_rng(seed)
    thresh = math.sin(math.radians(thresh_deg))

    angle_from_vertical = np.degrees(
        np.arctan2(np.abs(seg[:, 2] - seg[:, 0]), np.abs(seg[:, 3] - seg[:, 1]))
    )
    vz, vmask = ransac_vanishing_point(
        seg, lines, length, angle_from_vertical < vertical_deg, rng, iters, thresh
    )
    if vz is None or vmask.sum() < min_inliers:
        return LineCalibration(
            None, None, None, None, n, int(vmask.sum()), reason="no vertical vanishing point"
        )
    # Roll does not depend on the focal length: the up ray c (x, -y, f w) has c = sign(-y).
    c = 1.0 if vz[1] <= 0 else -1.0
    roll = math.atan2(-c * vz[0], -c * vz[1])

    remaining = ~vmask
    horiz, supports = [], []
    for _ in range(3):
        vp, mask = ransac_vanishing_point(seg, lines, length, remaining, rng, iters, thresh)
        if vp is None or mask.sum() < min_inliers:
            break
        horiz.append(vp)
        supports.append(float(length[mask].sum()))
        remaining &= ~mask
    lo, hi = (math.radians(a) for a in vfov_range_deg)
    f_lo, f_hi = float(vfov_to_focal(hi, h / s)), float(vfov_to_focal(lo, h / s))

    best = None
    for i in range(len(horiz)):
        for j in range(i + 1, len(horiz)):
            f2 = orthogonal_focal_squared(horiz[i], horiz[j])
            if not f_lo**2 <= f2 <= f_hi**2:
                continue
            f = math.sqrt(f2)
            # Ill-conditioned when one point is near the image centre and the other near
            # infinity (the camera looks along a wall): any focal length fits.
            off_axis = [
                math.degrees(math.acos(abs(vanishing_ray(v, f)[2]))) for v in (horiz[i], horiz[j])
            ]
            if not all(10.0 <= a <= 80.0 for a in off_axis):
                continue
            # Both must also be (nearly) orthogonal to the vertical direction.
            dz = vanishing_ray(vz, f)
            if max(
                abs(dz @ vanishing_ray(horiz[i], f)), abs(dz @ vanishing_ray(horiz[j], f))
            ) > math.sin(math.radians(6)):
                continue
            score = supports[i] + supports[j]
            if best is None or score > best[0]:
                best = (score, f)
    if best is None and abs(vz[2]) > 0.05:  # a finite vertical vp pairs with one horizontal
        for i in range(len(horiz)):
            f2 = orthogonal_focal_squared(horiz[i], vz)
            if f_lo**2 <= f2 <= f_hi**2 and (best is None or supports[i] > best[0]):
                best = (supports[i], math.sqrt(f2))
    n_h = [int(x) for x in np.round(np.array(supports) / max(length.mean(), 1e-12))]
    if best is None:
        return LineCalibration(
            roll,
            None,
            None,
            None,
            n,
            int(vmask.sum()),
            n_h,
            reason="no pair of orthogonal vanishing points for the focal length",
        )
    f = best[1]
    up = vanishing_ray(vz, f)
    if up[1] < 0:
        up = -up
    pitch = math.asin(float(np.clip(up[2], -1, 1)))
    roll = math.atan2(-up[0], up[1])
    vfov = float(focal_to_vfov(f, h / s))
    return LineCalibration(roll, pitch, vfov, f * s, n, int(vmask.sum()), n_h)
