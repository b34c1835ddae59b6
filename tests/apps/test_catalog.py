"""The catalogue: indexing that resumes and only redoes what changed, exact search by horizon,
and retrieval that finds photos whose true horizon is like the query's."""

import json
import math
import os
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from photocal.apps.catalog import Catalog, border_points
from photocal.calibrator import CameraEstimate
from photocal.camera import Camera
from photocal.cli import main
from photocal.data.augment import tonemap
from photocal.imageio import write_image
from photocal.panorama import crop_from_panorama, load_panorama
from photocal.registry import sha256_file

FIXTURE = Path(__file__).parents[1] / "fixtures" / "courtyard.exr"


def _estimate(rng) -> CameraEstimate:
    vfov, pitch, roll = (
        math.radians(rng.uniform(30, 80)),
        math.radians(rng.uniform(-25, 25)),
        math.radians(rng.uniform(-20, 20)),
    )
    return CameraEstimate(640, 480, vfov, pitch, roll, 0.1, 0.05, 0.02, rho=0.0)


def test_search_is_the_exact_nearest_by_the_stored_points(tmp_path):
    rng = np.random.default_rng(0)
    with Catalog(tmp_path / "c.sqlite") as cat:
        ests = [_estimate(rng) for _ in range(3000)]
        for i, est in enumerate(ests):
            cat.add(f"/photos/{i:05d}.jpg", (1, 0.0, "x"), est, "model")
        cat.db.commit()
        stored = [(r["path"], r["horizon_left"], r["horizon_right"], r["vfov_deg"]) for r in cat]
        pts = np.array([(s[1], s[2]) for s in stored if s[1] is not None])
        assert len(pts) > 2500  # most horizons cross the frame; the rest are stored as nulls
        for q in range(40):
            left, right = rng.uniform(-0.2, 1.2, 2)
            vfov = (50.0, 6.0) if q % 2 else (None, None)
            got = cat.search(left, right, k=4, vfov_deg=vfov[0], vfov_tol=vfov[1])
            cand = [s for s in stored if s[1] is not None]
            if vfov[0] is not None:
                cand = [s for s in cand if abs(s[3] - vfov[0]) <= vfov[1]]
            want = sorted(math.hypot(s[1] - left, s[2] - right) for s in cand)[:4]
            assert [round(m.distance, 9) for m in got] == [round(d, 9) for d in want]


@pytest.fixture(scope="module")
def crops(tmp_path_factory):
    """40 crops of a held-out panorama with known cameras, as photo files."""
    folder = tmp_path_factory.mktemp("crops")
    pano = load_panorama(FIXTURE)
    rng = np.random.default_rng(7)
    truth = {}
    for i in range(40):
        cam = Camera.from_vfov(
            320,
            240,
            math.radians(rng.uniform(40, 70)),
            math.radians(rng.uniform(-20, 20)),
            math.radians(rng.uniform(-15, 15)),
        )
        path = folder / "sub" / f"c{i:02d}.jpg" if i % 3 else folder / f"c{i:02d}.jpg"
        path.parent.mkdir(exist_ok=True)
        write_image(path, tonemap(crop_from_panorama(pano, cam, rng.uniform(-3, 3)), rng))
        (_, yl), (_, yr) = cam.horizon_endpoints()
        truth[str(path.resolve())] = (yl / cam.height, yr / cam.height)
    return folder, truth


def test_index_resumes_and_redoes_only_what_changed(crops, tmp_path, capsys):
    folder, _ = crops
    db = tmp_path / "cat.sqlite"
    args = ["index", str(folder), "--db", str(db), "-q"]
    assert main(args) == 0
    assert "40 added, 0 updated, 0 unchanged, 0 removed, 0 failed" in capsys.readouterr().err
    assert main(args) == 0
    assert "0 added, 0 updated, 40 unchanged" in capsys.readouterr().err
    first = folder / "c00.jpg"
    os.utime(first, (1e9, 1e9))  # touched, same content: not calibrated again
    changed = folder / "sub" / "c01.jpg"
    changed.write_bytes((folder / "sub" / "c02.jpg").read_bytes())  # new content
    (folder / "bad.jpg").write_bytes(b"\xff\xd8 not a photo")
    (folder / "gone.jpg").symlink_to(folder / "nothere.jpg")
    assert main(args) == 1  # bad files: reported, skipped, exit status 1
    err = capsys.readouterr().err
    assert "bad.jpg" in err and "0 added, 1 updated, 39 unchanged, 0 removed, 2 failed" in err
    assert "gone.jpg: a link to nothing" in err
    (folder / "bad.jpg").unlink()
    (folder / "gone.jpg").unlink()
    gone = folder / "sub" / "c04.jpg"
    keep = gone.read_bytes()
    gone.unlink()
    assert main(args) == 0
    assert "0 added, 0 updated, 39 unchanged, 1 removed" in capsys.readouterr().err
    gone.write_bytes(keep)
    with sqlite3.connect(db) as c:  # the schema other tools read
        cols = {r[1] for r in c.execute("PRAGMA table_info(photos)")}
    assert {"path", "sha256", "horizon_left", "horizon_right", "vfov_deg", "model_sha256"} <= cols


