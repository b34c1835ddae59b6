import math

import numpy as np
import pytest

from photocal.apps.insert import ground_point, insert_object
from photocal.apps.meshes import load_mesh
from photocal.camera import Camera
from photocal.cli import main
from photocal.imageio import read_rgb, write_image
from photocal.rendering import to_mitsuba_envmap

pytest.importorskip("mitsuba")
trimesh = pytest.importorskip("trimesh")

W, H = 200, 150


def _camera(pitch=-12.0, roll=6.0, vfov=55.0):
    return Camera.from_vfov(W, H, math.radians(vfov), math.radians(pitch), math.radians(roll))


def _photo():
    rng = np.random.default_rng(0)
    img = np.full((H, W, 3), 120, np.uint8)
    img[: H // 3] = (170, 190, 220)
    img += rng.integers(0, 20, img.shape, dtype=np.uint8)
    return img


def _pole_file(tmp_path, up="y"):
    pole = trimesh.creation.cylinder(radius=0.02, height=1.5, sections=12)  # axis +Z
    pole.apply_translation((0, 0, 0.75))
    if up == "y":
        pole.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, (1, 0, 0)))
    path = tmp_path / f"pole_{up}.ply"
    pole.export(path)
    return path


def test_envmap_resampling_matches_photocal_crops():
    """Mitsuba sees the panorama exactly as photocal's own crops do (orientation and mirror)."""
    from pathlib import Path

    from photocal.panorama import crop_from_panorama, load_panorama
    from photocal.rendering import default_variant, mitsuba, perspective_sensor, render

    pano = load_panorama(Path(__file__).parents[1] / "fixtures" / "courtyard.exr")
    cam = Camera.from_vfov(96, 72, math.radians(60), math.radians(10), math.radians(-8))
    yaw = math.radians(70)
    ref = crop_from_panorama(pano, cam, yaw, antialias=False)[..., :3]
    mi = mitsuba("test")
    scene = {
        "type": "scene",
        "integrator": {"type": "path"},
        "sensor": perspective_sensor(mi, cam, 1.6, 16),
        "env": {"type": "envmap", "bitmap": mi.Bitmap(to_mitsuba_envmap(pano.image, yaw))},
    }
    img = render(mi, scene, 0)

    def err(a):
        return float(np.median(np.abs(a - ref) / (ref + 0.05 * ref.mean())))

    assert err(img) < 0.025  # what is left is resampling twice (measured 0.018)
    # Discriminating: the mirror image is far off, and so is a shift by one pixel.
    assert err(img[:, ::-1]) > 0.1
    assert min(err(np.roll(img, s, a)) for s in (-1, 1) for a in (0, 1)) > 1.5 * err(img)
    assert mi.variant() == default_variant()


def test_base_on_the_pixel_and_axis_through_the_vertical_vanishing_point(tmp_path):
    cam = _camera()
    at = (80.0, 118.0)
    res = insert_object(_photo(), cam, at, load_mesh(str(_pole_file(tmp_path))), spp=8)
    assert res.base_px == pytest.approx(at, abs=1e-6)
    rows = np.flatnonzero(res.mask.max(1) > 0.3)
    bottom = rows.max()
    cols = np.arange(W)
    centres = np.array([(res.mask[r] * cols).sum() / res.mask[r].sum() + 0.5 for r in rows])
    assert bottom + 1 == pytest.approx(at[1], abs=2)
    assert centres[-1] == pytest.approx(at[0], abs=2)
    # The pole's image direction points at the vertical vanishing point (world up projected).
    slope = np.polyfit(rows + 0.5, centres, 1)[0]
    axis = np.array([slope, 1.0]) / math.hypot(slope, 1.0)
    up = cam.R @ np.array([0.0, 1.0, 0.0])
    # Looking down: the vanishing point of verticals lies below, where the rays' down end goes.
    vp = np.array([W / 2 + cam.focal_px * -up[0] / -up[2], H / 2 - cam.focal_px * -up[1] / -up[2]])
    to_vp = (vp - np.array(at)) / np.linalg.norm(vp - np.array(at))
    angle = math.degrees(math.acos(min(1.0, abs(float(axis @ to_vp)))))
    assert angle < 1.5


