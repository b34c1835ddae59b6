"""Virtual 3D object insertion, physically based, with Mitsuba 3 on the CPU (``rendering``).

A mesh stands upright on the ground plane at a chosen image point, seen by the photo's camera
(vfov, pitch, roll) at a given height above the ground, lit by an environment map (the panorama
the photo was cut from, or a default sky with a sun). Mitsuba has no shadow catcher, so the object
is composited by differential rendering: the plane with the object and the plane alone are path
traced with the same random numbers, the object as a black occluder; on the photo, each pixel is
multiplied by their ratio (the object's shadow; 1 wherever the object takes no light away) and the
object itself, rendered with its material, is pasted where it covers (an antialiased coverage
mask), its exposure matched to the photo's ground.

World frame (docs/CONVENTIONS.md): y up, the camera at ``(0, h, 0)`` with ``R = Rz(roll) Rx(pitch)``
mapping world to camera coordinates, looking along its +z.
"""

from __future__ import annotations

import functools
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..camera import Camera
from ..colour import LUMINANCE, display_decode, display_encode
from ..rendering import denoiser, mitsuba, perspective_sensor, render, to_mitsuba_envmap
from ..spherical import direction, equirect_grid
from .lighting import ground_patch, upward_irradiance

__all__ = [
    "insert_object",
    "object_mask",
    "DEFAULT_SPP",
    "InsertResult",
    "ground_point",
    "default_sky",
]

MAX_DISTANCE = 500.0  # metres: a point further away is too close to the horizon to place


# Samples per pixel of an insertion, denoised: cleaner than 64 without the denoiser, in a
# quarter of the time (docs/BENCHMARKS.md, "Object insertion").
DEFAULT_SPP = 32
MASK_SPP = 128  # the object's coverage inside its box (cheap: one bounce, a few pixels)


def check_inside(x: float, y: float, width: int, height: int) -> None:
    """``ValueError`` where pixel ``(x, y)`` lies outside a ``width`` x ``height`` image."""
    if not (0 <= x <= width and 0 <= y <= height):
        raise ValueError(f"point ({x:g}, {y:g}) lies outside the {width}x{height} image")


def ground_point(camera: Camera, x: float, y: float, camera_height: float) -> np.ndarray:
    """The world point on the ground (y = 0) seen at pixel ``(x, y)``; ``ValueError`` above the
    horizon."""
    check_inside(x, y, camera.width, camera.height)
    if not camera_height > 0:
        raise ValueError(f"camera height must be positive, got {camera_height}")
    ray = camera.pixels_to_world(np.array([[x, y]], float))[0]
    if ray[1] >= 0:
        raise ValueError(
            f"point ({x:g}, {y:g}) lies at or above the horizon: there is no ground "
            "there to stand an object on"
        )
    t = camera_height / -ray[1]
    if t > MAX_DISTANCE:
        raise ValueError(
            f"point ({x:g}, {y:g}) lies too close to the horizon (the ground there "
            f"is {t:.0f} m away)"
        )
    return np.array([0.0, camera_height, 0.0]) + t * ray


