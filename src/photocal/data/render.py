"""Rendered training panoramas: random streets, rooms, corridors, halls and fields, path traced.

33 real scenes are too few (docs/DATASET.md); geometry — vanishing lines, horizons, ground planes —
is what the network must learn, and a renderer can vary it without end. Each scene is drawn from
its own seed: a kind, a layout of boxes, cylinders and planes with procedural textures (facades
with window grids, tiles, asphalt, grass), and, outdoors, one of the real HDR panoramas of the
*training* split as sky and light (never a validation or test scene); indoors, ceiling lights.
The panorama is rendered as six 90° cube faces from an eye height of 1.4-1.8 m with Mitsuba 3
(``scalar_rgb``) and resampled to an equirectangular image in photocal's convention.

    photocal data render OUT --panoramas PANOS --n 300 [--width 1024 --spp 16 --seed 0]
                         [--generator 2]

A second generator (``--generator 2``, ``random_scene_with_terrain``) adds squares, sloped
streets and hills, people, photographed ground and eye heights of 0.5-8 m. Each generator draws
the same scene from the same seed for good (a test checks recorded seeds), so the scenes a model
was trained on can be rendered again.

OUT/manifest.json lists the panoramas like ``photocal data fetch`` does (scene ``render-NNNNN``,
source ``render``, the seed and kind, licence CC0-1.0) so ``photocal data build --extra OUT``
can mix them in; a rerun renders only what is missing.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from ..spherical import cube_to_equirect

__all__ = [
    "render_panorama",
    "render_sky_mask",
    "training_skies",
    "random_scene",
    "random_scene_with_terrain",
    "render_scenes",
    "GENERATORS",
    "KINDS",
    "KINDS_WITH_TERRAIN",
    "FACES",
]

KINDS = ("street", "room", "corridor", "hall", "field")
# Cube faces as (forward, up) in world coordinates (x right, y up, z forward).
FACES = (
    ((0, 0, 1), (0, 1, 0)),
    ((1, 0, 0), (0, 1, 0)),
    ((0, 0, -1), (0, 1, 0)),
    ((-1, 0, 0), (0, 1, 0)),
    ((0, 1, 0), (0, 0, -1)),
    ((0, -1, 0), (0, 0, 1)),
)


def faces_to_equirect(faces: list[np.ndarray], width: int) -> np.ndarray:
    """Six square faces rendered with ``FACES`` (90° field of view) -> equirectangular image."""
    return cube_to_equirect(faces, FACES, width)


def render_panorama(
    scene: dict,
    eye: tuple[float, float, float],
    width: int = 1024,
    spp: int = 16,
    seed: int = 0,
    per_face=None,
) -> np.ndarray:
    """Path trace ``scene`` (a Mitsuba scene dict without a sensor) as an equirectangular
    float32 panorama seen from ``eye``; ``per_face`` maps each rendered cube face before the
    faces are resampled (a test on raw values must not see interpolated ones)."""
    from ..rendering import mitsuba, render

    mi = mitsuba("rendering training scenes")
    tr = mi.ScalarTransform4f
    size = max(8, width // 4)
    faces = []
    for forward, up in FACES:
        target = (np.asarray(eye) + np.asarray(forward)).tolist()
        sensor = {
            "type": "perspective",
            "fov_axis": "x",
            "fov": 90.0,
            "to_world": tr().look_at(origin=list(eye), target=target, up=list(up)),
            "film": {
                "type": "hdrfilm",
                "width": size,
                "height": size,
                "rfilter": {"type": "box"},
                "pixel_format": "rgb",
            },
            "sampler": {"type": "independent", "sample_count": spp},
        }
        face = render(mi, {**scene, "sensor": sensor}, seed)
        faces.append(face if per_face is None else per_face(face))
    return faces_to_equirect(faces, width)


def render_sky_mask(scene: dict, eye: tuple[float, float, float], width: int = 1024) -> np.ndarray:
    """Where ``scene`` seen from ``eye`` shows its sky: an equirectangular float32 ``(H, W)``
    share of each pixel's rays that hit nothing (the renderer's ground truth; 1 = sky)."""
    depth_only = {**scene, "integrator": {"type": "aov", "aovs": "dd.y:depth"}}

    def missed(face):  # a depth of 0: the ray hit nothing (before any resampling)
        return (face[..., :1] <= 0).astype(np.float32)

    # one ray a pixel at twice the size, area-averaged: a sky share at the skyline's pixels
    sky = render_panorama(depth_only, eye, 2 * width, spp=1, per_face=missed)[..., 0]
    return cv2.resize(np.clip(sky, 0, 1), (width, width // 2), interpolation=cv2.INTER_AREA)


def training_skies(
    panoramas: str | Path, val_scenes: int = 4, test_scenes: int = 4, split_seed: int = 0
) -> list[Path]:
    """The panoramas of ``panoramas`` that light rendered scenes: its training split, as
    ``photocal data build`` with the same ``val_scenes``, ``test_scenes`` and seed assigns it."""
    from .build import assign_splits
    from .sources import read_manifest

    panoramas = Path(panoramas)
    real = read_manifest(panoramas)
    split = assign_splits(real, val_scenes, test_scenes, split_seed)
    skies = sorted({panoramas / r["file"] for r in real if split[r["scene"]] == "train"})
    if not skies:
        raise ValueError(f"{panoramas}: no training panoramas to light the scenes with")
    return skies


# --------------------------------------------------------------------------- textures
def _texture(mi, image: np.ndarray, repeat: tuple[float, float] = (1.0, 1.0)) -> dict:
    tr = mi.ScalarTransform4f
    return {
        "type": "bitmap",
        "bitmap": mi.Bitmap(np.ascontiguousarray(image, np.float32)),
        "to_uv": tr().scale([repeat[0], repeat[1], 1.0]),
        "raw": True,
    }


def _facade(rng, floors: int, bays: int) -> np.ndarray:
    wall = rng.uniform(0.15, 0.75, 3) * rng.uniform(0.6, 1.0)
    glass = rng.uniform(0.02, 0.25, 3)
    px = 16
    img = np.empty((floors * px, bays * px, 3), np.float32)
    img[:] = wall
    ww, wh = rng.uniform(0.35, 0.8), rng.uniform(0.35, 0.7)
    x0, x1 = int(px * (1 - ww) / 2), int(px * (1 + ww) / 2)
    y0, y1 = int(px * (1 - wh) / 2), int(px * (1 + wh) / 2)
    for f in range(floors):
        for b in range(bays):
            lit = rng.random() < 0.15
            img[f * px + y0 : f * px + y1, b * px + x0 : b * px + x1] = glass * (4 if lit else 1)
    return img


def _noise(rng, base, amount=0.15, size=64) -> np.ndarray:
    n = rng.normal(0, amount, (size, size, 1)).astype(np.float32)
    n = cv2.GaussianBlur(n, (0, 0), 1.0)[..., None]
    return np.clip(np.asarray(base, np.float32) * (1 + n), 0.01, 0.95)


def _tiles(rng, n=8) -> np.ndarray:
    a, b = rng.uniform(0.1, 0.8, 3), rng.uniform(0.1, 0.8, 3)
    chk = (np.add.outer(np.arange(n * 8) // 8, np.arange(n * 8) // 8) % 2)[..., None]
    img = np.where(chk, a, b).astype(np.float32)
    img[::8] *= 0.5  # grout lines: strong straight edges
    img[:, ::8] *= 0.5
    return img


# --------------------------------------------------------------------------- scenes
def _box(mi, centre, size, bsdf, yaw=0.0) -> dict:
    tr = mi.ScalarTransform4f
    return {
        "type": "cube",
        "bsdf": bsdf,
        "to_world": tr().rotate([0, 1, 0], math.degrees(yaw))
        @ tr().translate(list(centre))
        @ tr().scale([s / 2 for s in size]),
    }


def _diffuse(value) -> dict:
    if isinstance(value, dict):
        return {"type": "diffuse", "reflectance": value}
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(map(float, value))}}


def _plane(mi, y, size, bsdf, normal_up=True, centre=(0.0, 0.0)) -> dict:
    tr = mi.ScalarTransform4f
    rot = -90 if normal_up else 90
    return {
        "type": "rectangle",
        "bsdf": bsdf,
        "to_world": tr().translate([centre[0], y, centre[1]])
        @ tr().rotate([1, 0, 0], rot)
        @ tr().scale([size / 2, size / 2, 1]),
    }


def _sky_env(mi, rng, skies: list[Path]) -> tuple[dict, Path, np.ndarray]:
    """One of ``skies`` drawn, normalised and turned at random: (Mitsuba envmap, its path, the
    normalised panorama)."""
    from ..panorama import read_image_file
    from ..rendering import to_mitsuba_envmap

    sky_path = Path(skies[int(rng.integers(len(skies)))])
    sky, _ = read_image_file(sky_path)
    sky = sky[..., :3] / max(float(np.median(sky)), 1e-4) * 0.5
    env = {
        "type": "envmap",
        "bitmap": mi.Bitmap(to_mitsuba_envmap(sky, float(rng.uniform(0, 2 * math.pi)))),
        "scale": float(rng.uniform(0.5, 2.0)),
    }
    return env, sky_path, sky


def _tree(
    shapes: dict, k: int, rng, x: float, z: float, y0: float = 0.0, sunk: float = 0.0
) -> None:
    """A tree 3-14 m tall standing at ``(x, y0, z)``: trunk (``sunk`` m into the ground) and
    crown."""
    hgt = rng.uniform(3, 14)
    shapes[f"trunk{k}"] = {
        "type": "cylinder",
        "radius": 0.2 + hgt * 0.02,
        "p0": [x, y0 - sunk, z],
        "p1": [x, y0 + hgt * 0.6, z],
        "bsdf": _diffuse([0.12, 0.08, 0.05]),
    }
    shapes[f"crown{k}"] = {
        "type": "sphere",
        "radius": hgt * 0.3,
        "center": [x, y0 + hgt * 0.75, z],
        "bsdf": _diffuse(rng.uniform([0.03, 0.08, 0.02], [0.12, 0.3, 0.08])),
    }


def _street(mi, rng, shapes: dict, rot, yaw: float) -> None:
    """A street: two rows of facades along the layout's z; poles, kiosks and cars."""
    width = rng.uniform(8, 30)
    for side in (-1, 1):
        z = -rng.uniform(0, 40)
        while z < 160:
            bw, depth, height = rng.uniform(6, 25), rng.uniform(8, 16), rng.uniform(5, 45)
            x = side * (width / 2 + rng.uniform(0, 3) + depth / 2)
            fx, fz = rot(x, z + bw / 2)
            tex = _facade(rng, max(1, int(height / 3.3)), max(1, int(bw / 3)))
            shapes[f"b{side}_{len(shapes)}"] = _box(
                mi, (fx, height / 2, fz), (depth, height, bw), _diffuse(_texture(mi, tex)), -yaw
            )
            z += bw + rng.uniform(0, 4)
    for k in range(int(rng.integers(0, 14))):  # poles, kiosks, cars
        x = rng.uniform(-width / 2, width / 2)
        fx, fz = rot(x, rng.uniform(-20, 80))
        if abs(fx) < 1.5 and abs(fz) < 1.5:
            continue
        if rng.random() < 0.5:
            shapes[f"pole{k}"] = _box(
                mi, (fx, 2.5, fz), (0.15, 5.0, 0.15), _diffuse(rng.uniform(0.1, 0.5, 3)), -yaw
            )
        else:
            shapes[f"car{k}"] = _box(
                mi, (fx, 0.75, fz), (1.8, 1.5, 4.2), _diffuse(rng.uniform(0.05, 0.8, 3)), -yaw
            )


