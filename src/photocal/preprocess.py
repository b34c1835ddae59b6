"""Image preprocessing shared by training and inference (its settings travel in the checkpoint).

A photo is first brought to a fixed *effective resolution* (its height in pixels) by area
downsampling, then letterboxed into the square network input: scaled to fit, aspect kept, centred
on a neutral grey. Training crops are rendered at a random effective resolution drawn independently
of their camera and go through the same letterbox, so image sharpness carries no information about
the field of view (the sharpness trap, docs/DATASET.md), and the horizon's slope in the input is
the photo's true roll (squashing to a square would change it by the aspect ratio).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

__all__ = [
    "Preprocess",
    "effective_size",
    "to_effective_resolution",
    "letterbox",
    "letterbox_box",
    "to_tensor_layout",
]


@dataclass(frozen=True)
class Preprocess:
    input_size: int = 96
    effective_height: int = 48  # inference: photos are area-downsampled to this height first
    mean: float = 0.5
    std: float = 0.5

    def as_dict(self) -> dict:
        return asdict(self)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """uint8 ``(H, W, 3)`` RGB photo -> float32 ``(3, S, S)`` network input."""
        small = to_effective_resolution(image, self.effective_height)
        return to_tensor_layout(letterbox(small, self.input_size), self.mean, self.std)


def effective_size(width: int, height: int, effective_height: int) -> tuple[int, int]:
    """``(width, height)`` of a ``width x height`` photo at the effective resolution."""
    if height <= effective_height:
        return width, height
    return max(1, int(round(width * effective_height / height))), effective_height


def to_effective_resolution(image: np.ndarray, height: int) -> np.ndarray:
    """Area-downsample so the image is ``height`` pixels tall (never upsample)."""
    h, w = image.shape[:2]
    size = effective_size(w, h, height)
    if size == (w, h):
        return image
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def letterbox_box(width: int, height: int, size: int) -> tuple[int, int, int, int]:
    """Where :func:`letterbox` puts a ``width x height`` image in its square: ``(x0, y0, nw,
    nh)``, the top-left corner and the scaled size in input pixels."""
    scale = size / max(height, width)
    nw, nh = max(1, int(round(width * scale))), max(1, int(round(height * scale)))
    return (size - nw) // 2, (size - nh) // 2, nw, nh


def letterbox(image: np.ndarray, size: int, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Scale to fit a ``size x size`` square keeping the aspect, centre on grey (uint8 128)."""
    x0, y0, nw, nh = letterbox_box(image.shape[1], image.shape[0], size)
    resized = cv2.resize(image, (nw, nh), interpolation=interpolation)
    out = np.full((size, size, 3), 128, dtype=np.uint8)
    out[y0 : y0 + nh, x0 : x0 + nw] = resized.reshape(nh, nw, -1)[..., :3]
    return out


def to_tensor_layout(image: np.ndarray, mean: float = 0.5, std: float = 0.5) -> np.ndarray:
    """uint8 HWC -> normalised float32 CHW."""
    x = image.astype(np.float32) / 255.0
    return np.ascontiguousarray(((x - mean) / std).transpose(2, 0, 1))
