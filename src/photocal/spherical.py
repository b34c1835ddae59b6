"""Spherical geometry of panoramas: the one home of equirectangular pixel <-> direction.

World axes as in docs/CONVENTIONS.md: x right, y up, z forward. Longitude is measured from +z
towards +x (positive to the right), latitude from the horizon up. An equirectangular image of
width ``w`` spans longitude -180..180 degrees left to right and latitude 90..-90 top to bottom,
pixel centres at half-integers: column ``c`` covers longitude ``(c + 0.5) / w * 360 - 180``.

>>> lon, lat = equirect_grid(4, 2)
>>> np.degrees(lon[0]).tolist(), np.degrees(lat[:, 0]).tolist()
([-135.0, -45.0, 45.0, 135.0], [45.0, -45.0])
>>> d = direction(np.radians(90.0), 0.0)  # a quarter turn to the right: +x
>>> np.round(d, 12).tolist()
[1.0, 0.0, 0.0]
>>> [round(float(np.degrees(a)), 6) for a in lonlat(d)]
[90.0, 0.0]
>>> [float(v) for v in equirect_pixel(np.radians(90.0), 0.0, 4, 2)]  # column 3, row between
[2.5, 0.5]
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

__all__ = [
    "equirect_grid",
    "direction",
    "lonlat",
    "equirect_pixel",
    "yaw_matrix",
    "equirect_directions",
    "sample_rows",
    "cube_to_equirect",
]


def equirect_grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Longitude and latitude (radians) of every pixel centre, each ``(height, width)``."""
    lon = (np.arange(width) + 0.5) / width * 2 * math.pi - math.pi
    lat = math.pi / 2 - (np.arange(height) + 0.5) / height * math.pi
    return np.meshgrid(lon, lat)


def direction(lon, lat) -> np.ndarray:
    """Unit world directions ``(*, 3)`` for longitudes and latitudes (radians)."""
    lon, lat = np.asarray(lon, float), np.asarray(lat, float)
    return np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)


def lonlat(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Longitude and latitude (radians) of world directions ``(*, 3)`` (unit length)."""
    d = np.asarray(d, float)
    return np.arctan2(d[..., 0], d[..., 2]), np.arcsin(np.clip(d[..., 1], -1.0, 1.0))


def equirect_pixel(lon, lat, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous ``(column, row)`` in an equirectangular image (pixel centres at integers, as
    OpenCV's ``remap`` reads them) of longitudes and latitudes."""
    col = (np.asarray(lon) + math.pi) / (2.0 * math.pi) * width - 0.5
    row = (math.pi / 2.0 - np.asarray(lat)) / math.pi * height - 0.5
    return col, row


def yaw_matrix(yaw: float) -> np.ndarray:
    """The rotation turning directions by ``yaw`` about the world's up (+y), towards +x: the
    direction of longitude 0 goes to longitude ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def equirect_directions(width: int, height: int) -> np.ndarray:
    """Unit world directions ``(height, width, 3)`` of an equirectangular image's pixels."""
    return direction(*equirect_grid(width, height))


def sample_rows(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookups of ``img`` at 1-D ``(u, v)`` (clamped at the border), in rows short
    enough for OpenCV's ``remap``; returns ``(n, channels)``."""
    n, cols = len(u), 1024
    rows = -(-n // cols)
    pad = rows * cols - n
    maps = [np.pad(a.astype(np.float32), (0, pad)).reshape(rows, cols) for a in (u, v)]
    got = cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return got.reshape(rows * cols, -1)[:n]


def cube_to_equirect(
    faces: Sequence[np.ndarray],
    frames: Sequence[tuple[Sequence[float], Sequence[float]]],
    width: int,
) -> np.ndarray:
    """Square cube faces -> an equirectangular float32 image ``(width // 2, width, C)``.

    Face ``i`` is a 90-degree pinhole view along ``frames[i] = (forward, up)`` (world
    directions; right = up x forward), its image x to the right and y down. Each pixel takes the
    face its direction points at most (the first, in ``frames``' order, on an edge) and samples
    it bilinearly, clamped at the face's border.
    """
    height = width // 2
    size = faces[0].shape[0]
    d = equirect_directions(width, height)
    bases = [_basis(forward, up) for forward, up in frames]
    best = np.argmax(np.stack([d @ b[:, 2] for b in bases]), 0)
    out = np.zeros((height, width, faces[0].shape[2]), np.float32)
    focal = size / 2
    for i, basis in enumerate(bases):
        sel = best == i
        c = d[sel] @ basis  # camera coordinates: right, up, forward
        u = size / 2 + focal * c[:, 0] / c[:, 2] - 0.5
        v = size / 2 - focal * c[:, 1] / c[:, 2] - 0.5
        out[sel] = sample_rows(np.ascontiguousarray(faces[i], np.float32), u, v)
    return out


def _basis(forward, up) -> np.ndarray:
    """Camera-to-world matrix with columns right, up, forward (right = up x forward)."""
    f, u = np.asarray(forward, float), np.asarray(up, float)
    return np.stack([np.cross(u, f), u, f], 1)