def default_sky(
    width: int = 1024, sun_elevation_deg: float = 40.0, sun_azimuth_deg: float = 135.0
) -> np.ndarray:
    """A clear-sky environment in photocal's panorama convention: a blue gradient, a sun (its
    azimuth measured like yaw, 135 = behind the camera on the right, so shadows fall towards the
    viewer and to the left), a grey ground below the horizon."""
    lon, lat = equirect_grid(width, width // 2)
    up = np.clip(np.sin(lat), 0, 1)[..., None]
    zenith, horizon = np.array([0.25, 0.45, 0.95]), np.array([0.85, 0.9, 1.0])
    sky = horizon + (zenith - horizon) * up**0.5
    img = np.where(lat[..., None] > 0, sky, np.array([0.18, 0.17, 0.16])).astype(np.float32)
    e, a = math.radians(sun_elevation_deg), math.radians(sun_azimuth_deg)
    sun, d = direction(a, e), direction(lon, lat)
    disc = d @ sun > math.cos(math.radians(2.0))
    img[disc] = 2000.0 * np.array([1.0, 0.95, 0.85])  # ~6x the sky's light on the ground
    return img


@functools.lru_cache(maxsize=4)
def _default_env(yaw: float) -> np.ndarray:
    """:func:`default_sky` as Mitsuba's environment map (made once: a batch of insertions
    reuses it)."""
    return to_mitsuba_envmap(default_sky(), yaw)  # Bitmap copies it: nothing writes to it


@dataclass
class InsertResult:
    image: np.ndarray  # uint8 RGB, the input's size
    mask: np.ndarray  # float32 object coverage in [0, 1]
    base_px: tuple[float, float]  # where the object's base point projects
    ground_point: np.ndarray  # world position of the base, metres
    seconds: float


def _object_dict(mi, mesh, ply: Path, p: np.ndarray, yaw_deg: float, albedo, roughness) -> dict:
    tr = mi.ScalarTransform4f
    # Smooth normals, split at creases: normals averaged across a sharp edge (a cone's rim)
    # tilt away from the camera on the surfaces beside it, which then render black.
    mesh.smooth_shaded.export(ply)
    return {
        "type": "ply",
        "filename": str(ply),
        "to_world": tr().translate(p.tolist()) @ tr().rotate([0, 1, 0], yaw_deg),
        "bsdf": {
            "type": "principled",
            "base_color": {"type": "rgb", "value": albedo},
            "roughness": roughness,
        },
    }


def _crop_sensor(mi, camera: Camera, camera_height: float, spp: int, box) -> dict:
    """A sensor whose image starts with the pixels ``x0 <= x < x1, y0 <= y < y1`` of ``box``
    (cut them out with :func:`_in_box`).

    Not the film's crop window: Mitsuba compiles a new kernel for every crop size and offset
    (~0.3 s each, and every object has its own box). Here the film is a power of two on each
    side and the box is reached by the camera's principal point and field of view, which
    Mitsuba keeps out of its kernels: a few sizes, compiled once."""
    x0, x1, y0, y1 = box
    cw, ch = (max(32, 1 << int(math.ceil(math.log2(n)))) for n in (x1 - x0, y1 - y0))
    sensor = perspective_sensor(mi, camera, camera_height, spp)
    # The film's centre against the principal point, in film sizes (Mitsuba's film is mirrored
    # in x relative to photocal's image, see rendering.render).
    dx = camera.width / 2 - x0 - cw / 2
    dy = camera.height / 2 - y0 - ch / 2
    sensor.update(
        fov=math.degrees(2 * math.atan(ch / 2 / camera.focal_px)),
        principal_point_offset_x=dx / cw,
        principal_point_offset_y=-dy / ch,
    )
    sensor["film"].update(width=cw, height=ch)
    return sensor


def _in_box(image: np.ndarray, box) -> np.ndarray:
    """The box's pixels of a :func:`_crop_sensor` render."""
    return image[: box[3] - box[2], : box[1] - box[0]]


def _mask(mi, obj: dict, camera: Camera, camera_height: float, spp: int, seed: int, box=None):
    """The object's antialiased coverage, the whole image or (``box``) only inside a box."""
    sensor = perspective_sensor(mi, camera, camera_height, spp)
    if box is not None:
        sensor = _crop_sensor(mi, camera, camera_height, spp, box)
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 1},
        "sensor": sensor,
        "object": {  # face normals: the coverage is the geometry's, whatever the shading's
            **obj,
            "face_normals": True,
            "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [1, 1, 1]}},
        },
    }
    cover = np.clip(render(mi, scene, seed)[..., 0], 0.0, 1.0)
    if box is None:
        return cover
    full = np.zeros((camera.height, camera.width), np.float32)
    full[box[2] : box[3], box[0] : box[1]] = _in_box(cover, box)
    return full


def object_mask(
    camera: Camera,
    at: tuple[float, float],
    mesh,
    camera_height: float = 1.6,
    yaw_deg: float = 0.0,
    spp: int = 16,
    seed: int = 0,
) -> np.ndarray:
    """The antialiased image coverage ``(H, W)`` of ``mesh`` standing at pixel ``at``."""
    mi = mitsuba("object insertion")
    p = ground_point(camera, float(at[0]), float(at[1]), camera_height)
    with tempfile.TemporaryDirectory() as tmp:
        obj = _object_dict(mi, mesh, Path(tmp) / "object.ply", p, yaw_deg, (1, 1, 1), 0.5)
        return _mask(mi, obj, camera, camera_height, spp, seed)