def _field(mi, rng, shapes: dict) -> None:
    """A field: trees, barns and walls scattered around the camera."""
    for k in range(int(rng.integers(5, 40))):
        r, a = rng.uniform(4, 120), rng.uniform(0, 2 * math.pi)
        x, z = r * math.cos(a), r * math.sin(a)
        if rng.random() < 0.6:
            _tree(shapes, k, rng, x, z)
        else:  # a barn or a wall
            size = (rng.uniform(3, 20), rng.uniform(2.5, 9), rng.uniform(3, 15))
            tex = _facade(rng, max(1, int(size[1] / 3)), max(1, int(size[2] / 4)))
            shapes[f"house{k}"] = _box(
                mi, (x, size[1] / 2, z), size, _diffuse(_texture(mi, tex)), rng.uniform(0, 6.3)
            )


def _interior(mi, rng, shapes: dict, kind: str, eye_h: float, yaw: float, rot, env) -> float:
    """A room, corridor or hall (an inside-out box with ceiling lights, furniture and, in a
    hall, columns); returns the eye height, kept under the ceiling."""
    if kind == "room":
        dims = (rng.uniform(3, 12), rng.uniform(2.4, 4.0), rng.uniform(3, 12))
    elif kind == "corridor":
        dims = (rng.uniform(1.8, 3.5), rng.uniform(2.4, 3.5), rng.uniform(15, 60))
    else:
        dims = (rng.uniform(15, 40), rng.uniform(5, 14), rng.uniform(15, 50))
    w, h, d = dims
    eye_h = min(eye_h, h - 0.3)
    off = (rng.uniform(-0.3, 0.3) * w, rng.uniform(-0.3, 0.3) * d)
    wall_tex = _tiles(rng, 12) if rng.random() < 0.3 else _noise(rng, rng.uniform(0.3, 0.9, 3), 0.1)
    walls = _diffuse(_texture(mi, wall_tex, (max(1, w / 2), max(1, h / 2))))
    tr = mi.ScalarTransform4f
    # An inside-out box: six rectangles facing in.
    for name, t in (
        (
            "floor",
            tr().translate([0, 0, 0]) @ tr().rotate([1, 0, 0], -90) @ tr().scale([w / 2, d / 2, 1]),
        ),
        (
            "ceil",
            tr().translate([0, h, 0]) @ tr().rotate([1, 0, 0], 90) @ tr().scale([w / 2, d / 2, 1]),
        ),
        (
            "n",
            tr().translate([0, h / 2, d / 2])
            @ tr().rotate([0, 1, 0], 180)
            @ tr().scale([w / 2, h / 2, 1]),
        ),
        ("s", tr().translate([0, h / 2, -d / 2]) @ tr().scale([w / 2, h / 2, 1])),
        (
            "e",
            tr().translate([w / 2, h / 2, 0])
            @ tr().rotate([0, 1, 0], -90)
            @ tr().scale([d / 2, h / 2, 1]),
        ),
        (
            "w",
            tr().translate([-w / 2, h / 2, 0])
            @ tr().rotate([0, 1, 0], 90)
            @ tr().scale([d / 2, h / 2, 1]),
        ),
    ):
        bsdf = (
            _diffuse(_texture(mi, _tiles(rng, 10), (w / 1.5, d / 1.5)))
            if name == "floor"
            else walls
        )
        shapes[f"wall_{name}"] = {
            "type": "rectangle",
            "to_world": tr().rotate([0, 1, 0], math.degrees(yaw))
            @ tr().translate([-off[0], 0, -off[1]])
            @ t,
            "bsdf": bsdf,
        }
    n_lights = max(1, int(w * d / 30))
    for k in range(min(n_lights, 12)):
        lx, lz = rng.uniform(-w / 2 + 0.5, w / 2 - 0.5), rng.uniform(-d / 2 + 0.5, d / 2 - 0.5)
        shapes[f"light{k}"] = {
            "type": "rectangle",
            "to_world": tr().rotate([0, 1, 0], math.degrees(yaw))
            @ tr().translate([lx - off[0], h - 0.01, lz - off[1]])
            @ tr().rotate([1, 0, 0], 90)
            @ tr().scale([1.0, 1.0, 1]),
            "emitter": {
                "type": "area",
                "radiance": {
                    "type": "rgb",
                    "value": (rng.uniform(2, 6) * np.array([1, 0.95, 0.85])).tolist(),
                },
            },
        }
    for k in range(int(rng.integers(0, 10 if kind != "corridor" else 3))):  # furniture
        size = (rng.uniform(0.4, 2.5), rng.uniform(0.4, 2.0), rng.uniform(0.4, 2.5))
        px, pz = rng.uniform(-w / 2, w / 2) * 0.8, rng.uniform(-d / 2, d / 2) * 0.8
        if abs(px - off[0]) < size[0] / 2 + 0.5 and abs(pz - off[1]) < size[2] / 2 + 0.5:
            continue  # not around the camera
        fx, fz = rot(px - off[0], pz - off[1])
        shapes[f"box{k}"] = _box(
            mi, (fx, size[1] / 2, fz), size, _diffuse(rng.uniform(0.05, 0.8, 3)), -yaw
        )
    if kind == "hall":
        step = rng.uniform(4, 8)
        for i, x in enumerate(np.arange(-w / 2 + step / 2, w / 2, step)):
            for j, z in enumerate(np.arange(-d / 2 + step / 2, d / 2, step)):
                if abs(x - off[0]) < 1 and abs(z - off[1]) < 1:
                    continue
                fx, fz = rot(x - off[0], z - off[1])
                shapes[f"col{i}_{j}"] = _box(
                    mi, (fx, h / 2, fz), (0.6, h, 0.6), _diffuse([0.6, 0.58, 0.55]), -yaw
                )
    shapes["env"] = {**env, "scale": 0.05}  # a little light through the walls' seams
    return eye_h


