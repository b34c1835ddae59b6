"""The Mitsuba 3 backend shared by object insertion and rendered training scenes.

Mitsuba runs its CPU ``scalar_rgb`` variant; its images come back in photocal's frame (x to the
right) and its environment maps are resampled from photocal's panorama convention
(docs/CONVENTIONS.md).
"""

from __future__ import annotations

import math
import os

import cv2
import numpy as np

from .extras import require
from .spherical import equirect_pixel, lonlat, yaw_matrix

__all__ = ["mitsuba", "perspective_sensor", "render", "to_mitsuba_envmap"]


def mitsuba(feature: str):
    """The ``mitsuba`` module, set to its CPU variant; a one-line error naming ``feature`` and
    the extra when it is not installed."""
    require("render", feature)
    import mitsuba as mi

    if mi.variant() is None:
        mi.set_variant(os.environ.get("PHOTOCAL_MITSUBA_VARIANT") or default_variant())
        mi.set_log_level(mi.LogLevel.Error)
    return mi


LLVM_MIN = 16  # Dr.Jit's code generation aborts the process with LLVM 14 and 15 on AVX-512


def usable_libllvm() -> str | None:
    """A libLLVM (version 16 or newer) that Mitsuba's vectorised CPU variant can compile with:
    ``$DRJIT_LIBLLVM_PATH``, else the newest one installed (Debian: ``apt install
    libllvm19``); None when there is none."""
    import glob
    import re

    given = os.environ.get("DRJIT_LIBLLVM_PATH")
    if given:
        return given
    found = []
    for path in glob.glob("/usr/lib/*/libLLVM*.so*") + glob.glob(
        "/usr/lib/llvm-*/lib/libLLVM*.so*"
    ):
        m = re.search(r"libLLVM(?:-|\.so\.)(\d+)", os.path.basename(path))
        if m and int(m.group(1)) >= LLVM_MIN:
            found.append((int(m.group(1)), path))
    return max(found)[1] if found else None


def default_variant() -> str:
    """``llvm_ad_rgb`` (vectorised over all cores: 3-5x faster) where a usable libLLVM is
    installed, else ``scalar_rgb``; ``$PHOTOCAL_MITSUBA_VARIANT`` overrides it."""
    lib = usable_libllvm()
    if lib is None:
        return "scalar_rgb"
    os.environ["DRJIT_LIBLLVM_PATH"] = lib
    return "llvm_ad_rgb"


def render(mi, scene: dict, seed: int, all_channels: bool = False) -> np.ndarray:
    """Render a scene dictionary -> float32 ``(H, W, 3)`` (or ``(H, W)``) in photocal's frame;
    ``all_channels`` keeps every channel the integrator writes (an ``aov`` integrator's albedo
    and normals after the colour)."""
    img = np.array(mi.render(mi.load_dict(scene), seed=seed), dtype=np.float32)
    # Mitsuba's look_at camera has its x axis to the image's left: mirror into photocal's frame.
    if all_channels or img.shape[2] < 3:
        return img[:, ::-1]
    return img[:, ::-1, :3]


def perspective_sensor(mi, camera, camera_height: float, spp: int, box: bool = True) -> dict:
    """A Mitsuba sensor for a photocal :class:`~photocal.camera.Camera` standing
    ``camera_height`` above the world's origin (y up); its image is photocal's once
    :func:`render` has mirrored it."""
    t = mi.ScalarTransform4f
    c = np.array([0.0, camera_height, 0.0])
    fwd = camera.R.T @ np.array([0.0, 0.0, 1.0])
    up = camera.R.T @ np.array([0.0, 1.0, 0.0])
    return {
        "type": "perspective",
        "fov_axis": "y",
        "fov": math.degrees(camera.vfov),
        "to_world": t().look_at(origin=c.tolist(), target=(c + fwd).tolist(), up=up.tolist()),
        "film": {
            "type": "hdrfilm",
            "width": camera.width,
            "height": camera.height,
            "rfilter": {"type": "box" if box else "gaussian"},
            "pixel_format": "rgb",
        },
        "sampler": {"type": "independent", "sample_count": spp},
    }


def denoiser():
    """Intel Open Image Denoise's ``denoise`` function (``pyoidn``), or None if not installed."""
    try:
        from pyoidn import denoise
    except ImportError:
        return None
    return denoise


def to_mitsuba_envmap(pano: np.ndarray, yaw: float = 0.0) -> np.ndarray:
    """Resample a panorama in photocal's convention (docs/CONVENTIONS.md; ``yaw`` = the
    longitude the camera faces) into Mitsuba's envmap parameterisation for the camera's world
    frame."""
    h, w = pano.shape[:2]
    u, v = np.meshgrid((np.arange(w) + 0.5) / w, (np.arange(h) + 0.5) / h)
    phi, theta = 2 * np.pi * u, np.pi * v  # Mitsuba: u = atan2(x, -z) / 2pi, v = acos(y) / pi
    d = np.stack([np.sin(theta) * np.sin(phi), np.cos(theta), -np.sin(theta) * np.cos(phi)], -1)
    col, row = equirect_pixel(*lonlat(d @ yaw_matrix(yaw).T), w, h)
    col, row = col.astype(np.float32), row.astype(np.float32)
    img = np.clip(np.ascontiguousarray(pano[..., :3], dtype=np.float32), 0.0, None)
    wrapped = np.concatenate([img[:, -1:], img, img[:, :1]], 1)  # the seam wraps
    return cv2.remap(wrapped, col + 1, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
