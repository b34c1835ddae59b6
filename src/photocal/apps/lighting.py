"""Lighting for an inserted object taken from the photo it stands in.

The photo, in linear light and at its own exposure, is reprojected onto the sphere of
directions with its estimated camera (the directions it sees); the directions it does not see
are filled with the mean colour of each band of elevation it does see, above the horizon from
its sky and below from its ground (the nearest band it sees where it sees none), softly joined
at the seam. A dominant light — the sun or a lamp — is looked for among the photo's clipped
highlights: a compact saturated region, whose direction the camera gives. Clipping hides how
bright it really is, so a small disc is added there whose light on a horizontal surface is
``sun_ratio`` times the rest of the environment's, which gives the object a shadow that falls
the right way. A light the photo cannot see (behind the camera, outside the frame) cannot be
found: the object is then lit by the reprojected photo and the bands alone, softly.

What the photo shows of the ground where the object stands sets how much light there is: its
pixel is its albedo times the light falling on it over pi, the albedo taken as
``GROUND_ALBEDO``. The reprojected photo alone misjudges that light — its highlights are
clipped, a lamp or the sun is brighter than any pixel can say, what lights the object's visible
side is behind the camera — so the whole environment, with its light in view, is scaled to
give the ground its pixel. A ground far paler or darker than that (snow, fresh asphalt) gives
an object too bright or too dark.

The environment is in photocal's panorama convention with the camera facing longitude 0 (pass
``envmap_yaw=0`` to :func:`photocal.apps.insert.insert_object`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera
from ..colour import LUMINANCE, display_decode
from ..spherical import direction, equirect_grid, lonlat

__all__ = [
    "PhotoLight",
    "environment_from_photo",
    "ground_patch",
    "shadow_direction",
    "upward_irradiance",
]

CLIPPED = 0.985  # display value at or above which a pixel is taken as saturated
MIN_LIGHT = 2e-4  # a saturated region under this share of the frame is a glint, not a light
ROUND = 0.65  # the least share of its bounding box a light's saturated core fills
HALO = 0.9  # display value of the bright region around a light ...
HALO_SIZE = 4.0  # ... which is at most this many times the light's saturated core
# The albedo taken for the ground (fresh asphalt about 0.05, worn 0.12, grass 0.25, concrete
# 0.3-0.4); chosen among 0.1-0.4 ranges and 0.15 / 0.2 / 0.25 on validation crops.
GROUND_ALBEDO = 0.15
MAX_SCALE = 32.0  # the most the ground's pixel may scale the photo's own light, either way


@dataclass(frozen=True)
class PhotoLight:
    """What :func:`environment_from_photo` found: the environment (float32, linear light,
    ``(H, 2H, 3)``), the share of directions the photo sees, and the dominant light's direction
    (a world unit vector; None when the photo shows none)."""

    envmap: np.ndarray
    seen_share: float
    light: np.ndarray | None
    light_pixels: int = 0

    @property
    def light_elevation_deg(self) -> float | None:
        return None if self.light is None else math.degrees(math.asin(float(self.light[1])))

    @property
    def light_azimuth_deg(self) -> float | None:
        return None if self.light is None else math.degrees(float(lonlat(self.light)[0]))


def _band_fill(values: np.ndarray, seen: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Per row of the panorama, the mean of the seen pixels; rows that see nothing take the
    nearest row of their own hemisphere that does (``upper``: rows above the horizon)."""
    h = values.shape[0]
    counts = seen.sum(1)
    means = np.where(
        counts[:, None] > 0,
        (values * seen[..., None]).sum(1) / np.maximum(counts, 1)[:, None],
        np.nan,
    )
    out = np.empty((h, 3), np.float32)
    for half in (upper, ~upper):
        rows = np.flatnonzero(half)
        have = rows[counts[rows] > 0]
        for r in rows:
            if len(have):
                out[r] = means[have[np.argmin(np.abs(have - r))]]
            else:
                out[r] = np.nan
    return out


