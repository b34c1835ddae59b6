import hashlib
import json
import math

import numpy as np
import pytest

from photocal.data.build import (
    BuildConfig,
    assign_splits,
    build_dataset,
    check_dataset,
    export_labelled_folder,
    iter_shard,
    list_shards,
    sample_crops,
)
from photocal.data.sources import read_manifest


def _cfg():
    return BuildConfig(
        seed=3,
        crops_per_panorama={"train": 30, "val": 10, "test": 10},
        val_scenes=1,
        test_scenes=1,
        shard_size=40,
    )


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.glob("*.tar")}


def test_build_splits_labels_and_resume(pano_folder, tmp_path):
    out = tmp_path / "ds"
    summary = build_dataset(pano_folder, out, _cfg(), progress=False)
    splits = summary["splits"]
    assert splits["train"]["crops"] == 120 and splits["val"]["crops"] == 10
    scenes = [set(splits[s]["scenes"]) for s in ("train", "val", "test")]
    assert not (scenes[0] & scenes[1] or scenes[0] & scenes[2] or scenes[1] & scenes[2])
    lo, hi = _cfg().effective_heights
    n = 0
    for shard in list_shards(out, "train"):
        for image, label in iter_shard(shard):
            n += 1
            assert image.dtype == np.uint8 and image.shape == (label["height"], label["width"], 3)
            assert lo <= label["height"] <= hi
            assert 0.2 <= label["vfov"] <= 1.8 and abs(label["roll"]) < math.pi / 2
            # The source resolves the crop at the largest effective height.
            assert label["source_density"] * hi / label["height"] >= 1.0 - 1e-9
            assert label["rho_clipped"] == pytest.approx(np.clip(label["rho"], -1.6, 1.6))
    assert n == 120
    assert "distribution_vs_table1" in summary and summary["last_run"]["crops_per_second"] > 0

    # Rerun: nothing is redone; deleting one shard rebuilds exactly the same bytes.
    before = _digest(out)
    again = build_dataset(pano_folder, out, _cfg(), progress=False)
    assert again["splits"] == summary["splits"]
    victim = sorted(before)[0]
    (out / victim).unlink()
    build_dataset(pano_folder, out, _cfg(), progress=False)
    assert _digest(out) == before


def test_build_refuses_other_config_in_same_folder(pano_folder, tmp_path):
    out = tmp_path / "ds"
    build_dataset(pano_folder, out, _cfg(), progress=False)
    other = _cfg()
    other.seed = 4
    with pytest.raises(ValueError, match=r"another config or panorama set \(seed\)"):
        build_dataset(pano_folder, out, other, progress=False)


def test_export_labelled_folder(pano_folder, tmp_path):
    out = tmp_path / "ds"
    build_dataset(pano_folder, out, _cfg(), progress=False)
    n = export_labelled_folder(pano_folder, out, tmp_path / "test", long_side=200, progress=False)
    labels = json.loads((tmp_path / "test" / "labels.json").read_text())
    assert n == len(labels) == 10
    from PIL import Image

    for lab in labels:
        assert {"file", "vfov_deg", "pitch_deg", "roll_deg", "scene"} <= set(lab)
        with Image.open(tmp_path / "test" / lab["file"]) as im:
            assert max(im.size) == 200


def test_a_damaged_shard_is_found_and_rebuilt(pano_folder, tmp_path):
    out = tmp_path / "ds"
    build_dataset(pano_folder, out, _cfg(), progress=False)
    before = _digest(out)
    check_dataset(out)  # whole: nothing to say
    victim = out / sorted(before)[0]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])  # cut short
    with pytest.raises(ValueError, match=f"{victim.name}: damaged"):
        check_dataset(out)
    build_dataset(pano_folder, out, _cfg(), progress=False)  # the rerun makes it again
    assert _digest(out) == before
    check_dataset(out)


