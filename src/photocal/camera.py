"""Camera model, conversions and the horizon line (docs/CONVENTIONS.md).

Camera axes: x right, y up, z forward. ``R = Rz(roll) @ Rx(pitch)`` maps world to camera
coordinates, world y is up. Pitch > 0 looks up (the horizon then lies below the image centre);
roll is the counter-clockwise angle of the horizon in the image. Angles are radians.

Image coordinates in pixels: ``u`` to the right and ``v`` down from the top-left corner of the
image, pixel centres at half-integers, principal point at ``(W / 2, H / 2)``.

Two length units for the horizon:
- ``horizon_offset``: signed perpendicular distance from the image centre to the horizon, in image
  heights, positive above the centre.
- the paper's image units (half-heights): ``rho = 2 * horizon_offset``; ``b_p = rho / cos(roll)``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Camera",
    "focal_to_vfov",
    "vfov_to_focal",
    "rotation_matrix",
    "horizon_offset",
    "pitch_from_horizon_offset",
    "horizon_to_rho",
    "rho_to_pitch",
    "pitch_to_rho",
    "rho_to_bp",
    "bp_to_rho",
    "horizon_endpoints",
    "project",
    "unproject",
    "perspective_field",
    "check_camera",
    "check_given",
]


def focal_to_vfov(focal_px, height):
    """Vertical field of view (radians) of a pinhole camera.

    >>> round(math.degrees(focal_to_vfov(500.0, 1000.0)), 6)
    90.0
    """
    return 2.0 * np.arctan(np.asarray(height, dtype=float) / (2.0 * np.asarray(focal_px, float)))


def vfov_to_focal(vfov, height):
    """Focal length in pixels for a vertical field of view (radians) and image height.

    >>> round(float(vfov_to_focal(math.pi / 2, 1000.0)), 6)
    500.0
    """
    return np.asarray(height, dtype=float) / (2.0 * np.tan(np.asarray(vfov, dtype=float) / 2.0))


def rotation_matrix(pitch, roll):
    """World-to-camera rotation ``Rz(roll) @ Rx(pitch)``; shape ``(*, 3, 3)``.

    The optical axis in world coordinates is ``R.T @ [0, 0, 1]``, whose elevation is ``pitch``.
    """
    pitch = np.asarray(pitch, dtype=float)
    roll = np.asarray(roll, dtype=float)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    # Rz(roll) @ Rx(pitch), entry by entry (fits build thousands of these a photo)
    out = np.empty(np.broadcast_shapes(cp.shape, cr.shape) + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = cr, -sr * cp, sr * sp
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = sr, cr * cp, -cr * sp
    out[..., 2, 0], out[..., 2, 1], out[..., 2, 2] = 0.0, sp, cp
    return out


def horizon_offset(pitch, vfov):
    """Signed horizon distance from the image centre in image heights (> 0 above).

    ``-focal_px * tan(pitch) / h`` with ``focal_px / h = 1 / (2 tan(vfov / 2))``.
    """
    return -np.tan(pitch) / (2.0 * np.tan(np.asarray(vfov, dtype=float) / 2.0))


def pitch_from_horizon_offset(offset, vfov):
    """Inverse of :func:`horizon_offset`."""
    return np.arctan(-2.0 * np.asarray(offset, float) * np.tan(np.asarray(vfov, float) / 2.0))


def horizon_to_rho(offset):
    """Image heights to the paper's half-heights."""
    return 2.0 * np.asarray(offset, dtype=float)


def pitch_to_rho(pitch, vfov):
    """The paper's offset rho (perpendicular, half-heights) from pitch and vfov."""
    return horizon_to_rho(horizon_offset(pitch, vfov))


def rho_to_pitch(rho, vfov):
    """Pitch from the paper's rho (half-heights) and the vertical field of view."""
    return np.arctan(-np.asarray(rho, dtype=float) * np.tan(np.asarray(vfov, dtype=float) / 2.0))


def rho_to_bp(rho, roll):
    """Perpendicular offset to the intercept with the image's vertical axis (half-heights)."""
    return np.asarray(rho, dtype=float) / np.cos(roll)