def random_scene(
    seed: int, skies: list[Path], kind: str | None = None
) -> tuple[dict, tuple[float, float, float], str, str]:
    """-> (Mitsuba scene dict without sensor, eye position, kind, the sky panorama's file name).

    The first generator (``photocal-render-1``); ``kind`` forces one of ``KINDS`` (the draw of
    the kind still happens, so without it every seed gives the scene it always gave)."""
    from ..rendering import mitsuba

    mi = mitsuba("rendering training scenes")
    rng = np.random.default_rng([seed, 7])
    drawn = KINDS[int(rng.integers(len(KINDS)))]
    kind = kind or drawn
    yaw = rng.uniform(0, 2 * math.pi)  # the layout's orientation
    eye_h = float(rng.uniform(1.4, 1.8))
    shapes: dict[str, dict] = {}
    env, sky_path, _ = _sky_env(mi, rng, skies)
    c, s = math.cos(yaw), math.sin(yaw)

    def rot(x, z):  # layout coordinates -> world
        return (c * x + s * z, -s * x + c * z)

    if kind in ("street", "field"):
        ground = (
            _tiles(rng, 16)
            if rng.random() < 0.3 and kind == "street"
            else _noise(
                rng,
                rng.uniform(0.08, 0.35, 3) * ([1, 1.1, 0.7] if kind == "field" else [1, 1, 1]),
                0.3,
            )
        )
        shapes["ground"] = _plane(mi, 0.0, 600.0, _diffuse(_texture(mi, ground, (150, 150))))
        shapes["env"] = env
    if kind == "street":
        _street(mi, rng, shapes, rot, yaw)
    elif kind == "field":
        _field(mi, rng, shapes)
    else:
        eye_h = _interior(mi, rng, shapes, kind, eye_h, yaw, rot, env)
    scene = {"type": "scene", "integrator": {"type": "path", "max_depth": 4}, **shapes}
    return scene, (0.0, eye_h, 0.0), kind, sky_path.name