def _shadow_ratio(shadowed: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """How much of the ground's light the object takes away, per pixel and channel (0-1):
    the plane rendered with the object as a black occluder over the plane alone, each lightly
    blurred (the same random numbers: the plane's own noise cancels)."""
    smooth = [cv2.GaussianBlur(x, (0, 0), 1.0) for x in (shadowed, plane)]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(smooth[1] > 1e-8, smooth[0] / smooth[1], 1.0)
    return np.clip(ratio, 0.0, 1.0).astype(np.float32)


def _box_of(where: np.ndarray, margin: int) -> tuple[int, int, int, int] | None:
    """``(x0, x1, y0, y1)``: the box of the true pixels of ``where`` grown by ``margin`` and
    kept inside the image (None where none is true)."""
    rows, cols = np.nonzero(where)
    if not len(rows):
        return None
    h, w = where.shape[:2]
    return (max(0, int(cols.min()) - margin), min(w, int(cols.max()) + margin + 1),
            max(0, int(rows.min()) - margin), min(h, int(rows.max()) + margin + 1))  # fmt: skip


def _denoise_shadow(ratio: np.ndarray, oidn, margin: int = 16) -> None:
    """Denoise a shadow ratio image in place, over the box (grown by ``margin``) of what the
    shadow darkens: the rest is exactly 1 (the plane's noise cancels) and stays so."""
    box = _box_of((ratio < 0.985).any(-1), margin)
    if box is None:
        return
    x0, x1, y0, y1 = box
    part = np.ascontiguousarray(ratio[y0:y1, x0:x1], dtype=np.float32)
    ratio[y0:y1, x0:x1] = np.clip(oidn(part), 0.0, 1.0)


def _matched_exposure(photo, plane_only, ratio, mask, at) -> np.ndarray:
    """Per channel, what the rendered plane's light must be scaled by to match the photo's
    ground around the base: the brightness ratio, and for white balance the same ratio per
    channel (the ground's colour is the plane's albedo, so what differs is the light's colour),
    kept within a factor 2 of it."""
    h, w = photo.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w]
    near = ((xs - at[0]) ** 2 + (ys - at[1]) ** 2 < (0.25 * h) ** 2) & (mask == 0)
    steady = near & np.all(ratio == 1.0, axis=-1) & (plane_only @ LUMINANCE > 1e-6)
    if steady.sum() < 10:
        steady = near | (mask == 0)
    k = float(
        np.median(photo[steady] @ LUMINANCE) / max(np.median(plane_only[steady] @ LUMINANCE), 1e-8)
    )
    per_channel = np.median(photo[steady], 0) / np.maximum(np.median(plane_only[steady], 0), 1e-8)
    return np.clip(per_channel, 0.5 * k, 2.0 * k).astype(np.float32)


