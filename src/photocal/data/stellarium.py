"""Stellarium's landscapes as gravity-aligned equirectangular panoramas with a real sky.

Debian's ``stellarium-data`` ships real 360-degree ground photographs with a transparent sky,
each described by a ``landscape.ini``. Two of its layouts are read here, the way Stellarium
itself draws them (``src/core/modules/Landscape.cpp``):

- ``spherical``: one equirectangular texture covering altitudes ``maptex_bottom`` (default -90)
  to ``maptex_top`` (default +90), turned by ``angle_rotatez``;
- ``old_style``: ``nbside`` textures around a cylinder between the altitudes
  ``decor_angle_shift`` and ``+ decor_alt_angle`` (heights ``sin`` or, with ``tan_mode``,
  ``tan`` of those angles unless the landscape is ``calibrated``), plus a ground texture on a
  horizontal disc at ``ground_angle_shift``.

Only the altitude mapping decides the crops' labels; the azimuth conventions only decide
whether the sides and the ground meet, and they follow Stellarium's. The transparent sky is
filled with the upper part of a real HDR sky (training-split panoramas only) and the landscape
is brought to linear light, so the result is an HDR panorama like the other sources.
"""

from __future__ import annotations

import configparser
import math
from pathlib import Path

import cv2
import numpy as np

from ..colour import LUMINANCE, display_decode
from ..spherical import equirect_grid, equirect_pixel

__all__ = ["read_landscape_ini", "landscape_rgba", "composite_sky", "native_width"]


def read_landscape_ini(path: str | Path) -> dict:
    parser = configparser.ConfigParser(
        inline_comment_prefixes=(";",),
        comment_prefixes=(";", "#"),
        strict=False,
        interpolation=None,
    )
    parser.read(path, encoding="utf-8")
    if "landscape" not in parser:
        raise ValueError(f"{path}: no [landscape] section")
    return dict(parser["landscape"])


def _flag(ini: dict, key: str) -> bool:
    return ini.get(key, "false").strip().lower() in ("1", "true", "yes")


def _num(ini: dict, key: str, default: float = 0.0) -> float:
    return float(ini.get(key, default))


def _load_texture(path: Path) -> np.ndarray:
    """A texture as linear-light float32 RGBA, row 0 at the top."""
    from PIL import Image

    with Image.open(path) as im:
        rgba = np.asarray(im.convert("RGBA"), dtype=np.float32) / 255.0
    rgba[..., :3] = display_decode(rgba[..., :3])
    return rgba


