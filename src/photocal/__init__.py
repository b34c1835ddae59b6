"""photocal: single-image camera calibration (field of view, pitch, roll, horizon)."""

from .camera import Camera, focal_to_vfov, vfov_to_focal

__all__ = ["Camera", "focal_to_vfov", "vfov_to_focal", "__version__"]
__version__ = "0.1.0"