def bp_to_rho(bp, roll):
    """Inverse of :func:`rho_to_bp`."""
    return np.asarray(bp, dtype=float) * np.cos(roll)


def horizon_endpoints(pitch, roll, focal_px, width, height):
    """The horizon's intersections with the left and right image borders.

    Returns ``((0, v_left), (width, v_right))`` in pixel coordinates (v down from the top).
    Rolls of +-90 degrees have no such intersections; they give infinite rows.
    """
    d = -focal_px * np.tan(pitch)  # signed perpendicular distance, pixels, y up
    cos_r = np.cos(roll)
    with np.errstate(divide="ignore"):
        y_left = (d - np.sin(roll) * width / 2.0) / cos_r
        y_right = (d + np.sin(roll) * width / 2.0) / cos_r
    return (0.0, height / 2.0 - y_left), (float(width), height / 2.0 - y_right)


def project(directions, focal_px, width, height):
    """Camera-frame directions ``(*, 3)`` to pixel coordinates ``(*, 2)`` (u right, v down).

    Directions behind the camera (z <= 0) give NaN.
    """
    d = np.asarray(directions, dtype=float)
    if d.shape[-1] != 3:
        raise ValueError(f"directions must have shape (*, 3), got {d.shape}")
    z = np.where(d[..., 2] > 0, d[..., 2], np.nan)
    u = width / 2.0 + focal_px * d[..., 0] / z
    v = height / 2.0 - focal_px * d[..., 1] / z
    return np.stack([u, v], -1)


def unproject(pixels, focal_px, width, height):
    """Pixel coordinates ``(*, 2)`` to unit camera-frame directions ``(*, 3)``."""
    p = np.asarray(pixels, dtype=float)
    if p.shape[-1] != 2:
        raise ValueError(f"pixels must have shape (*, 2), got {p.shape}")
    x = p[..., 0] - width / 2.0
    y = height / 2.0 - p[..., 1]
    d = np.stack([x, y, np.broadcast_to(np.asarray(focal_px, float), x.shape)], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def perspective_field(pixels, pitch, roll, focal_px, width, height):
    """The perspective field at pixels ``(*, 2)``: latitude and up direction (Jin et al. 2023).

    Latitude is the elevation of each pixel's ray above the horizon (radians); the up vector is
    the unit image direction (u right, v down) in which a point moving straight up in the world
    moves in the image. Both follow from the camera alone, pixel by pixel, so they can supervise
    what a network reads locally. One camera (scalar angles). Returns ``(latitude (*,), up (*,
    2))``.
    """
    from .spherical import lonlat

    d = unproject(pixels, focal_px, width, height)
    rot = rotation_matrix(pitch, roll)
    up = rot[:, 1]  # world up in camera coordinates
    latitude = lonlat(d @ rot)[1]  # the rays in world coordinates: their elevation
    x, y = d[..., 0] / d[..., 2], d[..., 1] / d[..., 2]
    du, dv = up[..., 0] - x * up[..., 2], -(up[..., 1] - y * up[..., 2])
    norm = np.maximum(np.hypot(du, dv), 1e-12)
    return latitude, np.stack([du / norm, dv / norm], -1)


def check_camera(vfov: float, pitch: float, roll: float) -> None:
    """Raise ``ValueError`` naming the first impossible parameter."""
    for name, value in (("vfov", vfov), ("pitch", pitch), ("roll", roll)):
        if not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value}")
    if not 0.0 < vfov < math.pi:
        raise ValueError(
            f"the vertical field of view must lie strictly between 0 and 180 degrees, "
            f"got {math.degrees(vfov):g}"
        )
    if abs(pitch) >= math.pi / 2:
        raise ValueError(
            f"the pitch must lie strictly between -90 and 90 degrees, got {math.degrees(pitch):g}"
        )
    if abs(roll) >= math.pi / 2:  # beyond, the photo is on its side: another roll and pitch
        raise ValueError(
            f"the roll must lie strictly between -90 and 90 degrees, got {math.degrees(roll):g}"
        )


