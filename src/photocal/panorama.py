"""Equirectangular panoramas and antialiased pinhole crops cut from them.

Convention (docs/CONVENTIONS.md): column = longitude from -180 deg (left edge) to +180 deg,
longitude 0 at the centre column; row = latitude from +90 deg (top) to -90 deg; pixel centres
at half-integers; world y up, and a crop's yaw is the longitude of its optical axis (positive
yaw turns right, towards +x).

Antialiasing: a mip pyramid of the panorama (each level a Gaussian-filtered 2x reduction that wraps
across the 180 deg seam and over the poles), sampled trilinearly with a level of detail computed
per crop pixel from its angular footprint, so a small crop cut from a 12000-wide panorama is
filtered to its own sampling rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .camera import Camera, check_camera
from .extras import MissingExtra
from .spherical import equirect_pixel, lonlat, yaw_matrix

__all__ = ["Panorama", "load_panorama", "crop_from_panorama", "crop_directions", "read_image_file"]

_PAD = 2  # border pixels around each pyramid level (seam and pole wrap)


def _pad_equirect(img: np.ndarray, pad: int) -> np.ndarray:
    """Pad with the true spherical neighbours: wrap in longitude, reflect over the poles."""
    w = img.shape[1]
    top = np.roll(img[:pad][::-1], w // 2, axis=1)
    bottom = np.roll(img[-pad:][::-1], w // 2, axis=1)
    tall = np.concatenate([top, img, bottom], 0)
    return np.concatenate([tall[:, -pad:], tall, tall[:, :pad]], 1)


def _downsample(img: np.ndarray) -> np.ndarray:
    """Gaussian 2x reduction of an equirectangular image, seamless across the seam and poles."""
    padded = _pad_equirect(img, 4)
    blurred = cv2.GaussianBlur(padded, (0, 0), sigmaX=1.0, borderType=cv2.BORDER_REPLICATE)
    blurred = blurred[4:-4, 4:-4]
    h, w = img.shape[:2]
    out = cv2.resize(blurred, (max(w // 2, 2), max(h // 2, 1)), interpolation=cv2.INTER_AREA)
    return out.reshape(out.shape[:2] + img.shape[2:])


@dataclass
class Panorama:
    """An equirectangular image, ``(H, W, C)`` float32, with its mip pyramid built on demand.

    ``hdr`` is True for linear radiance (EXR, cubemaps), False for display-referred images in
    [0, 1] (JPEG/PNG).
    """

    image: np.ndarray
    hdr: bool = False
    name: str = ""
    _levels: list[np.ndarray] = field(default_factory=list, repr=False)

    def __post_init__(self):
        h, w = self.image.shape[:2]
        if self.image.ndim != 3:
            raise ValueError(f"panorama must be an (H, W, C) array, got shape {self.image.shape}")
        if w != 2 * h:
            raise ValueError(
                f"panorama {self.name or ''} is {w}x{h}: an equirectangular panorama must be "
                "twice as wide as it is tall (2:1)".replace("  ", " ")
            )
        self.image = np.ascontiguousarray(self.image, dtype=np.float32)

    @property
    def width(self) -> int:
        return self.image.shape[1]

    @property
    def height(self) -> int:
        return self.image.shape[0]

    def level(self, i: int) -> np.ndarray:
        """Pyramid level ``i`` (0 = full resolution), padded by ``_PAD`` pixels."""
        if not self._levels:
            self._levels.append(_pad_equirect(self.image, _PAD))
        while len(self._levels) <= i:
            prev = self._levels[-1][_PAD:-_PAD, _PAD:-_PAD]
            if prev.shape[0] <= 2:
                return self._levels[-1]
            self._levels.append(_pad_equirect(_downsample(prev), _PAD))
        return self._levels[i]

    @property
    def num_levels(self) -> int:
        return int(math.floor(math.log2(self.height))) + 1

    def pixels_per_radian(self) -> float:
        return self.width / (2.0 * math.pi)


def read_image_file(path: str | Path) -> tuple[np.ndarray, bool]:
    """Read an image as float32 RGB: ``(image, hdr)``. EXR is linear; others are in [0, 1].

    Raises ``ValueError`` with a one-line message for missing, unreadable or huge files.
    """
    from .imageio import check_image_file, read_exr, read_rgb

    path = Path(path)
    check_image_file(path)
    if path.suffix.lower() == ".exr":
        try:
            return read_exr(path), True
        except MissingExtra:
            raise
        except Exception as exc:  # OpenEXR raises bare exceptions for corrupt files
            raise ValueError(f"{path}: cannot read EXR file ({exc})") from None
    if path.suffix.lower() == ".hdr":
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 3:
            raise ValueError(f"{path}: cannot read Radiance HDR file")
        return np.ascontiguousarray(img[..., ::-1], dtype=np.float32), True
    img = read_rgb(path)
    return img.astype(np.float32) / 255.0, False


def load_panorama(path: str | Path) -> Panorama:
    """Load an equirectangular panorama (EXR, HDR radiance, JPEG, PNG, ...)."""
    img, hdr = read_image_file(path)
    return Panorama(img, hdr=hdr, name=Path(path).stem)


def crop_directions(camera: Camera, yaw: float = 0.0) -> np.ndarray:
    """World directions ``(H, W, 3)`` through every pixel centre of a crop."""
    u, v = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    d = camera.pixels_to_world(np.stack([u, v], -1))
    return d @ yaw_matrix(yaw).T


def crop_from_panorama(
    pano: Panorama, camera: Camera, yaw: float = 0.0, antialias: bool = True
) -> np.ndarray:
    """Render a pinhole crop ``(camera.height, camera.width, C)`` float32 from a panorama."""
    check_camera(camera.vfov, camera.pitch, camera.roll)
    if not math.isfinite(yaw):
        raise ValueError(f"yaw must be a finite number, got {yaw}")
    if camera.width < 1 or camera.height < 1:
        raise ValueError(f"crop size must be at least 1x1, got {camera.width}x{camera.height}")
    d = crop_directions(camera, yaw)
    lon, lat = lonlat(d)

    if antialias:
        # Angular footprint of each crop pixel: sqrt of its solid angle f / |p|^3.
        u, v = np.meshgrid(
            np.arange(camera.width) + 0.5 - camera.width / 2.0,
            np.arange(camera.height) + 0.5 - camera.height / 2.0,
        )
        norm = np.sqrt(u**2 + v**2 + camera.focal_px**2)
        footprint = np.sqrt(camera.focal_px / norm**3)
        ppr = pano.pixels_per_radian()
        # Pano pixels covered: vertically footprint * ppr, horizontally 1 / cos(lat) more.
        # Isotropic filtering takes the larger, but near the poles that would blur the
        # latitude direction without bound: the longitude stretch counts up to 4x.
        texels = footprint * ppr * np.minimum(1.0 / np.maximum(np.cos(lat), 1e-6), 4.0)
        lod = np.clip(np.log2(np.maximum(texels, 1e-12)), 0.0, pano.num_levels - 1)
    else:
        lod = np.zeros(lon.shape)

    lo = np.floor(lod).astype(int)
    frac = (lod - lo).astype(np.float32)
    channels = pano.image.shape[2]
    out = np.zeros(lon.shape + (channels,), np.float32)
    for level in range(int(lo.min()), int(lo.max()) + 2):
        weight = np.where(lo == level, 1.0 - frac, 0.0) + np.where(lo + 1 == level, frac, 0.0)
        if not weight.any():
            continue
        img = pano.level(level)
        h = img.shape[0] - 2 * _PAD
        w = img.shape[1] - 2 * _PAD
        col, row = equirect_pixel(lon, lat, w, h)
        col, row = col + _PAD, row + _PAD
        sample = cv2.remap(
            img,
            col.astype(np.float32),
            row.astype(np.float32),
            interpolation=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        ).reshape(out.shape)
        out += weight[..., None].astype(np.float32) * sample
    return out
