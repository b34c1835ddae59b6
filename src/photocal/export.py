"""Cameras written for the tools people use: Blender, COLMAP, OpenCV, nerfstudio, plain JSON.

Every format gets the same camera: a pinhole with the principal point at the image centre, square
pixels, no distortion, gravity-aligned (no yaw: the optical axis looks along the world's forward
direction) at ``camera_height`` metres above the ground. Each format's own axes and pixel
convention are converted here and stated in docs/CONVENTIONS.md; nothing outside this module
knows them.

Per-photo formats (``blender``, ``opencv``, ``json``) write one file per photo, named after it;
batch formats (``colmap``, ``nerfstudio``) write one file holding every camera. The input is the
JSON object of ``photocal calibrate --json`` (or a :class:`photocal.CameraEstimate`), so an
export can be made again from an earlier run's JSON Lines.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import Camera

__all__ = [
    "FORMATS",
    "BATCH_FORMATS",
    "Shot",
    "shot",
    "export",
    "export_paths",
    "image_names",
    "opencv_rotation",
    "camera_to_world_zup",
    "gravity_opencv",
]

PER_PHOTO = {"blender": ".blender.py", "opencv": ".yaml", "json": ".camera.json"}
BATCH_FORMATS = {
    "colmap": ("cameras.txt", "images.txt", "points3D.txt", "gravity.json"),
    "nerfstudio": ("transforms.json",),
}
FORMATS = (*PER_PHOTO, *BATCH_FORMATS)
CAMERA_HEIGHT = 1.6  # metres above the ground, where an export is not told (eye height)

# photocal's camera and world frames (x right, y up, z forward) to OpenCV's (x right, y down,
# z forward): a flip of y, applied on both sides of R.
_FLIP_Y = np.diag([1.0, -1.0, 1.0])
# photocal's world (x right, y up, z forward) to a right-handed z-up world (X right, Y forward,
# Z up), the frame of Blender and nerfstudio.
_TO_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class Shot:
    """One photo's camera, as exported: its file, the camera, and the angles' uncertainty."""

    path: str | None
    camera: Camera
    vfov_std_deg: float | None = None
    pitch_std_deg: float | None = None
    roll_std_deg: float | None = None

    @property
    def name(self) -> str:
        return Path(self.path).name if self.path else "camera"


def shot(result) -> Shot:
    """A :class:`Shot` from a calibrate JSON object or a :class:`photocal.CameraEstimate`;
    ``ValueError`` when the estimate has no pitch (the horizon out of reach), since no rotation
    can be written then."""
    row = result if isinstance(result, Mapping) else result.to_json()
    if row.get("pitch_deg") is None:
        raise ValueError(
            f"{row.get('path') or 'camera'}: no pitch was estimated (the horizon is out of "
            "reach), so there is no camera rotation to export"
        )
    camera = Camera(
        int(row["width"]),
        int(row["height"]),
        float(row["focal_px"]),
        math.radians(row["pitch_deg"]),
        math.radians(row["roll_deg"]),
    )
    return Shot(
        row.get("path"),
        camera,
        row.get("vfov_std_deg"),
        row.get("pitch_std_deg"),
        row.get("roll_std_deg"),
    )


def opencv_rotation(camera: Camera) -> np.ndarray:
    """World-to-camera rotation in OpenCV's axes (camera and world: x right, y down, z
    forward); gravity is the world's +y."""
    return _FLIP_Y @ camera.R @ _FLIP_Y + 0.0


def gravity_opencv(camera: Camera) -> np.ndarray:
    """The unit direction of gravity (down) in the OpenCV camera frame; ``(0, 1, 0)`` for a
    level camera."""
    return opencv_rotation(camera) @ np.array([0.0, 1.0, 0.0])


def camera_to_world_zup(camera: Camera, height: float) -> np.ndarray:
    """The 4x4 camera-to-world matrix of an OpenGL-style camera (x right, y up, looking along
    -z) in a right-handed z-up world (X right, Y forward, Z up), the camera at ``(0, 0,
    height)``: Blender's ``matrix_world`` and nerfstudio's ``transform_matrix``."""
    axes = _TO_ZUP @ camera.R.T  # columns: the camera's right, up, forward in the z-up world
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = axes[:, 0], axes[:, 1], -axes[:, 2]
    m[:3, 3] = (0.0, 0.0, height)
    return m + 0.0  # no negative zeros in the files


def image_names(paths: list[str | None]) -> list[str]:
    """Each photo's path relative to the photos' common folder (POSIX), as COLMAP names images;
    ``camera`` for a result without a path.

    >>> image_names(["/d/day/x.jpg", "/d/night/x.jpg"])
    ['day/x.jpg', 'night/x.jpg']

    A link is named as it was given, not after the file it points to (two links to one photo
    keep two names).
    """
    absolute = [Path(os.path.abspath(p)) if p else None for p in paths]
    parents = [str(r.parent) for r in absolute if r is not None]
    base = Path(os.path.commonpath(parents)) if parents else None
    return [r.relative_to(base).as_posix() if r is not None else "camera" for r in absolute]


