"""Cameras pitched far up or down, which Table 1 (and so training) almost never holds.

The network cannot express a horizon far outside the image; the calibrator flags such photos by
the network's pitch sigma ("low confidence in pitch"). These crops are what that threshold is
fitted on (validation panoramas, ``benchmarks/uncertainty.py``) and checked on (a test panorama,
``benchmarks/low_confidence.py``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..camera import Camera
from ..colour import display_encode
from ..panorama import crop_from_panorama, load_panorama

STEEP_PITCHES_DEG = (-75, -60, -45, 45, 60, 75)
STEEP_YAWS_DEG = range(0, 360, 45)
STEEP_CROPS = len(STEEP_PITCHES_DEG) * len(STEEP_YAWS_DEG)  # a panorama's


def steep_crops(panorama: str | Path, vfov_deg: float = 40.0) -> Iterator[np.ndarray]:
    """48 display-encoded 640x480 crops: pitch +-45/60/75 deg at 8 yaws, level, vFoV 40 deg."""
    pano = load_panorama(panorama)
    for pitch in STEEP_PITCHES_DEG:
        for yaw in STEEP_YAWS_DEG:
            cam = Camera.from_vfov(640, 480, math.radians(vfov_deg), math.radians(pitch), 0.0)
            crop = crop_from_panorama(pano, cam, math.radians(yaw))
            yield (np.clip(display_encode(crop * 0.6), 0, 1) * 255).astype(np.uint8)


def flagged(est) -> bool:
    """Whether the calibrator said it cannot be trusted on this photo's pitch."""
    return est.pitch is None or any("low confidence" in w for w in est.warnings)
