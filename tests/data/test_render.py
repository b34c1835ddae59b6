import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mitsuba")

from photocal.data.render import (  # noqa: E402
    KINDS,
    render_panorama,
    render_scenes,
    render_sky_mask,
)

SPLIT = {"val_scenes": 1, "test_scenes": 1}


def test_cube_faces_stitch_back_into_the_environment():
    """An empty scene lit by a panorama renders as that panorama (orientation, no mirror)."""
    import cv2

    from photocal.rendering import mitsuba, to_mitsuba_envmap

    mi = mitsuba("test")
    rng = np.random.default_rng(0)
    pano = cv2.GaussianBlur(rng.uniform(0.1, 1.0, (64, 128, 3)).astype(np.float32), (0, 0), 2)
    pano[:32, 96:] += 2.0  # a bright patch in the upper right: breaks every symmetry
    scene = {
        "type": "scene",
        "integrator": {"type": "path"},
        "env": {"type": "envmap", "bitmap": mi.Bitmap(to_mitsuba_envmap(pano))},
    }
    out = render_panorama(scene, (0.0, 1.6, 0.0), width=128, spp=4)

    def err(a):
        return float(np.median(np.abs(a - pano) / (pano + 0.05)))

    assert err(out) < 0.06
    assert err(out[:, ::-1]) > 3 * err(out) and err(out[::-1]) > 3 * err(out)


def test_the_sky_mask_is_where_rays_hit_nothing():
    """A ground plane 1.6 m below the eye and one box: sky above the horizon, ground below it,
    and the box's solid angle taken out of the sky where photocal's panoramas put it (to the
    right of the centre for +x: a mirrored mask would fail)."""
    from photocal.rendering import mitsuba
    from photocal.spherical import equirect_pixel, lonlat

    mi = mitsuba("test")
    box = {
        "type": "cube",  # 2 m wide and deep, 3 m tall, 4 m to the right (+x), 10 m ahead (+z)
        "to_world": mi.ScalarTransform4f().translate([4.0, 1.5, 10.0]).scale([1.0, 1.5, 1.0]),
    }
    plane = {
        "type": "rectangle",
        "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], -90).scale(1e4),
    }
    scene = {"type": "scene", "ground": plane, "box": box}
    sky = render_sky_mask(scene, (0.0, 1.6, 0.0), width=256)
    assert sky.shape == (128, 256) and 0.0 <= sky.min() and sky.max() <= 1.0
    lat = 90.0 - (np.arange(128) + 0.5) * 180.0 / 128
    assert sky[lat > 1.0].mean() > 0.97 and sky[lat < -1.0].max() == 0.0
    # the box's near face spans about +-5 deg about its centre's azimuth, up to 1.4 m above the
    # eye at 9 m (8.8 deg)
    lon, _ = lonlat(np.array([4.0, 0.0, 10.0]))
    col, _ = equirect_pixel(lon, 0.0, 256, 128)
    c = int(round(float(col)))
    top = math.degrees(math.atan2(1.4, 9.0))
    below_top = (lat > 1.0) & (lat < top - 1.5)
    assert sky[below_top, c - 2 : c + 3].max() == 0.0
    mirrored = 255 - c
    assert sky[below_top, mirrored - 2 : mirrored + 3].min() > 0.97
    assert sky[below_top, :64].mean() > 0.97  # none of it behind