def export_paths(folder: Path, paths: list[str | None], suffix: str) -> list[Path]:
    """One file per photo under ``folder``, laid out as the photos are under their common
    folder: the photo's stem with ``suffix``, or its whole name where two photos of one folder
    share a stem (``a.jpg``, ``a.png`` -> ``a.jpg.yaml``, ``a.png.yaml``)."""
    names = [Path(n) for n in image_names(paths)]
    stems = [n.parent / n.stem for n in names]
    out, used = [], set()
    for name, stem in zip(names, stems):
        base = stem if stems.count(stem) == 1 else name
        candidate, k = base, 1
        while candidate in used:  # results of one photo given twice
            k += 1
            candidate = base.with_name(f"{base.name}-{k}")
        used.add(candidate)
        out.append(folder / candidate.parent / (candidate.name + suffix))
    return out


def export(
    results: Iterable, fmt: str, folder: str | os.PathLike, camera_height: float = CAMERA_HEIGHT
) -> list[Path]:
    """Write ``results`` (calibrate JSON objects or estimates) in format ``fmt`` under
    ``folder``; returns the files written. Each result without a pitch raises ``ValueError``
    before anything is written."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}: choose from {', '.join(FORMATS)}")
    if not camera_height > 0:
        raise ValueError(f"camera height must be positive, got {camera_height}")
    shots = [shot(r) for r in results]
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if fmt in BATCH_FORMATS:
        return _BATCH[fmt](shots, folder, camera_height)
    written = []
    for s, target in zip(shots, export_paths(folder, [s.path for s in shots], PER_PHOTO[fmt])):
        target.parent.mkdir(parents=True, exist_ok=True)
        written += _PER_PHOTO[fmt](s, target, camera_height)
    return written


def _json_record(s: Shot, camera_height: float) -> dict:
    c = s.camera
    return {
        "image": s.path,
        "width": c.width,
        "height": c.height,
        "focal_px": c.focal_px,
        "vfov_deg": math.degrees(c.vfov),
        "hfov_deg": math.degrees(c.hfov),
        "pitch_deg": math.degrees(c.pitch),
        "roll_deg": math.degrees(c.roll),
        "vfov_std_deg": s.vfov_std_deg,
        "pitch_std_deg": s.pitch_std_deg,
        "roll_std_deg": s.roll_std_deg,
        "camera_height_m": camera_height,
        "K": c.K.tolist(),
        "R": c.R.tolist(),
        "conventions": (
            "photocal: camera and world x right, y up, z forward; R maps world to camera; "
            "world y is up, no yaw; K's principal point (width/2, height/2) with pixel centres "
            "at half-integers, v down from the top-left corner"
        ),
    }


def _write_json(s: Shot, target: Path, camera_height: float) -> list[Path]:
    target.write_text(json.dumps(_json_record(s, camera_height), indent=2) + "\n")
    return [target]


def _write_opencv(s: Shot, target: Path, camera_height: float) -> list[Path]:
    import cv2

    c = s.camera
    # OpenCV puts pixel centres at integers: the image centre is ((w - 1) / 2, (h - 1) / 2).
    k = np.array(
        [
            [c.focal_px, 0.0, (c.width - 1) / 2.0],
            [0.0, c.focal_px, (c.height - 1) / 2.0],
            [0.0, 0.0, 1.0],
        ]
    )
    fs = cv2.FileStorage(str(target), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
    try:
        fs.write("image_width", c.width)
        fs.write("image_height", c.height)
        fs.write("camera_matrix", k)
        fs.write("distortion_coefficients", np.zeros((1, 5)))
        fs.write("rotation_matrix", opencv_rotation(c))
        fs.write("camera_height_m", float(camera_height))
        fs.writeComment("photocal: OpenCV axes (x right, y down, z forward); rotation_matrix")
        fs.writeComment("maps world to camera, gravity along the world's +y, no yaw")
    finally:
        fs.release()
    return [target]


def _write_blender(s: Shot, target: Path, camera_height: float) -> list[Path]:
    c = s.camera
    record = {
        "name": Path(s.name).stem,
        "image": os.path.abspath(s.path) if s.path else None,
        "width": c.width,
        "height": c.height,
        # Sensor fit VERTICAL: the 24 mm sensor height spans the image height.
        "sensor_height_mm": 24.0,
        "sensor_width_mm": 24.0 * c.width / c.height,
        "lens_mm": c.focal_px * 24.0 / c.height,
        "matrix_world": camera_to_world_zup(c, camera_height).tolist(),
        "camera_height_m": camera_height,
        "vfov_deg": math.degrees(c.vfov),
        "pitch_deg": math.degrees(c.pitch),
        "roll_deg": math.degrees(c.roll),
    }
    sidecar = target.with_suffix(".json")
    sidecar.write_text(json.dumps(record, indent=2) + "\n")
    target.write_text(_BLENDER_SCRIPT.replace("@CAMERA@", json.dumps(record, indent=4)))
    return [target, sidecar]


_BLENDER_SCRIPT = '''"""A camera calibrated by photocal, for Blender (written by
`photocal calibrate --export blender`). Run it in Blender's Python console or text editor,
or headless:

    blender --background --python THIS.py [-- --save scene.blend]