def test_an_interrupted_index_loses_and_repeats_nothing(crops, tmp_path):
    from photocal import Calibrator

    folder, _ = crops
    real = Calibrator.load()
    calls = []

    class Interrupted:  # the real calibrator, stopped by Ctrl-C at the 11th photo
        def calibrate(self, path):
            calls.append(path)
            if len(calls) == 11:
                raise KeyboardInterrupt
            return real.calibrate(path)

    with Catalog(tmp_path / "c.sqlite") as cat:
        with pytest.raises(KeyboardInterrupt):
            cat.index(folder, calibrator=Interrupted(), progress=False)
        assert len(cat) == 10
        report = cat.index(folder, calibrator=Interrupted(), progress=False)
    assert (report.added, report.unchanged) == (30, 10)
    assert len(calls) == 11 + 30  # the 10 done were not calibrated again


def test_retrieval_finds_photos_with_a_like_true_horizon(crops, tmp_path, capsys):
    folder, truth = crops
    db = tmp_path / "cat.sqlite"
    assert main(["index", str(folder), "--db", str(db), "-q"]) == 0
    paths = sorted(truth)
    all_pairs = [math.dist(truth[a], truth[b]) for i, a in enumerate(paths) for b in paths[i + 1 :]]
    median_pair = float(np.median(all_pairs))
    closer = []
    for q in paths:
        capsys.readouterr()
        assert main(["search", "--db", str(db), "--like", q, "-k", "4", "--json"]) == 0
        rows = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
        assert len(rows) == 4 and q not in {r["path"] for r in rows}
        assert [r["distance"] for r in rows] == sorted(r["distance"] for r in rows)
        closer += [math.dist(truth[r["path"]], truth[q]) < median_pair for r in rows]
    assert np.mean(closer) >= 0.65, np.mean(closer)
    montage = tmp_path / "m.jpg"
    assert main(["search", "--db", str(db), "--horizon", "0.5,0.5", "--montage", str(montage)]) == 0
    assert montage.stat().st_size > 5000
    capsys.readouterr()  # never written over a photo it shows
    assert main(["search", "--db", str(db), "--horizon", "0.5,0.5", "-k", "1", "--json"]) == 0
    shown = Path(json.loads(capsys.readouterr().out)["path"])
    before = shown.read_bytes()
    at = ["search", "--db", str(db), "--horizon", "0.5,0.5", "-k", "1", "--montage", str(shown)]
    assert main(at) == 2 and "would overwrite the catalogued photo" in capsys.readouterr().err
    assert shown.read_bytes() == before
    capsys.readouterr()  # a search nothing matches says so, and is not an error
    assert main(["search", "--db", str(db), "--horizon", "0.5,0.5", "--vfov-deg", "170"]) == 0
    out, err = capsys.readouterr()
    assert out == "" and "no catalogued photo matches" in err


def test_border_points_and_bad_queries(tmp_path, capsys):
    est = CameraEstimate(400, 300, math.radians(50), 0.0, 0.0, 0.1, 0.1, 0.1, rho=0.0)
    assert border_points(est) == pytest.approx((0.5, 0.5))
    up = est.replace(pitch=math.radians(60))  # horizon far below the frame
    assert border_points(up) is None and border_points(est.replace(pitch=None)) is None
    assert main(["search", "--db", str(tmp_path / "none.sqlite"), "--horizon", "0.5,0.5"]) == 1
    assert "no such catalogue" in capsys.readouterr().err
    assert main(["search", "--db", str(tmp_path), "--horizon", "0.5,0.5"]) == 1
    assert "is a folder, not a catalogue" in capsys.readouterr().err
    montage = ["--montage", str(tmp_path / "m.xyz")]  # refused before any search
    assert (
        main(["search", "--db", str(tmp_path / "none.sqlite"), "--horizon", "0.5,0.5", *montage])
        == 2
    )
    assert "unsupported output format '.xyz'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["search", "--db", "x", "--horizon", "0.5"])
    assert exc.value.code == 2
    db = tmp_path / "cat.sqlite"
    for bad in (["-k", "0"], ["--vfov-deg", "500"], ["--vfov-deg", "50", "--vfov-tol", "-1"]):
        assert main(["search", "--db", str(db), "--horizon", "0.5,0.5", *bad]) == 2
    (tmp_path / "empty").mkdir()
    photo = tmp_path / "p.jpg"
    write_image(photo, np.zeros((64, 64, 3), np.uint8))
    for where, says in ((tmp_path / "empty", "no images found"), (tmp_path / "nope", "no such"),
                        (photo, "is a file, not a folder")):  # fmt: skip
        capsys.readouterr()
        assert main(["index", str(where), "--db", str(db)]) in (1, 2)
        assert says in capsys.readouterr().err and not db.exists()  # nothing left behind


def test_another_model_reindexes_unless_kept(crops, tmp_path, capsys):
    from photocal.calibrator import default_model_path
    from photocal.model import update_checkpoint_info

    folder, _ = crops
    db = tmp_path / "cat.sqlite"
    other = tmp_path / "other.safetensors"  # the same network, another file (another digest)
    update_checkpoint_info(default_model_path(), other, {"note": "a copy"})
    assert main(["index", str(folder), "--db", str(db), "-q"]) == 0
    capsys.readouterr()
    keep = ["index", str(folder), "--db", str(db), "-q", "--model", str(other), "--keep-model"]
    assert main(keep) == 0
    assert "0 added, 0 updated, 40 unchanged" in capsys.readouterr().err
    assert main(["index", str(folder), "--db", str(db), "-q", "--model", str(other)]) == 0
    assert "0 added, 40 updated, 0 unchanged" in capsys.readouterr().err
    with sqlite3.connect(db) as c:
        digests = {r[0] for r in c.execute("SELECT DISTINCT model_sha256 FROM photos")}
    assert len(digests) == 1 and digests != {sha256_file(default_model_path())}