# --------------------------------------------------------------------------- generator 2
# Scenes unlike the first generator's five kinds (more crops of those stopped helping on real
# scenes): squares and crossings (several vanishing directions at once), streets on a slope
# (the ground's vanishing line is not the horizon), rolling hills (a skyline off the horizon),
# and, in every outdoor kind, people of human height (a scale cue for the field of view),
# photographed ground (patches of the training panoramas' own ground), buildings off the grid,
# and eye heights from a child's to a first-floor window.
KINDS_WITH_TERRAIN = KINDS + ("square", "slope", "hills")


def _obox(mi, centre, size, bsdf, yaw=0.0) -> dict:
    """A box centred at ``centre``, turned by ``yaw`` about its own vertical (its local z then
    points along (sin yaw, 0, cos yaw))."""
    tr = mi.ScalarTransform4f
    return {
        "type": "cube",
        "bsdf": bsdf,
        "to_world": tr().translate(list(map(float, centre)))
        @ tr().rotate([0, 1, 0], math.degrees(yaw))
        @ tr().scale([s / 2 for s in size]),
    }


def _photo_ground(rng, sky: np.ndarray) -> np.ndarray:
    """A patch of a real panorama's ground (latitudes -40 to -75 degrees) as an albedo map."""
    h, w = sky.shape[:2]
    r0, r1 = int(h * (0.5 + 40 / 180)), int(h * (0.5 + 75 / 180))
    pw = int(rng.integers(w // 16, w // 6))
    c0 = int(rng.integers(0, w - pw))
    patch = cv2.resize(
        np.ascontiguousarray(sky[r0:r1, c0 : c0 + pw, :3]), (64, 64), interpolation=cv2.INTER_AREA
    ).astype(np.float32)
    patch = np.log1p(np.maximum(patch, 0) / max(float(np.median(patch)), 1e-6))  # tame the sun
    return np.clip(patch / max(float(patch.mean()), 1e-6) * rng.uniform(0.1, 0.4), 0.01, 0.95)


def _person(shapes: dict, name: str, rng, x: float, z: float, y0: float = 0.0) -> None:
    """A standing person 1.5-1.95 m tall: body cylinder and head."""
    height = rng.uniform(1.5, 1.95)
    r = rng.uniform(0.17, 0.26)
    shapes[f"{name}_body"] = {
        "type": "cylinder",
        "radius": float(r),
        "p0": [x, y0, z],
        "p1": [x, y0 + height - 0.24, z],
        "bsdf": _diffuse(rng.uniform(0.03, 0.7, 3)),
    }
    shapes[f"{name}_head"] = {
        "type": "sphere",
        "radius": 0.11,
        "center": [x, y0 + height - 0.12, z],
        "bsdf": _diffuse(rng.uniform([0.2, 0.12, 0.08], [0.7, 0.5, 0.4])),
    }


def _building_row(
    mi,
    rng,
    shapes: dict,
    name: str,
    start,
    direction: float,
    length: float,
    heights: tuple[float, float],
    base=lambda x, z: 0.0,
    gaps: float = 0.15,
) -> None:
    """Buildings side by side along ``length`` metres from ``start`` (their street-side faces
    on that line) in the direction ``direction`` (radians from +z), set back to the right of it;
    ``base(x, z)`` is the ground height (sloped streets); ``gaps`` the share of cross streets."""
    d = np.array([math.sin(direction), math.cos(direction)])
    n = np.array([d[1], -d[0]])  # to the right of the walking direction: away from the street
    jitter = rng.uniform(-0.2, 0.2) if rng.random() < 0.3 else 0.0  # a row off the grid
    t = 0.0
    while t < length:
        bw = rng.uniform(6, 25)
        if rng.random() < gaps:  # a side street
            t += rng.uniform(8, 20)
            continue
        depth, height = rng.uniform(8, 16), rng.uniform(*heights)
        cx, cz = np.asarray(start, float) + d * (t + bw / 2) + n * (rng.uniform(0, 2) + depth / 2)
        y0 = base(cx, cz)
        sunk = 3.0 + abs(base(cx + d[0] * bw, cz + d[1] * bw) - base(cx, cz))  # no floating
        tex = _facade(rng, max(1, int(height / 3.3)), max(1, int(bw / 3)))
        shapes[f"{name}{len(shapes)}"] = _obox(
            mi,
            (cx, y0 + (height - sunk) / 2, cz),
            (depth, height + sunk, bw),
            _diffuse(_texture(mi, tex)),
            direction + jitter,
        )
        t += bw + rng.uniform(0, 3)


def _street_things(
    mi,
    rng,
    shapes: dict,
    region,
    base=lambda x, z: 0.0,
    yaw: float = 0.0,
    n_people: int = 20,
    n_things: int = 12,
) -> None:
    """People, poles, cars and benches on the ground inside ``region(rng) -> (x, z)``."""
    for k in range(int(rng.integers(0, n_people + 1))):
        x, z = region(rng)
        if math.hypot(x, z) > 1.0:
            _person(shapes, f"person{k}", rng, x, z, base(x, z))
    for k in range(int(rng.integers(0, n_things + 1))):
        x, z = region(rng)
        if math.hypot(x, z) < 2.5:
            continue
        y0, pick = base(x, z), rng.random()
        if pick < 0.4:
            shapes[f"pole{k}"] = _obox(
                mi, (x, y0 + 2.0, z), (0.15, 6.0, 0.15), _diffuse(rng.uniform(0.1, 0.5, 3))
            )
        elif pick < 0.8:
            turn = yaw + (rng.uniform(0, math.pi) if rng.random() < 0.3 else 0.0)
            shapes[f"car{k}"] = _obox(
                mi, (x, y0 + 0.6, z), (1.8, 1.5, 4.3), _diffuse(rng.uniform(0.05, 0.8, 3)), turn
            )
        else:
            shapes[f"bench{k}"] = _obox(
                mi, (x, y0 + 0.2, z), (0.5, 0.9, 1.8), _diffuse(rng.uniform(0.1, 0.5, 3)), yaw
            )


def _ground(mi, rng, sky: np.ndarray, kind: str) -> dict:
    pick = rng.random()
    if pick < 0.35:
        tex = _photo_ground(rng, sky)
    elif pick < 0.6 and kind in ("square", "slope"):
        tex = _tiles(rng, 16)
    else:
        tint = [1, 1.1, 0.7] if kind == "hills" else [1, 1, 1]
        tex = _noise(rng, rng.uniform(0.08, 0.35, 3) * tint, 0.3)
    return _diffuse(_texture(mi, tex, (150, 150)))


def _terrain(mi, rng, bsdf: dict, size: float = 800.0, cells: int = 128):
    """Rolling hills flattened around the camera: a triangle mesh and its height function."""

    def bump(near):  # hills near by (up or down), mountains far off (up)
        r, a = (rng.uniform(20, 150), rng.uniform(0, 2 * math.pi))
        dist = rng.uniform(20, 150) if near else rng.uniform(200, size / 2)
        amp = rng.uniform(-1, 1) * rng.uniform(2, 25) if near else rng.uniform(15, 60)
        return dist * math.cos(a), dist * math.sin(a), r if near else 2 * r, amp

    bumps = [bump(True) for _ in range(int(rng.integers(4, 16)))] + [
        bump(False) for _ in range(int(rng.integers(0, 12)))
    ]

    def height(x, z):
        x, z = np.asarray(x, float), np.asarray(z, float)
        y = sum(
            a * np.exp(-((x - bx) ** 2 + (z - bz) ** 2) / (2 * r * r)) for bx, bz, r, a in bumps
        )
        return y * (1 - np.exp(-(x * x + z * z) / (2 * 25.0**2)))  # level under the camera

    g = np.linspace(-size / 2, size / 2, cells + 1)
    xs, zs = np.meshgrid(g, g)  # rows along z
    pos = np.stack([xs, height(xs, zs), zs], -1).reshape(-1, 3).astype(np.float32)
    uv = np.stack([(xs + size / 2) / size, (zs + size / 2) / size], -1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(cells), np.arange(cells), indexing="ij")
    a, b, c = i * (cells + 1) + j, (i + 1) * (cells + 1) + j, i * (cells + 1) + j + 1
    d = b + 1
    faces = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([c, b, d], -1).reshape(-1, 3)]
    ).astype(np.uint32)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    mesh = mi.Mesh(
        "terrain",
        len(pos),
        len(faces),
        props=props,
        has_vertex_normals=False,
        has_vertex_texcoords=True,
    )
    params = mi.traverse(mesh)
    params["vertex_positions"] = pos.ravel()
    params["faces"] = faces.ravel()
    params["vertex_texcoords"] = uv.astype(np.float32).ravel()
    params.update()
    return mesh, lambda x, z: float(height(x, z))