def test_away_from_object_and_shadow_the_photo_is_unchanged(tmp_path):
    photo = _photo()
    res = insert_object(photo, _camera(), (60.0, 125.0), load_mesh("sphere", height=0.3), spp=8)
    changed = np.any(res.image != photo, axis=-1)
    assert changed[res.mask > 0.5].mean() > 0.9  # the object is there
    # The sky, and the ground across the image from the object, are bit for bit the photo.
    assert not changed[: H // 3].any()
    far = np.abs(res.image[:, W // 2 :].astype(int) - photo[:, W // 2 :]).max(-1)
    assert (far == 0).mean() > 0.995 and far.max() <= 3  # at most the sky it hides, faintly


def test_y_up_and_z_up_meshes_stand_the_same_way(tmp_path):
    cam = _camera()
    masks = [
        insert_object(
            _photo(), cam, (100.0, 120.0), load_mesh(str(_pole_file(tmp_path, up)), up=up), spp=8
        ).mask
        > 0.5
        for up in ("y", "z")
    ]
    iou = (masks[0] & masks[1]).sum() / (masks[0] | masks[1]).sum()
    assert iou > 0.95


def test_named_meshes_stand_on_the_ground_and_are_sized():
    for name in ("sphere", "cone", "barrel", "rocket", "tower"):
        m = load_mesh(name, height=1.3)
        assert m.bounds[0][1] == pytest.approx(0.0, abs=1e-9)
        assert m.bounds[1][1] == pytest.approx(1.3)
        assert abs(m.bounds[:, 0].mean()) < 1e-9 and abs(m.bounds[:, 2].mean()) < 1e-9


@pytest.mark.parametrize("name", ["cone", "rocket", "tower"])
def test_pointed_and_creased_meshes_render_without_black_patches(name):
    """Seen from below its tip (a tall object, a wide camera) and from above at a wide angle,
    no part of a primitive turns black: a tip or a rim shared by faces facing many ways once
    averaged their normals and shaded the surface beside them as facing away."""
    m = load_mesh(name)
    for height, camera, at in ((2.6, _camera(5.0, 0.0, 96.0), (100, 140)),
                               (0.5, _camera(-15.0, 6.0, 112.0), (90, 135))):  # fmt: skip
        mesh = m.copy().apply_scale(height / m.extents[1])
        res = insert_object(_photo(), camera, at, mesh, spp=8, seed=1)
        inside = res.mask > 0.9
        assert inside.sum() > 60
        assert (res.image[inside].max(1) < 40).mean() < 0.002, (name, height)


def test_ground_point_rejects_the_sky():
    cam = _camera(pitch=0.0, roll=0.0)
    with pytest.raises(ValueError, match="above the horizon"):
        ground_point(cam, 100, 40, 1.6)
    with pytest.raises(ValueError, match="outside"):
        ground_point(cam, 500, 140, 1.6)
    p = ground_point(cam, 100, 150, 1.6)
    assert p[1] == pytest.approx(0.0, abs=1e-9) and p[2] > 0


def test_cli_insert_and_its_errors(tmp_path, capsys):
    src = tmp_path / "photo.png"
    write_image(src, _photo())
    out = tmp_path / "out.png"
    assert (
        main(
            [
                "insert",
                str(src),
                "--at",
                "100,120",
                "--mesh",
                "cone",
                "-o",
                str(out),
                "--vfov-deg",
                "55",
                "--pitch-deg",
                "-12",
                "--roll-deg",
                "6",
                "--spp",
                "4",
            ]
        )
        == 0
    )
    assert read_rgb(out).shape == (H, W, 3)
    err = capsys.readouterr().err
    assert "rendering" in err and "4/4" in err  # progress over the four renders
    cases = [
        (["--at", "100,20"], "above the horizon", 1),
        (["--at", "100,120", "--mesh", "no-such-mesh"], "no such mesh", 1),
        (["--at", "100,120", "--vfov-deg", "50"], "all three", 2),  # a usage error
        (["--at", "100,120", "--vfov-deg", "-50"], "strictly between 0 and 180", 2),
        (["--at", "100,120", "--spp", "0"], "1 or more samples per pixel", 2),
        (["--at", "100,120", "--object-height", "0"], "--object-height 0 is impossible", 2),
        (["--at", "100,120", "--camera-height", "-1"], "--camera-height -1 is impossible", 2),
        (["--at", "100,120", "--light", str(src)], "twice as wide as it is tall", 1),
        (["--at", "100,120", "-o", str(src)], "would overwrite the input", 2),
        (["--at", "100,120", "--object-height", "inf"], "inf is not a finite number", 2),
        (["--at", "100,120", "--yaw-deg", "inf"], "inf is not a finite number", 2),
        (["--at", "100,120", "-o", str(tmp_path / "x.txt")], "unsupported output format", 2),
    ]
    for extra, message, code in cases:
        args = [
            "insert",
            str(src),
            "--mesh",
            "cone",
            "-o",
            str(out),
            "--vfov-deg",
            "55",
            "--pitch-deg",
            "-12",
            "--roll-deg",
            "6",
            *extra,
        ]
        if "--vfov-deg" in extra:
            args = ["insert", str(src), "--mesh", "cone", "-o", str(out), *extra]
        try:
            got = main(args)
        except SystemExit as stop:  # argparse's own usage errors
            got = stop.code
        assert got == code
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"\xff\xd8\xff\xe0 not really")
    assert main(["insert", str(bad), "--at", "1,1", "--mesh", "cone", "-o", str(out)]) == 1
    assert "bad.jpg" in capsys.readouterr().err
    # A point outside the photo is refused before its camera is estimated.
    assert main(["insert", str(src), "--at", "5000,10", "--mesh", "cone", "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert "lies outside the" in err and "estimated camera" not in err
    assert len(err.splitlines()) == 1