def environment_from_photo(
    image: np.ndarray,
    camera: Camera,
    width: int = 512,
    sun_ratio: float = 1.0,
    sun_radius_deg: float = 1.5,
    ground_at: tuple[float, float] | None = None,
    ground_albedo: float = GROUND_ALBEDO,
) -> PhotoLight:
    """An environment map lighting an object as the photo ``image`` (uint8 RGB) is lit,
    seen by ``camera``; ``ground_at`` (pixel) is where the object stands, whose ground sets the
    light's strength (without it, the photo's pixels alone do)."""
    h_img, w_img = image.shape[:2]
    if (camera.width, camera.height) != (w_img, h_img):
        camera = camera.scaled(w_img, h_img)
    photo = display_decode(image.astype(np.float32) / 255.0)
    height = width // 2
    lon, lat = equirect_grid(width, height)
    dirs = direction(lon, lat)  # world directions, (H, W, 3)
    cam = dirs @ camera.R.T
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = w_img / 2.0 + camera.focal_px * cam[..., 0] / z
        v = h_img / 2.0 - camera.focal_px * cam[..., 1] / z
    seen = (z > 1e-6) & (u >= 0) & (u < w_img) & (v >= 0) & (v < h_img)
    # Each panorama pixel covers up to width / (2 pi) pixels of the photo's focal length a
    # radian: the photo is blurred to that footprint first, so it is averaged, not aliased.
    footprint = camera.focal_px * 2 * math.pi / width
    src = cv2.GaussianBlur(photo, (0, 0), max(0.5, footprint / 2)) if footprint > 2 else photo
    mu = np.where(seen, u - 0.5, -1).astype(np.float32)
    mv = np.where(seen, v - 0.5, -1).astype(np.float32)
    sampled = cv2.remap(src, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    upper = lat[:, 0] > 0
    bands = _band_fill(sampled, seen, upper)
    if np.isnan(bands[upper]).any():  # no sky in view: the photo's top rows, brighter
        bands[upper] = 1.2 * photo[: max(1, h_img // 10)].reshape(-1, 3).mean(0)
    if np.isnan(bands[~upper]).any():  # no ground in view: the photo's bottom rows, darker
        bands[~upper] = 0.5 * photo[-max(1, h_img // 10) :].reshape(-1, 3).mean(0)
    filled = np.broadcast_to(bands[:, None, :], sampled.shape)
    soft = cv2.GaussianBlur(seen.astype(np.float32), (0, 0), max(1.0, width / 256))
    soft = np.minimum(soft, seen)[..., None]  # fade in from the seam, never beyond the view
    env = (soft * sampled + (1 - soft) * filled).astype(np.float32)

    light, n_light = _dominant_light(image, camera)
    if light is not None:
        env = _add_sun(env, dirs, light, sun_ratio, sun_radius_deg)
    if ground_at is not None:  # as much light as the ground's pixel says it gets
        ground = max(float(ground_patch(photo, ground_at).mean(0) @ LUMINANCE), 1e-5)
        have = float(upward_irradiance(env) @ LUMINANCE)
        # at most 5 stops either way: a black sky over a lit ground is not lit by nothing
        scale = np.clip(math.pi * ground / ground_albedo / have, 1 / MAX_SCALE, MAX_SCALE)
        env = env * np.float32(scale)
    return PhotoLight(env, float(seen.mean()), light, n_light)


def ground_patch(photo: np.ndarray, at: tuple[float, float]) -> np.ndarray:
    """The pixels (``(N, 3)``) of the ground around ``at`` in an ``(H, W, 3)`` image: a square
    of 4 % of its height."""
    h, w = photo.shape[:2]
    r = max(2, int(0.02 * h))
    xi, yi = int(np.clip(at[0], 0, w - 1)), int(np.clip(at[1], 0, h - 1))
    return photo[max(0, yi - r) : yi + r + 1, max(0, xi - r) : xi + r + 1].reshape(-1, 3)


def _dominant_light(image: np.ndarray, camera: Camera) -> tuple[np.ndarray | None, int]:
    """The direction of the largest compact saturated region of the photo, or None."""
    peak = image.max(-1)
    sat = (peak >= CLIPPED * 255).astype(np.uint8)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(sat, connectivity=8)
    # The bright region each saturated one sits in: a light is a small core of it, a burnt-out
    # sky or wall is all of it.
    _, near_labels, near_stats, _ = cv2.connectedComponentsWithStats(
        (peak >= HALO * 255).astype(np.uint8), connectivity=8
    )
    best = None
    for k in range(1, n):
        area = stats[k, cv2.CC_STAT_AREA]
        bw, bh = stats[k, cv2.CC_STAT_WIDTH], stats[k, cv2.CC_STAT_HEIGHT]
        # Round as a sun or a bulb: it fills its box as a disc does (pi / 4), not a patch of
        # sky between two roofs; and small beside the frame.
        compact = (
            area >= ROUND * bw * bh
            and max(bw, bh) <= 1.6 * min(bw, bh)
            and max(bw, bh) < 0.2 * max(image.shape[:2])
        )
        small = area < max(6, MIN_LIGHT * image.shape[0] * image.shape[1])
        if small or not compact or (best is not None and area <= best[1]):
            continue
        ys, xs = np.nonzero(labels == k)
        halo = near_stats[near_labels[ys[0], xs[0]], cv2.CC_STAT_AREA]
        if halo <= HALO_SIZE * area:
            best = (k, area)
    if best is None:
        return None, 0
    cx, cy = centroids[best[0]] + 0.5  # pixel centres at half-integers
    d = camera.pixels_to_world(np.array([[cx, cy]]))[0]
    if d[1] < 0:  # below the horizon: a reflection on the ground, not a light over it
        return None, 0
    return d / np.linalg.norm(d), int(best[1])


def _add_sun(env, dirs, light, ratio, radius_deg):
    """A disc at ``light`` whose irradiance on a horizontal surface is ``ratio`` times the
    environment's own (cosine-weighted over the upper hemisphere)."""
    solid = _solid_angles(*env.shape[:2])
    sky_irradiance = float(upward_irradiance(env) @ LUMINANCE)
    disc = dirs @ light > math.cos(math.radians(radius_deg))
    if not disc.any():  # the disc is smaller than a pixel: take the nearest one
        disc = dirs @ light >= (dirs @ light).max()
    cos_sun = max(float(light[1]), 0.05)  # a sun at the horizon still lights vertical sides
    disc_solid = float(np.broadcast_to(solid, disc.shape)[disc].sum())
    radiance = ratio * sky_irradiance / (disc_solid * cos_sun)
    colour = env[disc].mean(0)
    colour = colour / max(float(colour.max()), 1e-6)
    out = env.copy()
    out[disc] = radiance * colour / max(float(colour @ LUMINANCE), 1e-6)
    return out


def _solid_angles(height: int, width: int) -> np.ndarray:
    """The solid angle each pixel of an equirectangular image covers, ``(H, 1)``."""
    _, lat = equirect_grid(1, height)
    return (2 * math.pi / width) * (math.pi / height) * np.cos(lat)


def upward_irradiance(envmap: np.ndarray) -> np.ndarray:
    """The light (RGB) an environment sends onto an upward-facing surface: radiance times the
    cosine to the zenith, over the upper hemisphere."""
    h, w = envmap.shape[:2]
    _, lat = equirect_grid(1, h)
    weight = np.clip(np.sin(lat), 0, None) * _solid_angles(h, w)
    return np.maximum((envmap[..., :3] * weight[..., None]).sum((0, 1)), 1e-8)


def shadow_direction(photo: np.ndarray, result) -> tuple[float, float] | None:
    """Where an insertion's shadow falls: the image angle (degrees; 0 = right, 90 = down) from
    the object's base to the centroid of the darkening around it, and that darkening's total
    (linear light, summed over pixels); None when it casts none. ``result`` is an
    :class:`photocal.apps.insert.InsertResult` of ``photo``."""
    before = display_decode(photo.astype(np.float32) / 255).mean(-1)
    after = display_decode(result.image.astype(np.float32) / 255).mean(-1)
    drop = np.clip(before - after, 0, None) * (result.mask < 0.01)
    if drop.max() <= 0:
        return None
    ys, xs = np.nonzero(drop > 0.2 * drop.max())
    wts = drop[ys, xs]
    cx, cy = (xs * wts).sum() / wts.sum() + 0.5, (ys * wts).sum() / wts.sum() + 0.5
    bx, by = result.base_px
    return math.degrees(math.atan2(cy - by, cx - bx)), float(drop.sum())
