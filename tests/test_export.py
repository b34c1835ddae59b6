"""Exports read back with each format's own reader (OpenCV's FileStorage, pycolmap, Blender's
bpy) and checked geometrically: a world point projects to the same pixel through the exported
camera as through photocal's."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from photocal import Camera
from photocal.export import (
    camera_to_world_zup,
    export,
    export_paths,
    gravity_opencv,
    opencv_rotation,
)

CAMERAS = [
    Camera.from_vfov(640, 480, math.radians(50), math.radians(10), math.radians(5)),
    Camera.from_vfov(480, 720, math.radians(80), math.radians(-25), math.radians(-12)),
]
HEIGHT = 1.6
# Points on the ground and in the air, in photocal's world with the camera at (0, HEIGHT, 0).
POINTS = np.array([[1.0, 0.0, 5.0], [-2.0, 0.0, 9.0], [0.5, 3.0, 20.0], [-4.0, 1.0, 12.0]])


def _rows(cameras=CAMERAS, folder="/photos"):
    return [
        {
            "path": f"{folder}/shot{i}.jpg",
            "width": c.width,
            "height": c.height,
            "focal_px": c.focal_px,
            "pitch_deg": math.degrees(c.pitch),
            "roll_deg": math.degrees(c.roll),
            "vfov_std_deg": 3.0,
            "pitch_std_deg": 1.0,
            "roll_std_deg": 0.5,
        }
        for i, c in enumerate(cameras)
    ]


def _truth(camera):
    """Pixels of POINTS (u right, v down, centres at half-integers) seen by photocal's camera."""
    return camera.world_to_pixels(POINTS - [0.0, HEIGHT, 0.0])


def _zup(points):
    return points[:, [0, 2, 1]]  # photocal world (x, y up, z forward) -> (X, Y forward, Z up)


def _project_gl(matrix, camera, points_zup):
    """Pixels of z-up world points through a camera-to-world matrix (x right, y up, -z view)."""
    local = (np.linalg.inv(matrix) @ np.c_[points_zup, np.ones(len(points_zup))].T).T
    depth = -local[:, 2]
    return np.c_[
        camera.width / 2 + camera.focal_px * local[:, 0] / depth,
        camera.height / 2 - camera.focal_px * local[:, 1] / depth,
    ]


def test_the_opencv_rotation_is_a_rotation_with_gravity_down_in_the_image():
    for c in CAMERAS:
        r = opencv_rotation(c)
        assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
        g = gravity_opencv(c)
        assert np.isclose(np.linalg.norm(g), 1.0)
        # The camera looking up sees gravity point backwards (z < 0), and down in the image.
        assert np.sign(g[2]) == -np.sign(c.pitch) and g[1] > 0


