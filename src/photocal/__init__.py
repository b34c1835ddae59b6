"""photocal: single-image camera calibration (field of view, pitch, roll, horizon)."""

from .calibrator import Calibrator, CameraEstimate
from .camera import Camera, focal_to_vfov, vfov_to_focal

__all__ = ["Calibrator", "CameraEstimate", "Camera", "focal_to_vfov", "vfov_to_focal",
           "__version__"]
__version__ = "0.1.0"
