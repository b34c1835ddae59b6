"""Stellarium landscapes read as Stellarium draws them, on small synthetic landscapes."""

import json
import math

import numpy as np
import pytest
from PIL import Image

from photocal.data.stellarium import composite_sky, landscape_rgba, native_width

W = 720  # 2 px per degree


def _skyline_lat(rgba: np.ndarray) -> np.ndarray:
    """Latitude (deg) of the first opaque pixel of every column."""
    h = rgba.shape[0]
    top = (rgba[..., 3] > 0.5).argmax(0)
    return 90.0 - (top + 0.5) / h * 180.0


def _texture(path, w: int, h: int, opaque_from: float, colour=(200, 120, 40)):
    """RGBA texture opaque below the fraction ``opaque_from`` of its height (OpenGL v)."""
    img = np.zeros((h, w, 4), np.uint8)
    img[..., :3] = colour
    row = int(round((1.0 - opaque_from) * h))
    img[row:, :, 3] = 255
    Image.fromarray(img).save(path)


def _ini(folder, **keys):
    lines = ["[landscape]", "name = Test", "author = Test author"]
    lines += [f"{k} = {v}" for k, v in keys.items()]
    (folder / "landscape.ini").write_text("\n".join(lines) + "\n")


def test_spherical_texture_spans_its_altitudes(tmp_path):
    # Texture from +30 deg (top) to -90: opaque below its row for 0 deg -> skyline at 0.
    _texture(tmp_path / "pano.png", 720, 240, opaque_from=90 / 120)
    _ini(tmp_path, type="spherical", maptex="pano.png", maptex_top=30, angle_rotatez=12.5)
    rgba = landscape_rgba(tmp_path, W)
    assert rgba.shape == (360, 720, 4)
    assert np.abs(_skyline_lat(rgba) - 0.0).max() <= 0.6
    # 2 px per degree of texture, rounded down to a power of two: never more than is there.
    assert native_width(tmp_path) == 512


@pytest.mark.parametrize("mode", ["sin", "tan", "calibrated"])
def test_old_style_sides_follow_stellarium_heights(tmp_path, mode):
    shift, alt = -20.0, 40.0
    # Where Stellarium puts altitude 0 on the texture (its legacy sin / tan heights).
    if mode == "sin":
        frac = -math.sin(math.radians(shift)) / math.sin(math.radians(alt))
    elif mode == "tan":
        frac = -math.tan(math.radians(shift)) / math.tan(math.radians(alt))
    else:
        frac = -shift / alt
    for i in range(4):
        _texture(tmp_path / f"s{i}.png", 90, 80, opaque_from=frac, colour=(60 * i, 80, 40))
    ground = np.full((64, 64, 3), 90, np.uint8)
    Image.fromarray(ground).save(tmp_path / "g.png")
    keys = {
        "type": "old_style",
        "nbsidetex": 4,
        "nbside": 4,
        "groundtex": "g.png",
        "ground": "groundtex:0:0:1:1",
        "decor_alt_angle": alt,
        "decor_angle_shift": shift,
        "ground_angle_shift": shift,
        "decor_angle_rotatez": 30,
        "ground_angle_rotatez": 10,
    }
    keys.update({f"tex{i}": f"s{i}.png" for i in range(4)})
    keys.update({f"side{i}": f"tex{i}:0:0:1:1" for i in range(4)})
    if mode == "tan":
        keys["tan_mode"] = "true"
    if mode == "calibrated":
        keys["calibrated"] = "true"
    _ini(tmp_path, **keys)
    rgba = landscape_rgba(tmp_path, W)
    assert np.abs(_skyline_lat(rgba)).max() <= 1.0
    # Everything below the horizon is land (sides, then the ground disc); the sky is empty.
    assert rgba[181:, :, 3].min() > 0.99 and rgba[:170, :, 3].max() == 0.0
    # Four sides of 90 deg each, turned by decor_angle_rotatez = 30 deg: the first side's
    # colour starts 30 deg right of longitude 0 (column 360 + 60).
    red = rgba[175, :, 0]
    assert red[360 + 62] < 0.01 and red[360 + 58] > 0.1  # side 0 (red 0) after side 3


