"""Object transfer against the renderer: an object cut out of one photo and pasted into another
gets the pixel height and contact point that rendering it there gives."""

import math
from pathlib import Path

import numpy as np
import pytest

from photocal.apps.insert import insert_object
from photocal.apps.meshes import load_mesh
from photocal.apps.transfer import _contact_and_top, mismatch, transfer_object
from photocal.camera import Camera

pytest.importorskip("mitsuba")
trimesh = pytest.importorskip("trimesh")

W, H = 320, 240


def _camera(vfov, pitch, roll):
    return Camera.from_vfov(W, H, math.radians(vfov), math.radians(pitch), math.radians(roll))


def _photo(seed):
    rng = np.random.default_rng(seed)
    img = np.full((H, W, 3), 110, np.uint8)
    img[: H // 3] = (170, 190, 220)
    return np.clip(img + rng.integers(0, 25, img.shape), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def pole(tmp_path_factory):
    """A thin pole 1.8 m tall: its mask's lowest point is its contact point."""
    mesh = trimesh.creation.cylinder(radius=0.04, height=1.8, sections=16)  # axis +Z
    mesh.apply_translation((0, 0, 0.9))
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, (1, 0, 0)))
    path = tmp_path_factory.mktemp("mesh") / "pole.ply"
    mesh.export(path)
    return load_mesh(str(path))


def test_a_transferred_object_has_the_size_rendering_it_there_gives(pole):
    src_cam, dst_cam = _camera(50, -8, 3), _camera(65, -14, -4)
    src = insert_object(_photo(0), src_cam, (150, 150), pole, spp=4)
    at = (200, 160)
    direct = insert_object(_photo(1), dst_cam, at, pole, spp=4)
    moved = transfer_object(src.image, src_cam, src.mask, _photo(1), dst_cam, at=at)
    (xb, yb), (_, yt) = _contact_and_top(direct.mask)
    assert moved.height_px == pytest.approx(yb - yt, rel=0.05)
    assert moved.height_m == pytest.approx(1.8, rel=0.05)
    contact, _ = _contact_and_top(moved.mask)  # measured as on the rendered one
    assert math.dist(contact, (xb, yb)) <= 2.0


def test_a_transfer_into_its_own_camera_leaves_the_object_where_it_was(pole):
    cam = _camera(55, -10, 5)
    src = insert_object(_photo(2), cam, (120, 200), pole, spp=4)
    (xb, yb), _ = _contact_and_top(src.mask)
    same = transfer_object(src.image, cam, src.mask, src.image, cam, at=(xb, yb), shadow=0.0)
    a, b = src.mask > 0.5, same.mask > 0.5
    assert (a & b).sum() / (a | b).sum() > 0.85
    assert np.abs(same.image.astype(int) - src.image.astype(int)).mean() < 1.0


def test_default_row_keeps_the_source_size_and_mismatch_is_the_perceptual_measure(pole):
    src_cam, dst_cam = _camera(50, -8, 3), _camera(60, -12, 0)
    src = insert_object(_photo(3), src_cam, (160, 200), pole, spp=4)
    (_, yb), (_, yt) = _contact_and_top(src.mask)
    moved = transfer_object(src.image, src_cam, src.mask, _photo(4), dst_cam)
    assert moved.height_px == pytest.approx(yb - yt, rel=0.02)
    assert mismatch(src_cam, src_cam) < 10 < mismatch(_camera(50, -8, 3), _camera(50, -8, 25))


def test_cli_transfer_pastes_and_refuses_a_mismatched_target(tmp_path, capsys):
    from PIL import Image

    from photocal.cli import main
    from photocal.imageio import read_rgb

    photo = Path(__file__).parents[1] / "fixtures" / "canon-6d.jpg"
    w, h = Image.open(photo).size
    box = f"{w // 2 - 30},{h // 2},{w // 2 + 30},{h - 20}"
    out = tmp_path / "out.png"
    args = ["transfer", str(photo), "--box", box, "--to", str(photo), "-o", str(out)]
    assert main(args) == 0, capsys.readouterr().err
    assert read_rgb(out).shape == (h, w, 3) and "m tall" in capsys.readouterr().err
    tilted = tmp_path / "tilted.jpg"
    Image.open(photo).rotate(25, resample=Image.BICUBIC).save(tilted)
    args = ["transfer", str(photo), "--box", box, "--to", str(tilted), "-o", str(out)]
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "would notice" in err and "photocal search" in err
    assert main(args + ["--force"]) == 0
    assert main(args + ["--camera-height", "1.5", "--source-camera-height", "2"]) == 2
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:  # corners swapped: refused before any work
        main(["transfer", str(photo), "--box", "320,328,212,438", "--to", str(photo)])
    assert stop.value.code == 2 and "is empty: give X0 < X1" in capsys.readouterr().err
    # An output that would replace a photo it reads, or that no writer knows, is refused
    # before either photo is calibrated.
    copy = tmp_path / "target.jpg"
    copy.write_bytes(photo.read_bytes())
    hard = tmp_path / "hard.jpg"  # the same file under another name
    hard.hardlink_to(copy)
    for o, message in (
        (copy, "would overwrite the input"),
        (hard, "would overwrite the input"),
        (tmp_path / "x.txt", "'.txt'"),
    ):
        args = ["transfer", str(photo), "--box", box, "--to", str(copy), "-o", str(o)]
        assert main(args) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1 and "vfov" not in err
    assert copy.read_bytes() == photo.read_bytes()


def test_cli_transfer_names_a_box_or_mask_it_cannot_cut_from(tmp_path, capsys):
    from PIL import Image

    from photocal.cli import main

    photo = Path(__file__).parents[1] / "fixtures" / "canon-6d.jpg"
    w, h = Image.open(photo).size
    out = str(tmp_path / "out.png")
    whole = ["transfer", str(photo), "--box", f"0,0,{w},{h}", "--to", str(photo), "-o", out]
    assert main(whole) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "covers the whole" in err[0] and "Traceback" not in err[0]
    grey = tmp_path / "grey.png"
    Image.new("L", (w, h), 100).save(grey)
    assert main(["transfer", str(photo), "--mask", str(grey), "--to", str(photo), "-o", out]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no pixel of the mask is white" in err[0]
