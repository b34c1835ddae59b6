"""photocal: single-image camera calibration (field of view, pitch, roll, horizon).

>>> from photocal import Calibrator
>>> from photocal.calibrator import example_photo_path
>>> est = Calibrator.load().calibrate(example_photo_path())  # or "photo.jpg"
>>> 45 < est.vfov_deg < 65
True

``Calibrator`` (and torch with it) is imported on first use, so the geometry helpers stay light.
"""

from .camera import Camera, focal_to_vfov, vfov_to_focal

__all__ = [
    "Calibrator",
    "CameraEstimate",
    "Catalog",
    "Camera",
    "focal_to_vfov",
    "vfov_to_focal",
    "__version__",
]
__version__ = "0.1.0"


def __getattr__(name: str):
    if name in ("Calibrator", "CameraEstimate"):
        from . import calibrator

        return getattr(calibrator, name)
    if name == "Catalog":
        from .apps.catalog import Catalog

        return Catalog
    raise AttributeError(f"module 'photocal' has no attribute {name!r}")