def test_composite_sky_fills_only_the_transparent_part():
    rng = np.random.default_rng(0)
    land = np.zeros((90, 180, 4), np.float32)
    land[45:, :, :3] = 0.2
    land[45:, :, 3] = 1.0
    sky = rng.uniform(0.5, 5.0, (64, 128, 3)).astype(np.float32)
    out = composite_sky(land, sky, yaw=0.3, sky_to_land=3.0)
    assert out.shape == (90, 180, 3) and np.isfinite(out).all()
    assert np.allclose(out[45:], 0.2)  # the land untouched
    lum = out[:45] @ np.array([0.2126, 0.7152, 0.0722])
    assert np.median(lum) == pytest.approx(0.6, rel=0.05)  # 3x the land near the horizon
    assert lum.std() > 0.05  # a real (varying) sky, not a flat fill


def test_fetch_rejects_an_unknown_source(tmp_path):
    from photocal.data.sources import fetch_panoramas

    with pytest.raises(ValueError, match="unknown panorama source 'sun360'"):
        fetch_panoramas(tmp_path, sources=("sun360",), progress=False)


def test_an_extra_scene_may_come_in_several_files(pano_folder, tmp_path):
    """Each Stellarium landscape comes under two skies: one scene, two files, train only."""
    from photocal.data.build import BuildConfig, build_dataset
    from photocal.imageio import write_image

    extra = tmp_path / "extra"
    extra.mkdir()
    recs = []
    for k in range(2):
        name = f"stellarium-test-sky{k}.exr"
        write_image(extra / name, np.full((128, 256, 3), 0.3 + k, np.float32))
        recs.append(
            {
                "file": name,
                "scene": "stellarium-test",
                "source": "test",
                "version": "0",
                "licence": "CC0-1.0",
                "width": 256,
                "height": 128,
                "sha256": "",
                "original": name,
            }
        )
    (extra / "manifest.json").write_text(json.dumps({"panoramas": recs}))
    cfg = BuildConfig(
        val_scenes=1,
        test_scenes=1,
        effective_heights=(8, 12),
        crops_per_panorama={"train": 2, "val": 2, "test": 2},
        extra_crops_per_panorama=[5],
    )
    summary = build_dataset(pano_folder, tmp_path / "ds", cfg, progress=False, extra=[extra])
    assert "stellarium-test" in summary["splits"]["train"]["scenes"]
    assert summary["splits"]["train"]["crops"] == 4 * 2 + 2 * 5


def test_fetching_some_sources_keeps_the_others_listed(tmp_path):
    from photocal.data.sources import fetch_panoramas

    (tmp_path / "blender-city.exr").write_bytes(b"x")
    rec = {"file": "blender-city.exr", "scene": "blender-city", "sha256": "0"}
    gone = {"file": "open3d-park.exr", "scene": "open3d-park", "sha256": "0"}  # file missing
    (tmp_path / "manifest.json").write_text(json.dumps({"panoramas": [rec, gone]}))
    assert fetch_panoramas(tmp_path, sources=(), progress=False) == [rec]


def test_each_stellarium_file_names_its_sky():
    """The composited sky is recorded per file ('sky', as rendered panoramas do), and it is one
    of the real panoramas, so a build can tell when it belongs to a held-out scene."""
    from photocal.data.sources import DEFAULT_SOURCES, LIT_BY, SOURCE_FILES

    real = {f"{f}.exr" for s in DEFAULT_SOURCES for f in SOURCE_FILES[s]}
    assert set(LIT_BY) == set(SOURCE_FILES["stellarium"])
    assert set(LIT_BY.values()) <= real
    assert all(fid.endswith(sky.removesuffix(".exr")) for fid, sky in LIT_BY.items())