def test_a_panorama_changed_since_its_fetch_is_refused(pano_folder, tmp_path):
    import shutil

    from photocal.registry import sha256_file

    panos = tmp_path / "panos"
    shutil.copytree(pano_folder, panos)
    manifest = json.loads((panos / "manifest.json").read_text())
    for r in manifest["panoramas"]:
        r["sha256"] = sha256_file(panos / r["file"])
    (panos / "manifest.json").write_text(json.dumps(manifest))
    build_dataset(panos, tmp_path / "ok", _cfg(), progress=False)  # as fetched: built
    first, second = (panos / r["file"] for r in manifest["panoramas"][:2])
    first.write_bytes(second.read_bytes())  # another valid panorama under its name
    with pytest.raises(ValueError, match=f"{first.name}: not the file its manifest lists"):
        build_dataset(panos, tmp_path / "bad", _cfg(), progress=False)


def test_an_export_never_mixes_with_another(pano_folder, tmp_path):
    build_dataset(pano_folder, tmp_path / "a", _cfg(), progress=False)
    other = _cfg()
    other.seed = 4
    build_dataset(pano_folder, tmp_path / "b", other, progress=False)
    out = tmp_path / "photos"
    export_labelled_folder(pano_folder, tmp_path / "a", out, long_side=200, progress=False)
    labels = (out / "labels.json").read_text()
    # the same export again: finished, nothing changed
    export_labelled_folder(pano_folder, tmp_path / "a", out, long_side=200, progress=False)
    assert (out / "labels.json").read_text() == labels
    for dataset, long_side in ((tmp_path / "b", 200), (tmp_path / "a", 120)):
        with pytest.raises(ValueError, match="holds an export of another dataset"):
            export_labelled_folder(pano_folder, dataset, out, long_side=long_side, progress=False)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "holiday.jpg").write_bytes(b"x")
    with pytest.raises(ValueError, match="not empty and not an export"):
        export_labelled_folder(pano_folder, tmp_path / "a", tmp_path / "mine", progress=False)
    with pytest.raises(ValueError, match="no such dataset folder"):
        export_labelled_folder(pano_folder, tmp_path / "none", tmp_path / "new", progress=False)
    assert not (tmp_path / "new").exists()


def test_splits_keep_duplicate_files_of_a_scene_together():
    records = [{"scene": s} for s in ["a-1", "a-2", "b-1", "b-2", "c-1", "c-1", "c-2"]]
    split = assign_splits(records, 1, 1, seed=0)
    assert set(split) == {"a-1", "a-2", "b-1", "b-2", "c-1", "c-2"}
    assert sorted(split.values()).count("val") == 1
    with pytest.raises(ValueError, match="scenes"):
        assign_splits(records, 3, 3, seed=0)


def test_a_panorama_too_coarse_for_any_crop_is_an_error_not_a_hang(pano_folder, tmp_path):
    from photocal.imageio import write_image

    coarse = tmp_path / "coarse"
    coarse.mkdir()
    records = read_manifest(pano_folder)
    for r in records:  # every panorama 64 px wide: 10 px per radian, no crop 56 px tall fits
        write_image(coarse / r["file"], np.full((32, 64, 3), 0.5, np.float32))
    (coarse / "manifest.json").write_text(json.dumps({"panoramas": records}))
    with pytest.raises(ValueError, match="64 px wide cannot resolve crops 56 px tall"):
        build_dataset(coarse, tmp_path / "out", _cfg(), progress=False)


def test_missing_manifest(tmp_path):
    with pytest.raises(ValueError, match="manifest"):
        build_dataset(tmp_path, tmp_path / "out", _cfg(), progress=False)
    with pytest.raises(ValueError, match="nowhere: no such folder"):
        build_dataset(tmp_path / "nowhere", tmp_path / "out", _cfg(), progress=False)


