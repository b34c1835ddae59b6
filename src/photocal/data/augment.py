"""Photometric treatment of crops: tone mapping of HDR radiance and training augmentations.

None of these change the camera except the horizontal flip, which negates the roll, and the
centre-crop zoom (:func:`zoom_crop`), which narrows the field of view and scales the horizon
offset with it.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..colour import LUMINANCE

__all__ = ["tonemap", "degrade", "colour_jitter", "zoom_crop"]


def tonemap(linear: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """HDR crop -> uint8 photo-like image: random exposure, curve and gamma."""
    lum = linear @ LUMINANCE
    ref = float(np.percentile(lum, 50)) + 1e-6
    key = float(np.exp(rng.uniform(np.log(0.08), np.log(0.4))))
    x = linear * (key / ref)
    if rng.random() < 0.5:  # Reinhard shoulder, as many cameras roll off highlights
        white = float(np.exp(rng.uniform(np.log(1.0), np.log(8.0))))
        x = x * (1.0 + x / white**2) / (1.0 + x)
    gamma = rng.uniform(1.8, 2.6)
    out = np.power(np.clip(x, 0.0, 1.0), 1.0 / gamma)
    return np.round(out * 255.0).astype(np.uint8)


def colour_jitter(image: np.ndarray, rng: np.random.Generator, strength: float = 0.2) -> np.ndarray:
    """Random brightness, contrast, saturation and per-channel gain on a uint8 image."""
    x = image.astype(np.float32) / 255.0
    x = x * rng.uniform(1 - strength, 1 + strength)  # brightness
    mean = x.mean()
    x = (x - mean) * rng.uniform(1 - strength, 1 + strength) + mean  # contrast
    grey = x.mean(-1, keepdims=True)
    x = (x - grey) * rng.uniform(1 - 2 * strength, 1 + strength) + grey  # saturation
    x = x * rng.uniform(1 - strength / 2, 1 + strength / 2, size=3)  # white balance
    return np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)


def degrade(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Camera-like degradations at the crop's effective resolution: blur, noise, JPEG."""
    x = image
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=rng.uniform(0.3, 1.0))
    if rng.random() < 0.5:
        sigma = rng.uniform(1.0, 6.0)
        x = np.clip(x.astype(np.float32) + rng.normal(0, sigma, x.shape), 0, 255).astype(np.uint8)
    if rng.random() < 0.6:
        quality = int(rng.integers(40, 96))
        ok, buf = cv2.imencode(".jpg", x, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            x = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED).reshape(x.shape)
    return x


def zoom_crop(
    image: np.ndarray,
    label: dict,
    scale: float,
    rho_limit: float,
    vfov_min: float,
    min_height: int = 16,
) -> tuple[np.ndarray, dict]:
    """The centre ``scale`` of a crop, with its camera: the same view, zoomed in.

    A centred crop keeps the principal point, pitch and roll; its focal length in crop heights
    grows by ``1 / scale``, so ``tan(vfov / 2)`` and the horizon offset's denominator shrink by
    ``scale``: ``vfov' = 2 atan(scale tan(vfov / 2))``, ``rho' = rho / scale``. The kept size
    has the parity of the original in each direction so the centre stays exactly centred; the
    scale actually used is the kept height's share. When the result would leave the offset's or
    field of view's range, or be under ``min_height`` pixels, the crop comes back unchanged.
    """
    h, w = image.shape[:2]
    ch = h - 2 * int(round(h * (1.0 - scale) / 2.0))
    cw = w - 2 * int(round(w * (1.0 - scale) / 2.0))
    if ch < min_height or ch >= h or cw < 1:
        return image, label
    s = ch / h
    vfov = 2.0 * float(np.arctan(s * np.tan(label["vfov"] / 2.0)))
    rho = label["rho"] / s
    if abs(rho) > rho_limit or vfov < vfov_min:
        return image, label
    y0, x0 = (h - ch) // 2, (w - cw) // 2
    out = dict(label, vfov=vfov, rho=rho, rho_clipped=rho, height=ch, width=cw)
    return np.ascontiguousarray(image[y0 : y0 + ch, x0 : x0 + cw]), out