def _first_kind(mi, rng, skies, kind: str, eye_h: float):
    """One of the first generator's kinds, drawn again, with photographed ground sometimes, this
    generator's eye height outdoors and people."""
    from ..panorama import read_image_file

    scene, eye, kind, sky_name = random_scene(int(rng.integers(2**31)), skies, kind)
    if kind in ("street", "field"):
        if rng.random() < 0.35:  # the sky the first generator drew, its ground this time
            sky, _ = read_image_file(next(p for p in map(Path, skies) if p.name == sky_name))
            scene["ground"]["bsdf"] = _diffuse(_texture(mi, _photo_ground(rng, sky), (150, 150)))
        eye = (0.0, eye_h, 0.0)
    if kind in ("street", "field", "hall"):
        span = 30.0 if kind == "hall" else 60.0
        _street_things(
            mi, rng, scene, lambda r: r.uniform(-span / 2, span / 2, 2), n_things=0
        )  # people only: in a street they may stand in a house
    return scene, eye, kind, sky_name


def _square(mi, rng, shapes: dict, ground: dict, yaw: float) -> None:
    """A plaza closed by rows of buildings, side streets leaving it."""
    w, d = rng.uniform(25, 90, 2)
    ox, oz = rng.uniform(-0.35, 0.35) * w, rng.uniform(-0.35, 0.35) * d
    c, s_ = math.cos(yaw), math.sin(yaw)

    def world(x, z):  # plaza coordinates (centre 0) -> world, camera at the origin
        x, z = x - ox, z - oz
        return (c * x + s_ * z, -s_ * x + c * z)

    # Corners walked so that the outside of the plaza is to the right of each side.
    corners = [(-w / 2, -d / 2), (w / 2, -d / 2), (w / 2, d / 2), (-w / 2, d / 2)]
    for k in range(4):
        (x0, z0), (x1, z1) = corners[k], corners[(k + 1) % 4]
        start = world(x0, z0)
        end = world(x1, z1)
        direction = math.atan2(end[0] - start[0], end[1] - start[1])
        _building_row(
            mi,
            rng,
            shapes,
            f"side{k}_",
            start,
            direction,
            math.hypot(x1 - x0, z1 - z0),
            (6, 35),
            gaps=0.2,
        )
    shapes["ground"] = _plane(mi, 0.0, 600.0, ground)
    if rng.random() < 0.4:  # a monument or a fountain
        mx, mz = world(rng.uniform(-0.2, 0.2) * w, rng.uniform(-0.2, 0.2) * d)
        if math.hypot(mx, mz) > 4:
            shapes["monument"] = {
                "type": "cylinder",
                "radius": float(rng.uniform(0.5, 4)),
                "p0": [mx, 0, mz],
                "p1": [mx, float(rng.uniform(1, 12)), mz],
                "bsdf": _diffuse(rng.uniform(0.2, 0.7, 3)),
            }
    _street_things(
        mi,
        rng,
        shapes,
        lambda r: world(r.uniform(-w / 2, w / 2), r.uniform(-d / 2, d / 2)),
        yaw=yaw,
    )


