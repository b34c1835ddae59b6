"""Focal length and crop hints from a photo's EXIF (the sensor convention of docs/CONVENTIONS.md).

``FocalLengthIn35mmFilm`` is a 35 mm equivalent, defined on the diagonal of a 36x24 mm frame
(43.27 mm): the photo's diagonal field of view equals that frame's, so its vertical field of view
is ``2 atan(21.63 / f35 * h / diag)`` for an image of height ``h`` and diagonal ``diag`` pixels
(which gives ``2 atan(12 / f35)`` for a 3:2 image). Without it, ``FocalLength`` in mm with the
focal-plane resolution tags gives the focal length in pixels. With neither there is no prior.

The value is used only when the file is consistent with it (``exif_prior``): the EXIF pixel
dimensions (after orientation) equal the image's or are a uniform scaling of it, same aspect
within 1 %. A crop to another aspect, or a file that records no dimensions to check, leaves the
field of view to the network, with a warning that says why. A crop that keeps the aspect cannot be
seen in the dimensions; the calibrator warns when the network's belief puts the EXIF value
beyond 3 sigma.
"""

from __future__ import annotations

import math

from .camera import focal_to_vfov

__all__ = ["exif_vfov", "exif_crop_warning", "exif_prior", "EXIF_FOCAL_REL_STD", "ASPECT_TOLERANCE"]

EXIF_FOCAL_REL_STD = 0.02  # the EXIF focal length as a prior: sigma 2 % of it
ASPECT_TOLERANCE = 0.01  # EXIF and file dimensions agree if their aspects differ by at most this

FRAME_HALF_DIAGONAL_MM = math.hypot(36.0, 24.0) / 2.0
# EXIF tag ids (ExifIFD)
FOCAL_LENGTH, FOCAL_35MM = 0x920A, 0xA405
FP_XRES, FP_YRES, FP_UNIT = 0xA20E, 0xA20F, 0xA210
PIXEL_X, PIXEL_Y = 0xA002, 0xA003
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}


def _num(value) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def _orig_dims(exif: dict, width: int, height: int) -> tuple[float, float] | None:
    """EXIF pixel dimensions in the photo's (upright) orientation, when present."""
    px, py = _num(exif.get(PIXEL_X)), _num(exif.get(PIXEL_Y))
    if not px or not py:
        return None
    if (px > py) != (width > height) and width != height:
        px, py = py, px
    return px, py


def exif_vfov(exif: dict | None, width: int, height: int) -> float | None:
    """Vertical field of view (radians) from EXIF, or None."""
    if not exif:
        return None
    f35 = _num(exif.get(FOCAL_35MM))
    if f35:
        diag = math.hypot(width, height)
        return 2.0 * math.atan(FRAME_HALF_DIAGONAL_MM / f35 * height / diag)
    f_mm = _num(exif.get(FOCAL_LENGTH))
    unit = _UNIT_MM.get(int(exif.get(FP_UNIT, 2) or 2))
    xres, yres = _num(exif.get(FP_XRES)), _num(exif.get(FP_YRES))
    if f_mm and unit and xres and yres:
        dims = _orig_dims(exif, width, height)
        # Resolutions are per sensor axis (landscape); use the one along the photo's height.
        res = yres if width >= height else xres
        focal_px = f_mm * res / unit
        if dims:  # the file may be a resized copy of the sensor image
            focal_px *= height / dims[1]
        return float(focal_to_vfov(focal_px, height))
    return None


def exif_crop_warning(exif: dict | None, width: int, height: int) -> str | None:
    """A warning when EXIF says the photo was cut from a differently shaped original."""
    if not exif:
        return None
    dims = _orig_dims(exif, width, height)
    if dims and abs(dims[0] / dims[1] - width / height) > ASPECT_TOLERANCE * (width / height):
        return (
            f"the photo ({width}x{height}) has another shape than the original recorded in "
            f"its EXIF ({int(dims[0])}x{int(dims[1])}): it looks cropped, so its principal "
            "point may be off-centre"
        )
    return None


def exif_prior(exif: dict | None, width: int, height: int) -> tuple[float | None, str | None]:
    """``(vfov, warning)``: the EXIF vertical field of view (radians) where the file is
    consistent with it (see the module docstring), else None and, where EXIF has a focal length
    that is not used, why; a crop warning also without one."""
    crop = exif_crop_warning(exif, width, height)
    vfov = exif_vfov(exif, width, height)
    if vfov is None:
        return None, crop
    if crop:
        return None, crop + "; its EXIF focal length is not used"
    if _orig_dims(exif, width, height) is None:
        return None, (
            "EXIF focal length not used: the file records no pixel dimensions to check "
            "it against (it may be cropped or resized)"
        )
    return vfov, None