def test_render_scenes_is_resumable_and_train_only(pano_folder, tmp_path):
    from photocal.data.build import BuildConfig, build_dataset
    from photocal.data.sources import read_manifest

    out = tmp_path / "rendered"
    recs = render_scenes(out, pano_folder, n=3, width=64, spp=2, progress=False, **SPLIT)
    assert len(recs) == 3 and all(r["source"] == "render" and r["kind"] in KINDS for r in recs)
    stamps = {p.name: p.stat().st_mtime_ns for p in out.glob("*.exr")}
    recs = render_scenes(out, pano_folder, n=4, width=64, spp=2, progress=False, **SPLIT)
    assert len(recs) == 4  # one more; the first three untouched
    assert all(stamps[n] == (out / n).stat().st_mtime_ns for n in stamps)
    # Lit only by training-split skies: the manifest's split of the real scenes is respected.
    cfg = BuildConfig(
        val_scenes=1,
        test_scenes=1,
        crops_per_panorama={"train": 2, "val": 2, "test": 2},
        extra_crops_per_panorama=3,
        effective_heights=(8, 12),
    )
    ds = tmp_path / "ds"
    build_dataset(pano_folder, ds, cfg, progress=False, extra=[out])
    splits = json.loads((ds / "splits.json").read_text())
    assert {splits[r["scene"]] for r in recs} == {"train"}
    # Each panorama names the real sky that lit it, and every one is a training-split scene.
    scene_of = {r["file"]: r["scene"] for r in read_manifest(pano_folder)}
    assert {splits[scene_of[r["sky"]]] for r in recs} == {"train"}
    summary = json.loads((ds / "summary.json").read_text())
    assert all(not s.startswith("render") for s in summary["splits"]["test"]["scenes"])
    assert summary["splits"]["train"]["crops"] == 4 * 2 + 4 * 3
    assert math.isfinite(summary["train_mean_camera"]["vfov_deg"])


def _skies(pano_folder):
    return sorted(pano_folder.glob("synth-*.exr"))


FIXTURES = Path(__file__).parents[1] / "fixtures"


@pytest.mark.parametrize("generator", [1, 2])  # run 10's scenes; the shipped model's (run 16's)
def test_the_generators_still_draw_the_scenes_trained_on(pano_folder, generator):
    """A change to the renderer must not change a generator's scenes: seed for seed, the kinds
    that the manifests of the trained models record (their first 12 scenes, kept as fixtures)."""
    from photocal.data.render import random_scene, random_scene_with_terrain

    draw = {1: random_scene, 2: random_scene_with_terrain}[generator]
    manifest = FIXTURES / f"rendered_scenes_generator{generator}.json"
    recorded = json.loads(manifest.read_text())["panoramas"]
    assert {r["version"] for r in recorded} == {f"photocal-render-{generator}"}
    assert [draw(r["seed"], _skies(pano_folder))[2] for r in recorded] == [
        r["kind"] for r in recorded
    ]


@pytest.mark.parametrize("kind", ["square", "slope", "hills"])
def test_second_generator_kinds_stand_the_camera_on_lit_ground(pano_folder, kind):
    """The new outdoor kinds: ground faces up under the eye (a one-sided surface seen from
    behind renders black), sky above, and the eye height within the generator's range."""
    from photocal.data.render import KINDS_WITH_TERRAIN, random_scene_with_terrain

    seed = next(
        s
        for s in range(500)
        if KINDS_WITH_TERRAIN[int(np.random.default_rng([s, 8]).integers(len(KINDS_WITH_TERRAIN)))]
        == kind
    )
    scene, eye, got, sky = random_scene_with_terrain(seed, _skies(pano_folder))
    assert got == kind and 0.5 <= eye[1] <= 8.0 and sky.startswith("synth-")
    pano = render_panorama(scene, eye, width=64, spp=4)
    below, above = pano[26:], pano[:6]  # latitudes under -56 and over 56 degrees
    assert np.median(below) > 0.01 and np.median(above) > 0.05


def test_second_generator_is_named_and_versioned_apart(pano_folder, tmp_path):
    from photocal.data.render import KINDS_WITH_TERRAIN

    recs = render_scenes(
        tmp_path / "r", pano_folder, n=2, width=32, spp=1, progress=False, generator=2, **SPLIT
    )
    assert [r["scene"] for r in recs] == ["render2-000-00000", "render2-000-00001"]
    assert all(
        r["version"] == "photocal-render-2" and r["kind"] in KINDS_WITH_TERRAIN for r in recs
    )
    with pytest.raises(ValueError, match="no scene generator 3"):
        render_scenes(tmp_path / "r", pano_folder, n=1, generator=3, progress=False, **SPLIT)