def _slope(mi, rng, shapes: dict, ground: dict, yaw: float) -> None:
    """A street climbing (or falling) at 3-15 degrees."""
    tr = mi.ScalarTransform4f
    grade = math.radians(rng.uniform(3, 15)) * (1 if rng.random() < 0.5 else -1)
    along = np.array([math.sin(yaw), math.cos(yaw)])

    def base(x, z):
        return math.tan(grade) * (x * along[0] + z * along[1])

    width = rng.uniform(6, 20)
    across = np.array([along[1], -along[0]])
    for side in (-1, 1):
        t0 = -rng.uniform(40, 80)
        start = across * (side * width / 2) + along * t0
        direction = yaw if side == 1 else yaw + math.pi
        if side == -1:  # walk the other way so that the buildings stay on the right
            start = start + along * 240
        _building_row(
            mi, rng, shapes, f"row{side}_", start, direction, 240, (5, 25), base=base, gaps=0.1
        )
    shapes["ground"] = {
        "type": "rectangle",
        "bsdf": ground,
        "to_world": tr().rotate([0, 1, 0], math.degrees(yaw))
        @ tr().rotate([1, 0, 0], -math.degrees(grade))
        @ tr().rotate([1, 0, 0], -90)
        @ tr().scale([300, 300, 1]),
    }

    def on_street(r):
        p = across * r.uniform(-width / 2, width / 2) + along * r.uniform(-30, 80)
        return float(p[0]), float(p[1])

    _street_things(mi, rng, shapes, on_street, base=base, yaw=yaw)