def test_opencv_yaml_reads_back_in_cv2_and_projects_like_photocal(tmp_path):
    import cv2

    files = export(_rows(), "opencv", tmp_path, camera_height=HEIGHT)
    assert [f.name for f in files] == ["shot0.yaml", "shot1.yaml"]
    for c, f in zip(CAMERAS, files):
        fs = cv2.FileStorage(str(f), cv2.FILE_STORAGE_READ)
        k = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        r = fs.getNode("rotation_matrix").mat()
        w, h = int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real())
        fs.release()
        assert (w, h) == (c.width, c.height)
        f = c.focal_px
        assert np.allclose(k, [[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
        assert np.allclose(r, opencv_rotation(c), atol=1e-12) and not dist.any()
        # OpenCV's world: x right, y down (ground at +HEIGHT below the camera), z forward.
        world_cv = (POINTS - [0.0, HEIGHT, 0.0]) * [1, -1, 1]
        pixels, _ = cv2.projectPoints(world_cv, cv2.Rodrigues(r)[0], np.zeros(3), k, dist)
        # OpenCV's pixel centres are at integers, photocal's at half-integers.
        assert np.allclose(pixels[:, 0] + 0.5, _truth(c), atol=1e-6)


def test_colmap_cameras_read_back_in_pycolmap_with_gravity_on_the_horizon(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    files = export(_rows(), "colmap", tmp_path / "sparse", camera_height=HEIGHT)
    assert [f.name for f in files] == ["cameras.txt", "images.txt", "points3D.txt", "gravity.json"]
    rec = pycolmap.Reconstruction()
    rec.read_text(str(tmp_path / "sparse"))  # a model of cameras alone, read as it is
    assert rec.num_images() == 0 and rec.num_points3D() == 0
    gravity = json.loads(files[3].read_text())["images"]
    assert list(gravity) == ["shot0.jpg", "shot1.jpg"]
    for i, c in enumerate(CAMERAS, start=1):
        cam = rec.cameras[i]
        assert cam.model.name == "SIMPLE_PINHOLE" and (cam.width, cam.height) == (c.width, c.height)
        assert np.allclose(cam.params, [c.focal_px, c.width / 2, c.height / 2], rtol=1e-9)
        g = np.array(gravity[f"shot{i - 1}.jpg"]["gravity"])
        assert gravity[f"shot{i - 1}.jpg"]["camera_id"] == i
        assert np.allclose(g, gravity_opencv(c), atol=1e-12)
        # Horizontal directions (perpendicular to gravity) project onto photocal's horizon.
        t = np.linspace(-0.3, 0.3, 5)
        dirs = np.c_[np.sin(t), np.zeros(5), np.cos(t)] @ opencv_rotation(c).T
        assert np.allclose(dirs @ g, 0.0, atol=1e-12)
        pixels = np.array(cam.img_from_cam(dirs))
        (u0, v0), (u1, v1) = c.horizon_endpoints()
        line = v0 + (pixels[:, 0] - u0) * (v1 - v0) / (u1 - u0)
        assert np.allclose(pixels[:, 1], line, atol=1e-6)


def test_nerfstudio_transforms_project_like_photocal(tmp_path):
    (target,) = export(_rows(), "nerfstudio", tmp_path, camera_height=HEIGHT)
    frames = json.loads(target.read_text())["frames"]
    assert [f["file_path"] for f in frames] == [
        os.path.relpath("/photos/shot0.jpg", tmp_path),
        os.path.relpath("/photos/shot1.jpg", tmp_path),
    ]
    for c, f in zip(CAMERAS, frames):
        assert (f["w"], f["h"], f["fl_x"], f["fl_y"]) == (c.width, c.height, c.focal_px, c.focal_px)
        assert (f["cx"], f["cy"]) == (c.width / 2, c.height / 2)
        m = np.array(f["transform_matrix"])
        assert np.allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3)) and np.isclose(m[2, 3], HEIGHT)
        assert np.allclose(_project_gl(m, c, _zup(POINTS)), _truth(c), atol=1e-6)


def test_json_reads_back_k_and_r(tmp_path):
    files = export(_rows(), "json", tmp_path)
    for c, f in zip(CAMERAS, files):
        d = json.loads(f.read_text())
        assert np.allclose(d["K"], c.K, atol=1e-9) and np.allclose(d["R"], c.R, atol=1e-12)
        assert math.isclose(d["vfov_deg"], math.degrees(c.vfov), rel_tol=1e-9)
        assert d["width"] == c.width and d["camera_height_m"] == 1.6


def test_files_follow_the_photos_layout_and_never_collide(tmp_path):
    paths = ["/d/day/x.jpg", "/d/night/x.jpg", "/d/night/y.jpg", "/d/night/y.png"]
    out = [p.relative_to(tmp_path).as_posix() for p in export_paths(tmp_path, paths, ".yaml")]
    assert out == ["day/x.yaml", "night/x.yaml", "night/y.jpg.yaml", "night/y.png.yaml"]


def test_a_camera_without_pitch_is_refused_before_anything_is_written(tmp_path):
    rows = _rows()
    rows[1]["pitch_deg"] = None
    with pytest.raises(ValueError, match="no pitch"):
        export(rows, "opencv", tmp_path / "out")
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="unknown export format"):
        export(rows, "fbx", tmp_path / "out")


@pytest.fixture(scope="module")
def bpy_python(tmp_path_factory):
    """A Python with Blender's ``bpy`` module: $PHOTOCAL_TEST_BPY_PYTHON, else a venv holding
    the ``bpy`` wheel from PyPI (which pins its own NumPy, so it lives apart from photocal)."""
    given = os.environ.get("PHOTOCAL_TEST_BPY_PYTHON")
    if given:
        return given
    venv = tmp_path_factory.mktemp("bpy") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    done = subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", "bpy"],
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return str(python)


READ_BACK = """
import json, sys
import bpy
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Vector

bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
scene = bpy.context.scene
cam = scene.camera
points = json.loads(sys.argv[2])
print(json.dumps({
    "lens": cam.data.lens,
    "sensor_fit": cam.data.sensor_fit,
    "sensor_height": cam.data.sensor_height,
    "resolution": [scene.render.resolution_x, scene.render.resolution_y],
    "matrix_world": [list(row) for row in cam.matrix_world],
    "backgrounds": [bpy.path.abspath(bg.image.filepath) for bg in cam.data.background_images],
    "view": [list(world_to_camera_view(scene, cam, Vector(p))) for p in points],
}))
"""


@pytest.mark.network
def test_blender_builds_the_camera_headless_and_reads_it_back(bpy_python, tmp_path):
    from PIL import Image

    photos = tmp_path / "photos"
    photos.mkdir()
    rows = _rows(folder=str(photos))
    for row in rows:
        Image.new("RGB", (row["width"], row["height"]), (90, 120, 160)).save(row["path"])
    files = export(rows, "blender", tmp_path / "blender", camera_height=HEIGHT)
    assert [f.name for f in files] == [
        "shot0.blender.py",
        "shot0.blender.json",
        "shot1.blender.py",
        "shot1.blender.json",
    ]
    reader = tmp_path / "read_back.py"
    reader.write_text(READ_BACK)
    for c, script in zip(CAMERAS, files[::2]):
        blend = tmp_path / f"{script.stem}.blend"
        made = subprocess.run(
            [bpy_python, str(script), "--", "--save", str(blend)],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert made.returncode == 0 and blend.exists(), made.stderr[-2000:]
        read = subprocess.run(
            [bpy_python, str(reader), str(blend), json.dumps(_zup(POINTS).tolist())],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert read.returncode == 0, read.stderr[-2000:]
        got = json.loads(read.stdout.strip().splitlines()[-1])
        assert got["sensor_fit"] == "VERTICAL" and got["resolution"] == [c.width, c.height]
        # Blender keeps its camera in single precision.
        assert math.isclose(got["lens"] / got["sensor_height"], c.focal_px / c.height, rel_tol=1e-6)
        assert np.allclose(got["matrix_world"], camera_to_world_zup(c, HEIGHT), atol=1e-6)
        photo = photos / (script.name.split(".")[0] + ".jpg")
        assert [os.path.normpath(b) for b in got["backgrounds"]] == [str(photo)]
        view = np.array(got["view"])  # x from the left, y from the bottom, in frame widths
        pixels = np.c_[view[:, 0] * c.width, (1 - view[:, 1]) * c.height]
        assert np.allclose(pixels, _truth(c), atol=1e-3)