It adds the camera (vertical sensor fit, focal length, pitch and roll; Blender's z-up world, the
camera at its height above the ground z = 0, looking along +y), makes it the scene's camera at
the photo's resolution, and shows the photo as its background where the file is found.
"""

import os
import sys

import bpy
from mathutils import Matrix

CAMERA = @CAMERA@


def build(camera=CAMERA):
    scene = bpy.context.scene
    scene.render.resolution_x = camera["width"]
    scene.render.resolution_y = camera["height"]
    scene.render.resolution_percentage = 100
    data = bpy.data.cameras.new(camera["name"])
    data.sensor_fit = "VERTICAL"
    data.sensor_height = camera["sensor_height_mm"]
    data.sensor_width = camera["sensor_width_mm"]
    data.lens = camera["lens_mm"]
    obj = bpy.data.objects.new(camera["name"], data)
    scene.collection.objects.link(obj)
    obj.matrix_world = Matrix(camera["matrix_world"])
    scene.camera = obj
    image = camera["image"]
    here = os.path.dirname(os.path.abspath(__file__)) if "__file__" in globals() else ""
    if image and not os.path.exists(image):
        image = os.path.join(here, os.path.basename(image))
    if image and os.path.exists(image):
        background = data.background_images.new()
        background.image = bpy.data.images.load(image)
        data.show_background_images = True
    return obj


if __name__ == "__main__":
    build()
    argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else []
    if "--save" in argv:
        bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(argv[argv.index("--save") + 1]))
'''


def _write_colmap(shots: list[Shot], folder: Path, camera_height: float) -> list[Path]:
    lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(shots)} (written by photocal; SIMPLE_PINHOLE: f, cx, cy)",
    ]
    gravity = {}
    for i, (s, name) in enumerate(zip(shots, image_names([s.path for s in shots])), start=1):
        c = s.camera
        lines.append(
            f"{i} SIMPLE_PINHOLE {c.width} {c.height} {c.focal_px!r} {c.width / 2.0!r} "
            f"{c.height / 2.0!r}"
        )
        gravity[name] = {
            "camera_id": i,
            "image": s.path,
            "gravity": gravity_opencv(c).tolist(),
            "pitch_std_deg": s.pitch_std_deg,
            "roll_std_deg": s.roll_std_deg,
        }
    cameras = folder / "cameras.txt"
    cameras.write_text("\n".join(lines) + "\n")
    # A model of cameras alone, as COLMAP reads a folder: one photo gives no pose, so no images
    # (and no points) are listed.
    images, points = folder / "images.txt", folder / "points3D.txt"
    images.write_text(
        "# Image list with two lines of data per image: none, the cameras have no poses yet\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        "# Number of images: 0\n"
    )
    points.write_text(
        "# 3D point list with one line of data per point: none\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 0\n"
    )
    grav = folder / "gravity.json"
    grav.write_text(
        json.dumps(
            {
                "convention": (
                    "unit direction of gravity (pointing down) in each camera's frame, COLMAP's "
                    "and OpenCV's axes: x right, y down, z forward; (0, 1, 0) for a level camera"
                ),
                "images": gravity,
            },
            indent=2,
        )
        + "\n"
    )
    return [cameras, images, points, grav]


def _write_nerfstudio(shots: list[Shot], folder: Path, camera_height: float) -> list[Path]:
    frames = []
    for s in shots:
        c = s.camera
        frames.append(
            {
                "file_path": os.path.relpath(os.path.abspath(s.path), os.path.abspath(folder))
                if s.path
                else None,
                "camera_model": "OPENCV",
                "fl_x": c.focal_px,
                "fl_y": c.focal_px,
                # nerfstudio casts rays through pixel centres at half-integers, as photocal.
                "cx": c.width / 2.0,
                "cy": c.height / 2.0,
                "w": c.width,
                "h": c.height,
                "k1": 0.0,
                "k2": 0.0,
                "p1": 0.0,
                "p2": 0.0,
                "transform_matrix": camera_to_world_zup(c, camera_height).tolist(),
            }
        )
    target = folder / "transforms.json"
    target.write_text(json.dumps({"frames": frames}, indent=2) + "\n")
    return [target]


_PER_PHOTO = {"blender": _write_blender, "opencv": _write_opencv, "json": _write_json}
_BATCH = {"colmap": _write_colmap, "nerfstudio": _write_nerfstudio}