def _hills(mi, rng, shapes: dict, ground: dict) -> None:
    """Rolling hills with trees and houses on them: a skyline that is not the horizon."""
    mesh, base = _terrain(mi, rng, ground)
    shapes["terrain"] = mesh
    for k in range(int(rng.integers(5, 40))):
        r, a = rng.uniform(4, 150), rng.uniform(0, 2 * math.pi)
        x, z = r * math.cos(a), r * math.sin(a)
        y0 = base(x, z)
        if rng.random() < 0.7:
            _tree(shapes, k, rng, x, z, y0, sunk=1.0)
        else:
            size = (rng.uniform(3, 20), rng.uniform(2.5, 9), rng.uniform(3, 15))
            tex = _facade(rng, max(1, int(size[1] / 3)), max(1, int(size[2] / 4)))
            shapes[f"house{k}"] = _obox(
                mi,
                (x, y0 + size[1] / 2 - 1, z),
                (size[0], size[1] + 2, size[2]),
                _diffuse(_texture(mi, tex)),
                rng.uniform(0, 6.3),
            )
    _street_things(mi, rng, shapes, lambda r: tuple(r.uniform(-40, 40, 2)), base=base, n_things=0)


def random_scene_with_terrain(
    seed: int, skies: list[Path]
) -> tuple[dict, tuple[float, float, float], str, str]:
    """The second generator (``photocal-render-2``): ``KINDS_WITH_TERRAIN``; as ``random_scene``."""
    from ..rendering import mitsuba

    mi = mitsuba("rendering training scenes")
    rng = np.random.default_rng([seed, 8])
    kind = KINDS_WITH_TERRAIN[int(rng.integers(len(KINDS_WITH_TERRAIN)))]
    # Eye heights: mostly standing, a quarter from 0.5 m (a child, a low tripod) to 8 m (a
    # window, a wall); interiors stay under their ceilings (the first generator's rule).
    eye_h = float(rng.uniform(1.4, 1.8) if rng.random() < 0.75 else rng.uniform(0.5, 8.0))
    if kind in KINDS:
        return _first_kind(mi, rng, skies, kind, eye_h)
    shapes: dict[str, dict] = {}
    shapes["env"], sky_path, sky = _sky_env(mi, rng, skies)
    yaw = rng.uniform(0, 2 * math.pi)
    ground = _ground(mi, rng, sky, kind)
    if kind == "square":  # a plaza closed by rows of buildings, side streets leaving it
        _square(mi, rng, shapes, ground, yaw)
    elif kind == "slope":  # a street climbing (or falling) at 3-15 degrees
        _slope(mi, rng, shapes, ground, yaw)
    else:  # hills: a skyline that is not the horizon
        _hills(mi, rng, shapes, ground)
    scene = {"type": "scene", "integrator": {"type": "path", "max_depth": 4}, **shapes}
    return scene, (0.0, eye_h, 0.0), kind, sky_path.name