def check_given(
    vfov: float | None = None,
    focal_px: float | None = None,
    roll: float | None = None,
    pitch: float | None = None,
    names: dict[str, str] | None = None,
) -> None:
    """Raise a one-line ``ValueError`` for impossible user-given values (angles in radians):
    vfov in (0, 180) degrees, a positive focal length, roll and pitch in (-90, 90) degrees,
    and not both a field of view and a focal length. ``names`` renames the parameters in the
    message (the command line's flags).

    >>> check_given(vfov=math.radians(-5))
    Traceback (most recent call last):
    ValueError: vfov -5 is impossible: it must lie strictly between 0 and 180 degrees
    >>> check_given(vfov=1.0, focal_px=500.0)
    Traceback (most recent call last):
    ValueError: vfov and focal_px conflict: give the field of view or the focal length, not both
    """
    name = {"vfov": "vfov", "focal_px": "focal_px", "roll": "roll", "pitch": "pitch"}
    name.update(names or {})
    if vfov is not None and focal_px is not None:
        raise ValueError(
            f"{name['vfov']} and {name['focal_px']} conflict: give the field of view or the "
            "focal length, not both"
        )
    if vfov is not None and not (math.isfinite(vfov) and 0.0 < vfov < math.pi):
        raise ValueError(
            f"{name['vfov']} {math.degrees(vfov):g} is impossible: it must lie strictly "
            "between 0 and 180 degrees"
        )
    if focal_px is not None and not (math.isfinite(focal_px) and focal_px > 0):
        raise ValueError(
            f"{name['focal_px']} {focal_px:g} is impossible: it must be a positive number of pixels"
        )
    for key, value in (("roll", roll), ("pitch", pitch)):
        if value is not None and not (math.isfinite(value) and abs(value) < math.pi / 2):
            raise ValueError(
                f"{name[key]} {math.degrees(value):g} is impossible: it must lie strictly "
                "between -90 and 90 degrees"
            )


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with gravity-aligned rotation (no yaw), principal point at the centre."""

    width: int
    height: int
    focal_px: float
    pitch: float
    roll: float

    @classmethod
    def from_vfov(cls, width: int, height: int, vfov: float, pitch: float, roll: float) -> Camera:
        check_camera(vfov, pitch, roll)
        return cls(width, height, float(vfov_to_focal(vfov, height)), float(pitch), float(roll))

    @property
    def vfov(self) -> float:
        return float(focal_to_vfov(self.focal_px, self.height))

    @property
    def hfov(self) -> float:
        return float(focal_to_vfov(self.focal_px, self.width))

    @property
    def K(self) -> np.ndarray:
        return np.array(
            [
                [self.focal_px, 0.0, self.width / 2.0],
                [0.0, self.focal_px, self.height / 2.0],
                [0.0, 0.0, 1.0],
            ]
        )

    @functools.cached_property
    def R(self) -> np.ndarray:
        """World-to-camera rotation (read-only; computed once: ray casting asks for it often)."""
        r = rotation_matrix(self.pitch, self.roll)
        r.setflags(write=False)
        return r

    @property
    def horizon_offset(self) -> float:
        return float(-self.focal_px * math.tan(self.pitch) / self.height)

    @property
    def rho(self) -> float:
        return 2.0 * self.horizon_offset

    @property
    def b_p(self) -> float:
        return float(rho_to_bp(self.rho, self.roll))

    def horizon_endpoints(self) -> tuple[tuple[float, float], tuple[float, float]]:
        (x0, y0), (x1, y1) = horizon_endpoints(
            self.pitch, self.roll, self.focal_px, self.width, self.height
        )
        return (float(x0), float(y0)), (float(x1), float(y1))

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera for an image resized to ``width x height`` (keeps the vfov)."""
        return Camera(width, height, self.focal_px * height / self.height, self.pitch, self.roll)

    def world_to_pixels(self, directions: np.ndarray) -> np.ndarray:
        """World directions ``(*, 3)`` to pixels ``(*, 2)``."""
        return project(
            np.asarray(directions, float) @ self.R.T, self.focal_px, self.width, self.height
        )

    def pixels_to_world(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels ``(*, 2)`` to unit world directions ``(*, 3)``."""
        return unproject(pixels, self.focal_px, self.width, self.height) @ self.R