def _sample(tex: np.ndarray, u: np.ndarray, v: np.ndarray, wrap_u: bool = False) -> np.ndarray:
    """Bilinear lookup at OpenGL texture coordinates (v = 0 at the bottom row), any shape."""
    h, w = tex.shape[:2]
    shape, n = u.shape, u.size
    cols = 4096
    pad = (-n) % cols
    x = np.pad((u.ravel() * w - 0.5), (0, pad)).astype(np.float32).reshape(-1, cols)
    y = np.pad(((1.0 - v.ravel()) * h - 0.5), (0, pad)).astype(np.float32).reshape(-1, cols)
    border = cv2.BORDER_WRAP if wrap_u else cv2.BORDER_REPLICATE
    out = cv2.remap(tex, x, y, cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(-1, tex.shape[2])[:n].reshape(shape + (tex.shape[2],))


def _directions(width: int) -> tuple[np.ndarray, np.ndarray]:
    """Longitude (positive to the right) and latitude of every pixel centre, in radians."""
    return equirect_grid(width, width // 2)


def native_width(folder: str | Path, cap: int = 2048) -> int:
    """The equirectangular width of the landscape's own angular resolution, rounded down to a
    power of two (a crop is never sampled finer than the photograph holds; see the sharpness
    trap, docs/DATASET.md)."""
    folder = Path(folder)
    ini = read_landscape_ini(folder / "landscape.ini")
    from PIL import Image

    if ini["type"] == "spherical":
        with Image.open(folder / ini["maptex"]) as im:
            px_per_rad = im.size[0] / (2 * math.pi)
    elif ini["type"] == "old_style":
        with Image.open(folder / ini["tex0"]) as im:
            side = 2 * math.pi / (int(ini["nbside"]) * int(ini.get("nb_decor_repeat", 1)))
            px_per_rad = im.size[0] / side
    else:
        raise ValueError(f"{folder}: landscape type {ini['type']!r} is not supported")
    return int(min(cap, 2 ** math.floor(math.log2(px_per_rad * 2 * math.pi) + 1e-9)))


def landscape_rgba(folder: str | Path, width: int) -> np.ndarray:
    """The landscape of ``folder`` as a ``width x width/2`` linear RGBA equirect (alpha = land)."""
    folder = Path(folder)
    ini = read_landscape_ini(folder / "landscape.ini")
    lon, lat = _directions(width)
    kind = ini.get("type")
    if kind == "spherical":
        return _spherical(folder, ini, lon, lat)
    if kind == "old_style":
        return _old_style(folder, ini, lon, lat)
    raise ValueError(f"{folder}: landscape type {kind!r} is not supported")


def _spherical(folder: Path, ini: dict, lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    tex = _load_texture(folder / ini["maptex"])
    top = math.radians(_num(ini, "maptex_top", 90.0))
    bottom = math.radians(_num(ini, "maptex_bottom", -90.0))
    az = lon - math.radians(_num(ini, "angle_rotatez"))
    u = np.mod(az / (2 * math.pi) + 0.5, 1.0)
    v = (np.clip(lat, bottom, None) - bottom) / (top - bottom)
    out = _sample(tex, u, v, wrap_u=True)
    out[lat > top] = 0.0
    return out


def _old_style(folder: Path, ini: dict, lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    tan_mode, calibrated = _flag(ini, "tan_mode"), _flag(ini, "calibrated")
    nbside = int(ini["nbside"])
    repeat = int(ini.get("nb_decor_repeat", 1))
    shift = math.radians(_num(ini, "decor_angle_shift"))
    alt = math.radians(_num(ini, "decor_alt_angle"))
    # Height on the unit cylinder (tan of the altitude) -> texture fraction, as Stellarium.
    h = np.tan(np.clip(lat, -1.55, 1.55))
    if calibrated and not tan_mode:
        frac = (lat - shift) / alt
    elif calibrated:
        frac = (h - math.tan(shift)) / (math.tan(shift + alt) - math.tan(shift))
    else:
        s = math.tan if tan_mode else math.sin
        frac = (h - s(shift)) / s(alt)

    out = np.zeros(lat.shape + (4,), np.float32)
    # Sides: azimuth measured from the first side, turned by decor_angle_rotatez.
    step = 2 * math.pi / (nbside * repeat)
    az = np.mod(lon - math.radians(_num(ini, "decor_angle_rotatez")), 2 * math.pi)
    side = (az // step).astype(int) % nbside
    fu = np.mod(az, step) / step
    in_band = (frac >= 0) & (frac <= 1)
    textures = {}
    for i in range(nbside):
        name, x0, y0, x1, y1 = ini[f"side{i}"].split(":")
        x0, y0, x1, y1 = map(float, (x0, y0, x1, y1))
        key = ini[name.strip()]
        if key not in textures:
            textures[key] = _load_texture(folder / key)
        sel = in_band & (side == i)
        if sel.any():
            u = x0 + fu[sel] * (x1 - x0)
            v = y0 + frac[sel] * (y1 - y0)
            out[sel] = _sample(textures[key], u, v)

    # Ground: a horizontal disc of radius 1 at height s(ground_angle_shift), drawn first.
    gshift = math.radians(_num(ini, "ground_angle_shift"))
    vshift = (math.tan if (tan_mode or calibrated) else math.sin)(gshift)
    below = (lat < 0) & (out[..., 3] < 1.0)
    if "groundtex" in ini and below.any():
        ground = _load_texture(folder / ini["groundtex"])
        t = vshift / np.sin(lat[below])
        x = t * np.cos(lat[below]) * np.sin(lon[below])
        y = t * np.cos(lat[below]) * np.cos(lon[below])
        rot = -math.radians(_num(ini, "ground_angle_rotatez"))
        xm = math.cos(rot) * x - math.sin(rot) * y
        ym = math.sin(rot) * x + math.cos(rot) * y
        r = np.hypot(xm, ym)
        scale = np.where(r > 1.0, 1.0 / np.maximum(r, 1e-9), 1.0)  # gap: the disc's rim
        g = _sample(ground, 0.5 + 0.5 * xm * scale, 0.5 + 0.5 * ym * scale)
        if "ground" not in ini:
            g[..., 3] = 1.0
        side_px = out[below]
        a = side_px[:, 3:4]
        out[below] = np.concatenate(
            [side_px[:, :3] * a + g[:, :3] * (1 - a) * g[:, 3:4], a + (1 - a) * g[:, 3:4]], axis=1
        )
    return out


def composite_sky(
    land: np.ndarray, sky: np.ndarray, yaw: float = 0.0, sky_to_land: float = 3.0
) -> np.ndarray:
    """Fill the landscape's transparent part with a real sky; returns linear RGB float32.

    The sky panorama's band from 20 deg of altitude to the zenith is stretched over altitudes
    -10 to 90 (so the source's own ground and skyline never show), turned by ``yaw``, and scaled
    so its median luminance is ``sky_to_land`` times that of the land near the horizon.
    """
    h, w = land.shape[:2]
    lon, lat = _directions(w)
    lat_src = np.radians(20.0) + (np.clip(lat, np.radians(-10.0), None) + np.radians(10.0)) * (
        70.0 / 100.0
    )
    sh, sw = sky.shape[:2]
    x, y = equirect_pixel(np.mod(lon + yaw + math.pi, 2 * math.pi) - math.pi, lat_src, sw, sh)
    x, y = x.astype(np.float32), y.astype(np.float32)
    filled = cv2.remap(
        np.ascontiguousarray(sky[..., :3], np.float32),
        x,
        y,
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    )
    lum = lambda im: im @ LUMINANCE  # noqa: E731
    alpha = land[..., 3:4]
    near = (np.abs(lat) < np.radians(20.0)) & (alpha[..., 0] > 0.99)
    land_level = float(np.median(lum(land[..., :3])[near])) if near.any() else 0.18
    sky_part = alpha[..., 0] < 0.5
    sky_level = float(np.median(lum(filled)[sky_part])) if sky_part.any() else 1.0
    filled *= sky_to_land * land_level / max(sky_level, 1e-6)
    return (land[..., :3] * alpha + filled * (1.0 - alpha)).astype(np.float32)