GENERATORS = {1: random_scene, 2: random_scene_with_terrain}


def render_scenes(
    out: str | Path,
    panoramas: str | Path,
    n: int,
    width: int = 1024,
    spp: int = 16,
    seed: int = 0,
    progress: bool = True,
    val_scenes: int = 4,
    test_scenes: int = 4,
    split_seed: int = 0,
    generator: int = 1,
) -> list[dict]:
    """Render (or finish rendering) ``n`` panoramas; returns the manifest records.

    ``generator`` picks the scene generator (``GENERATORS``; each redraws its scenes seed for
    seed); its panoramas are named ``render-`` (1) or ``render2-``.

    The skies come from the training split of ``panoramas`` as ``photocal data build`` with the
    same ``val_scenes``, ``test_scenes`` and seed (``split_seed``) assigns it.
    """
    from tqdm import tqdm

    from ..imageio import write_image

    out = Path(out)
    skies = training_skies(panoramas, val_scenes, test_scenes, split_seed)
    out.mkdir(parents=True, exist_ok=True)
    manifest = out / "manifest.json"
    records = json.loads(manifest.read_text())["panoramas"] if manifest.exists() else []
    done = {r["scene"] for r in records if (out / r["file"]).exists()}
    records = [r for r in records if r["scene"] in done]
    if generator not in GENERATORS:
        raise ValueError(f"no scene generator {generator} (there are {sorted(GENERATORS)})")
    prefix = "render" if generator == 1 else f"render{generator}"
    todo = [i for i in range(n) if f"{prefix}-{seed:03d}-{i:05d}" not in done]
    t0 = time.perf_counter()
    for i in tqdm(todo, desc="rendering", unit="pano", disable=not progress, file=sys.stderr):
        name = f"{prefix}-{seed:03d}-{i:05d}"
        scene, eye, kind, sky = GENERATORS[generator](seed * 100000 + i, skies)
        pano = render_panorama(scene, eye, width, spp, seed=i)
        write_image(out / f"{name}.exr", pano)
        records.append(
            {
                "file": f"{name}.exr",
                "scene": name,
                "source": "render",
                "version": f"photocal-render-{generator}",
                "licence": "CC0-1.0",
                "width": width,
                "height": width // 2,
                "kind": kind,
                "sky": sky,
                "seed": seed * 100000 + i,
                "spp": spp,
                "sha256": "",
                "original": f"photocal data render --seed {seed} (panorama {i})",
            }
        )
        manifest.write_text(json.dumps({"panoramas": records}, indent=1) + "\n")
    if todo and progress:
        dt = time.perf_counter() - t0
        print(
            f"rendered {len(todo)} panoramas in {dt / 60:.1f} min "
            f"({len(todo) / (dt / 60):.1f} per minute)",
            file=sys.stderr,
        )
    return records