def test_extras_lit_by_a_held_out_sky_stay_out(pano_folder, tmp_path):
    """A rendered or composited panorama that shows a validation or test scene's sky would
    leak that scene into training: each fold's build leaves such extras out."""
    from photocal.imageio import write_image

    cfg = BuildConfig(
        val_scenes=1,
        test_scenes=1,
        effective_heights=(8, 12),
        crops_per_panorama={"train": 2, "val": 2, "test": 2},
        extra_crops_per_panorama=3,
    )
    splits = assign_splits(read_manifest(pano_folder), 1, 1, cfg.seed)
    held = sorted(s for s, v in splits.items() if v != "train")
    train = sorted(s for s, v in splits.items() if v == "train")
    extra = tmp_path / "extra"
    extra.mkdir()
    recs = []
    for k, sky in enumerate([held[0], train[0], held[1], None]):
        name = f"render-test-{k}.exr"
        write_image(extra / name, np.full((128, 256, 3), 0.2 + 0.1 * k, np.float32))
        recs.append(
            {
                "file": name,
                "scene": f"render-test-{k}",
                "source": "test",
                "version": "0",
                "licence": "CC0-1.0",
                "width": 256,
                "height": 128,
                "sha256": "",
                "original": name,
                **({"sky": f"{sky}.exr"} if sky else {}),
            }
        )
    (extra / "manifest.json").write_text(json.dumps({"panoramas": recs}))
    summary = build_dataset(pano_folder, tmp_path / "ds", cfg, progress=False, extra=[extra])
    assert summary["extra_left_out_held_out_sky"] == ["render-test-0.exr", "render-test-2.exr"]
    got = set(summary["splits"]["train"]["scenes"])
    assert {"render-test-1", "render-test-3"} <= got and not {
        "render-test-0",
        "render-test-2",
    } & got
    assert summary["splits"]["train"]["crops"] == 4 * 2 + 2 * 3


def test_build_cameras_option_cuts_wide_crops_that_the_source_resolves(
    pano_folder, tmp_path, capsys
):
    from photocal.cli import main

    out = tmp_path / "wide"
    assert (
        main(
            [
                "data",
                "build",
                "--panoramas",
                str(pano_folder),
                "--out",
                str(out),
                "--cameras",
                "wide",
                "--crops-per-panorama",
                "30",
                "--eval-crops-per-panorama",
                "10",
                "--val-scenes",
                "1",
                "--test-scenes",
                "1",
                "--seed",
                "3",
                "-q",
            ]
        )
        == 0
    )
    labels = [
        lab
        for split in ("train", "val")
        for shard in list_shards(out, split)
        for _, lab in iter_shard(shard)
    ]
    v = np.degrees([lab["vfov"] for lab in labels])
    assert v.max() > 70 and v.min() >= 20
    # The sharpness trap stays closed: every accepted crop is resolved by its source.
    hi = BuildConfig().effective_heights[1]
    assert all(lab["source_density"] * hi / lab["height"] >= 1.0 - 1e-9 for lab in labels)
    with pytest.raises(SystemExit) as exc:  # argparse: a usage error
        main(
            [
                "data",
                "build",
                "--panoramas",
                str(pano_folder),
                "--out",
                str(out),
                "--cameras",
                "fisheye",
            ]
        )
    assert exc.value.code == 2


def _fake_shard(path, first, n):
    """A shard of ``n`` 8x8 crops numbered from ``first``, each a flat grey of its number."""
    import io
    import tarfile

    import cv2

    with tarfile.open(path, "w") as tar:
        for i in range(first, first + n):
            for ext, data in (
                ("png", cv2.imencode(".png", np.full((8, 8, 3), i, np.uint8))[1].tobytes()),
                ("json", json.dumps({"roll": 0.0}).encode()),
            ):
                info = tarfile.TarInfo(f"{i:07d}.{ext}")
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))


def test_sample_crops_draws_across_shards_until_it_has_enough(tmp_path):
    _fake_shard(tmp_path / "train-00000.tar", 0, 10)
    _fake_shard(tmp_path / "train-00001.tar", 10, 10)
    picked = sample_crops(tmp_path, 15)
    values = [int(c[0, 0, 0]) for c in picked]
    assert len(values) == len(set(values)) == 15  # ten of one shard, five of the other
    assert sorted(values) == sorted(int(c[0, 0, 0]) for c in sample_crops(tmp_path, 15))
    assert len(sample_crops(tmp_path, 256)) == 20  # all there is
    with pytest.raises(ValueError, match="no 'val' shards"):
        sample_crops(tmp_path, 4, split="val")
    (tmp_path / "train-00002.tar").write_bytes(b"not a tar file")
    with pytest.raises(ValueError, match="train-00002.tar: not a readable shard"):
        sample_crops(tmp_path, 30)
