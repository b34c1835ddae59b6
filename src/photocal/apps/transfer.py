"""Geometrically consistent object transfer (the paper's water tower): cut an object out of one
photo and paste it into another so that its perspective size is right for where it stands.

Both cameras are known (calibrated, or given) and stand at known heights above a flat ground.
The object's contact point (the lowest point of its mask) is a point on the source's ground; the
ray through its top meets the vertical through that point at the object's real height. Standing
at the target point, that height projects through the target's camera to a pixel height, and the
cut-out is scaled to it, its contact point on the target point. World frame as in
docs/CONVENTIONS.md (y up, the camera at ``(0, h, 0)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera
from .insert import ground_point

__all__ = ["TransferResult", "transfer_object", "object_extent", "mask_from_box", "mismatch"]

UP = np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True)
class TransferResult:
    image: np.ndarray  # uint8 RGB, the target's size
    mask: np.ndarray  # float32 coverage of the pasted object in [0, 1]
    contact_px: tuple[float, float]  # where its contact point landed in the target
    height_px: float  # its pixel height there
    height_m: float  # its real height, from the source
    distance_m: float  # from the target camera to the contact point (ground distance)


def mask_from_box(image: np.ndarray, box: tuple[int, int, int, int], iterations: int = 5):
    """An object mask from a box ``(x0, y0, x1, y1)`` around it, refined by OpenCV's GrabCut."""
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    h, w = image.shape[:2]
    if not (x0 < x1 and y0 < y1):
        raise ValueError(f"box {box} is empty: give X0,Y0,X1,Y1 with X0 < X1 and Y0 < Y1")
    if not (0 <= x0 and x1 <= w and 0 <= y0 and y1 <= h):
        raise ValueError(f"box {box} does not lie inside the {w}x{h} image")
    if (x1 - x0) * (y1 - y0) == w * h:
        raise ValueError(
            f"box {box} covers the whole {w}x{h} image: GrabCut learns the background from "
            "outside the box; draw it tighter around the object, or give a mask"
        )
    mask = np.zeros((h, w), np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(image[..., ::-1].copy(), mask, (x0, y0, x1 - x0, y1 - y0), bgd, fgd,
                iterations, cv2.GC_INIT_WITH_RECT)  # fmt: skip
    return np.isin(mask, (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.float32)


def _contact_and_top(mask: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    """The mask's contact point (middle of its lowest row) and top (middle of its highest)."""
    rows = np.flatnonzero((mask > 0.5).any(1))
    if len(rows) == 0:
        raise ValueError(
            "the object mask is empty (from a box: draw it tighter around the object, or give "
            "a mask)"
        )
    bottom, top = int(rows[-1]), int(rows[0])
    xb = np.flatnonzero(mask[bottom] > 0.5).mean()
    xt = np.flatnonzero(mask[top] > 0.5).mean()
    # pixel edges: the object touches the ground at the bottom edge of its lowest row
    return (float(xb) + 0.5, bottom + 1.0), (float(xt) + 0.5, float(top))


def object_extent(camera: Camera, mask: np.ndarray, camera_height: float, ends=None):
    """``(ground point, real height in metres)`` of the object a mask covers in a photo seen by
    ``camera`` at ``camera_height`` above the ground (``ends``: the mask's contact point and
    top, where the caller has them)."""
    (xb, yb), (xt, yt) = ends or _contact_and_top(mask)
    g = ground_point(camera, xb, min(yb, camera.height), camera_height)
    c = np.array([0.0, camera_height, 0.0])
    ray = camera.pixels_to_world(np.array([[xt, yt]]))[0]
    # the point of the vertical through g nearest the top's ray: g + t up
    a = np.array([[UP @ UP, -(UP @ ray)], [UP @ ray, -(ray @ ray)]])
    b = np.array([(c - g) @ UP, (c - g) @ ray])
    t, _ = np.linalg.solve(a, b)
    if not t > 0:
        raise ValueError("the object's top does not lie above its contact point")
    return g, float(t)


def _pixel_height(camera: Camera, point: np.ndarray, height: float, camera_height: float):
    c = np.array([0.0, camera_height, 0.0])
    px = camera.world_to_pixels(np.stack([point - c, point + height * UP - c]))
    return px, float(np.linalg.norm(px[0] - px[1]))


def mismatch(source: Camera, target: Camera) -> float:
    """Percent of people who would notice the source's perspective in the target (the
    perceptual measure with the target as the truth)."""
    from ..perceptual import perceptual_sensitivity

    cam = lambda c: (math.degrees(c.vfov), math.degrees(c.pitch), math.degrees(c.roll))  # noqa: E731
    return float(perceptual_sensitivity(cam(target), cam(source)))


def transfer_object(
    source: np.ndarray,
    source_camera: Camera,
    mask: np.ndarray,
    target: np.ndarray,
    target_camera: Camera,
    at: tuple[float, float] | None = None,
    source_camera_height: float = 1.6,
    target_camera_height: float = 1.6,
    blend: str = "alpha",
    shadow: float = 0.35,
) -> TransferResult:
    """Paste the object ``mask`` covers in ``source`` into ``target`` standing at pixel ``at``
    (default: the source's relative x, at the row where it keeps its source size).

    ``blend`` is "alpha" (feathered edges) or "poisson" (``cv2.seamlessClone``); ``shadow``
    darkens the ground under the contact point (0: none)."""
    if blend not in ("alpha", "poisson"):
        raise ValueError(f"blend must be 'alpha' or 'poisson', got {blend!r}")
    mask = np.asarray(mask, np.float32)
    if mask.shape != source.shape[:2]:
        raise ValueError(f"the mask is {mask.shape[::-1]}, the source {source.shape[1::-1]}")
    sh, sw = source.shape[:2]
    th, tw = target.shape[:2]
    if (source_camera.width, source_camera.height) != (sw, sh):
        source_camera = source_camera.scaled(sw, sh)
    if (target_camera.width, target_camera.height) != (tw, th):
        target_camera = target_camera.scaled(tw, th)
    ends = _contact_and_top(mask)
    (xb, yb), (_, yt) = ends
    _, height = object_extent(source_camera, mask, source_camera_height, ends)
    src_px = yb - yt
    if at is None:
        at = (xb / sw * tw, _row_keeping_size(target_camera, xb / sw * tw, height,
                                              target_camera_height, src_px))  # fmt: skip
    g = ground_point(target_camera, float(at[0]), float(at[1]), target_camera_height)
    (base, top), px_height = _pixel_height(target_camera, g, height, target_camera_height)
    scale = px_height / src_px
    # the cut-out, scaled about its contact point, moved to the target point
    m = np.array([[scale, 0.0, base[0] - scale * xb], [0.0, scale, base[1] - scale * yb]])
    warped = cv2.warpAffine(source, m, (tw, th), flags=cv2.INTER_LINEAR)
    alpha = cv2.warpAffine(mask, m, (tw, th), flags=cv2.INTER_LINEAR)
    if not (alpha > 0.5).any():
        raise ValueError(f"the object at ({at[0]:g}, {at[1]:g}) falls outside the target")
    feather = max(0.6, 0.004 * max(th, tw))
    soft = cv2.GaussianBlur(alpha, (0, 0), feather)
    soft = np.minimum(soft, np.clip(alpha * 2.0, 0.0, 1.0))  # feather inwards only
    out = target.astype(np.float32)
    if shadow > 0:
        out *= 1.0 - shadow * _contact_shadow(alpha, base, th, tw)[..., None]
    if blend == "poisson":
        inside = (alpha > 0.5).astype(np.uint8) * 255
        ys, xs = np.nonzero(inside)
        centre = (int((xs.min() + xs.max() + 1) // 2), int((ys.min() + ys.max() + 1) // 2))
        pasted = cv2.seamlessClone(warped, np.clip(out, 0, 255).astype(np.uint8), inside,
                                   centre, cv2.NORMAL_CLONE)  # fmt: skip
        image = pasted
    else:
        image = np.clip(soft[..., None] * warped + (1 - soft[..., None]) * out + 0.5, 0, 255)
        image = image.astype(np.uint8)
    distance = float(np.hypot(g[0], g[2]))
    return TransferResult(
        image, alpha, (float(base[0]), float(base[1])), px_height, height, distance
    )


def _row_keeping_size(camera, x, height, camera_height, src_px) -> float:
    """The row below the horizon where an object ``height`` tall standing at column ``x`` is
    ``src_px`` pixels tall (the nearest row to the bottom if it is never that small)."""
    hi = camera.height - 1e-3
    ends = camera.horizon_endpoints()
    horizon = float(np.interp(x, [ends[0][0], ends[1][0]], [ends[0][1], ends[1][1]]))
    lo = max(0.0, horizon) + 1.0
    if lo >= hi:
        raise ValueError("the target shows no ground to stand the object on")

    def size(y):
        g = ground_point(camera, x, y, camera_height)
        return _pixel_height(camera, g, height, camera_height)[1]

    if size(hi) < src_px:
        return hi
    for _ in range(50):  # the nearer the ground point, the taller: bisect
        mid = 0.5 * (lo + hi)
        try:
            s = size(mid)
        except ValueError:  # too close to the horizon to place
            lo = mid
            continue
        lo, hi = (mid, hi) if s < src_px else (lo, mid)
    return hi


def _contact_shadow(alpha: np.ndarray, base, th: int, tw: int) -> np.ndarray:
    """A soft elliptic shadow under the contact point, as wide as the object's footprint."""
    cols = np.flatnonzero((alpha > 0.5).any(0))
    width = max(2.0, float(cols[-1] - cols[0] + 1)) if len(cols) else 2.0
    yy, xx = np.mgrid[0:th, 0:tw].astype(np.float32)
    d = ((xx - base[0]) / (0.6 * width)) ** 2 + ((yy - base[1]) / (0.12 * width)) ** 2
    return np.exp(-2.0 * d) * (1.0 - np.clip(alpha, 0.0, 1.0))
