"""Colour transfer: linear radiance <-> display values (the sRGB curve, no exposure).

>>> round(float(display_decode(display_encode(0.18))), 6)
0.18
"""

from __future__ import annotations

import numpy as np

__all__ = ["LUMINANCE", "display_encode", "display_decode"]

# Rec. 709 / sRGB weights of linear R, G, B in luminance
LUMINANCE = np.array([0.2126, 0.7152, 0.0722], np.float32)


def display_encode(linear: np.ndarray) -> np.ndarray:
    """Linear radiance -> display values in [0, 1] with the sRGB transfer curve (no exposure)."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def display_decode(display: np.ndarray) -> np.ndarray:
    """Inverse of :func:`display_encode`: display values in [0, 1] -> linear radiance."""
    x = np.asarray(display, np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