def insert_object(
    image: np.ndarray,
    camera: Camera,
    at: tuple[float, float],
    mesh,
    camera_height: float = 1.6,
    yaw_deg: float = 0.0,
    envmap: np.ndarray | None = None,
    envmap_yaw: float = 0.0,
    spp: int = DEFAULT_SPP,
    albedo: tuple[float, float, float] = (0.75, 0.75, 0.75),
    roughness: float = 0.35,
    seed: int = 0,
    progress: bool = False,
    on_progress=None,
    match_exposure: bool = True,
    denoise: bool | None = None,
) -> InsertResult:
    """Render ``mesh`` (a ``trimesh.Trimesh`` standing on y = 0, see ``load_mesh``) into
    ``image`` (uint8 RGB) at pixel ``at``; ``envmap`` is an equirectangular float image in
    photocal's convention (linear light), ``envmap_yaw`` the longitude the photo faces.
    ``progress`` shows a bar on stderr over the four renders; ``on_progress(fraction)``, where
    given, is called after each (a service's job state). ``match_exposure`` scales the object
    so that the rendered ground matches the photo's around its base, brightness and white
    balance (for an environment at another exposure than the photo: a sky, a panorama);
    ``False`` keeps the environment's own scale (one made from the photo itself).
    ``denoise`` passes the object (with its albedo and normals) and the shadow through Intel
    Open Image Denoise, which lets a low sample count look like a high one; None: where
    ``pyoidn`` is installed."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    mi = mitsuba("object insertion")
    oidn = denoiser() if denoise is not False else None
    if denoise and oidn is None:
        raise RuntimeError("denoising needs pyoidn: pip install 'photocal[render]'")
    h, w = image.shape[:2]
    if (camera.width, camera.height) != (w, h):
        camera = camera.scaled(w, h)
    p = ground_point(camera, float(at[0]), float(at[1]), camera_height)
    env = _default_env(envmap_yaw) if envmap is None else to_mitsuba_envmap(envmap, envmap_yaw)

    photo = display_decode(image.astype(np.float32) / 255.0)
    size = float(np.max(mesh.extents))
    # Ground colour for the light the plane bounces onto the object: the photo around the point.
    patch = ground_patch(photo, at)
    if envmap is not None and not match_exposure:
        # The environment shares the photo's exposure (it was made from it): the ground's
        # albedo is its radiance over the light falling on it, pi L / E.
        ground_rgb = np.clip(np.pi * patch.mean(0) / upward_irradiance(envmap), 0.02, 0.9)
    else:
        ground_rgb = np.clip(patch.mean(0) * 1.0, 0.03, 0.9)

    tr = mi.ScalarTransform4f
    with tempfile.TemporaryDirectory() as tmp:
        obj = _object_dict(mi, mesh, Path(tmp) / "object.ply", p, yaw_deg, albedo, roughness)
        plane = {
            "type": "rectangle",
            "to_world": tr().translate(p.tolist())
            @ tr().rotate([1, 0, 0], -90)
            @ tr().scale(max(60.0 * size, 2.0 * float(np.hypot(p[0], p[2])))),
            "bsdf": {
                "type": "diffuse",
                "reflectance": {"type": "rgb", "value": ground_rgb.tolist()},
            },
        }
        emitter = {"type": "envmap", "bitmap": mi.Bitmap(env)}
        base = {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": 6},
            "sensor": perspective_sensor(mi, camera, camera_height, spp),
            "env": emitter,
            "ground": plane,
        }
        bar = tqdm(total=4, desc="rendering", unit="pass", file=sys.stderr, disable=not progress)

        def passed():
            bar.update(1)
            if on_progress is not None:
                on_progress(bar.n / bar.total)

        bar.set_postfix_str("coverage")
        # Where the object is (a quick look at the whole image), then its edges, finely
        # sampled inside its box: the composite's silhouette is as smooth as the reference's.
        box = _box_of(_mask(mi, obj, camera, camera_height, 4, seed) > 0, 2)
        if box is None:
            raise ValueError(f"the object at ({at[0]:g}, {at[1]:g}) is not visible in the image")
        mask = _mask(mi, obj, camera, camera_height, MASK_SPP, seed, box)
        passed()
        # The shadow: the plane with the object as a black occluder against the plane alone,
        # same random numbers. A black occluder only takes light away, so the light the object
        # would reflect onto the ground (faint, and the source of fireflies at low sample
        # counts) is left out.
        black = {
            **obj,
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0, 0, 0]}},
        }
        # First the whole image at a few samples (where the shadow falls; the ground's
        # brightness for the exposure), then the shadow's box at the full count.
        bar.set_postfix_str("shadow")
        quick = {**base, "sensor": perspective_sensor(mi, camera, camera_height, 4)}
        plane_only = render(mi, quick, seed)
        where = _shadow_ratio(render(mi, {**quick, "object": black}, seed), plane_only) < 0.985
        shade = _box_of(where.any(-1) | (mask > 0), 16)
        passed()
        bar.set_postfix_str("ground")
        fine = {**base, "sensor": _crop_sensor(mi, camera, camera_height, spp, shade)}
        ratio = np.ones_like(plane_only)
        ratio[shade[2] : shade[3], shade[0] : shade[1]] = _shadow_ratio(
            _in_box(render(mi, {**fine, "object": black}, seed), shade),
            _in_box(render(mi, fine, seed), shade),
        )
        passed()
        # The object itself, rendered only inside its box.
        x0, x1, y0, y1 = box
        crop_sensor = _crop_sensor(mi, camera, camera_height, spp, box)
        bar.set_postfix_str("object")
        scene = {**base, "sensor": crop_sensor, "object": obj}
        if oidn is None:
            appearance = _in_box(render(mi, scene, seed), box)
        else:  # the colour with the albedo and normals the denoiser is guided by
            scene["integrator"] = {
                "type": "aov",
                "aovs": "albedo:albedo,nn:sh_normal",
                "colour": base["integrator"],
            }
            layers = _in_box(render(mi, scene, seed, all_channels=True), box)
            appearance = oidn(
                np.ascontiguousarray(layers[..., :3]),
                np.ascontiguousarray(np.clip(layers[..., 3:6], 0, 1)),
                np.ascontiguousarray(np.clip(layers[..., 6:9], -1, 1)),
                hdr=True,
            )
        passed()
        bar.close()

    if oidn is not None:  # the shadow's own noise (the plane's cancels in the ratio)
        _denoise_shadow(ratio, oidn)
    ratio[ratio > 0.985] = 1.0  # below about one grey level: the photo stays as it is
    if envmap is not None and not match_exposure:  # already the photo's exposure: kept
        k_rgb = np.ones(3, np.float32)
    else:
        k_rgb = _matched_exposure(photo, plane_only, ratio, mask, at)

    obj_lin = np.zeros_like(photo)
    obj_lin[y0:y1, x0:x1] = appearance
    m = mask[..., None]
    out_lin = m * (k_rgb * obj_lin) + (1 - m) * photo * ratio
    out = np.round(display_encode(out_lin) * 255.0).astype(np.uint8)
    untouched = (mask == 0) & np.all(ratio == 1.0, axis=-1)
    out[untouched] = image[untouched]  # bit-exact where nothing changed

    base_px = camera.world_to_pixels((p - np.array([0.0, camera_height, 0.0]))[None])[0]
    return InsertResult(
        out, mask, (float(base_px[0]), float(base_px[1])), p, time.perf_counter() - t0
    )
