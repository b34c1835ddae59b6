"""``photocal calibrate --ray``: Ray Data on this machine gives the plain CLI's results, resumes
without repeats, and writes Parquet."""

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("ray")
pq = pytest.importorskip("pyarrow.parquet")


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """50 photos of varied skies and horizons, and one broken file."""
    folder = tmp_path_factory.mktemp("archive")
    rng = np.random.default_rng(0)
    for i in range(50):
        h, w = 180, 240
        img = np.zeros((h, w, 3), np.uint8)
        split = int(rng.integers(50, 130))
        img[:split] = rng.integers(100, 240, 3)
        img[split:] = rng.integers(20, 120, 3)
        img = np.clip(img + rng.integers(0, 25, img.shape), 0, 255).astype(np.uint8)
        Image.fromarray(img).save(folder / f"p{i:02d}.jpg")
    (folder / "broken.jpg").write_bytes(b"\xff\xd8\xff not a photo")
    return folder


def _calibrate(*args):
    cmd = [sys.executable, "-m", "photocal.cli", "calibrate", *map(str, args), "--backend", "onnx"]
    out = subprocess.run([*cmd, "-q"], capture_output=True, text=True, timeout=600)
    return out


def _rows(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_ray_gives_the_plain_results_and_resumes_without_repeats(photos, tmp_path):
    plain = _calibrate(photos, "-o", tmp_path / "plain.jsonl")
    assert plain.returncode == 1  # the broken file
    # An interrupted run: the plain CLI did 20 photos, Ray does the rest into the same file.
    first = sorted(photos.glob("p*.jpg"))[:20]
    assert _calibrate(*first, "-o", tmp_path / "mixed.jsonl").returncode == 0
    ray = _calibrate(photos, "--ray", "--ray-workers", "2", "-o", tmp_path / "mixed.jsonl",
                     "--parquet", tmp_path / "parquet")  # fmt: skip
    assert ray.returncode == 1 and "20 inputs already" in ray.stderr, ray.stderr[-2000:]
    assert "31 calibrated" not in ray.stderr and "30 calibrated, 1 failed" in ray.stderr
    want = {r["path"]: r for r in _rows(tmp_path / "plain.jsonl")}
    got = _rows(tmp_path / "mixed.jsonl")
    paths = [r["path"] for r in got]
    assert len(paths) == len(set(paths)) == 51 and set(paths) == set(want)
    for r in got:
        w = want[r["path"]]
        assert ("error" in r) == ("error" in w)
        if "error" not in r:
            for key in ("vfov_deg", "pitch_deg", "roll_deg"):
                assert abs(r[key] - w[key]) <= 0.01, (r["path"], key)
    table = pq.read_table(tmp_path / "parquet").to_pydict()
    assert len(table["path"]) == 31 and sum(e is not None for e in table["error"]) == 1
    again = _calibrate(photos, "--ray", "--ray-workers", "2", "--parquet", tmp_path / "parquet")
    # The Parquet folder holds this run's 30 photos: the 20 the plain run did are done again.
    assert "30 inputs already" in again.stderr and "20 calibrated, 1 failed" in again.stderr


def test_ray_flags_are_checked_first(photos, tmp_path):
    for args, says in ((["--ray-workers", "2"], "need --ray"),
                       (["--ray", "--overlay", tmp_path / "o"], "not available with --ray"),
                       (["--ray", "--ray-workers", "0"], "impossible")):  # fmt: skip
        out = _calibrate(photos, *args)
        assert out.returncode == 2 and says in out.stderr and len(out.stderr.splitlines()) == 1
    listed = tmp_path / "list.txt"
    listed.write_text(f"{photos / 'p00.jpg'}\ns3://no-such-bucket/x.jpg\n")
    out = _calibrate(f"@{listed}", "--json")
    assert out.returncode == 1 and "a URI is read with --ray only" in out.stdout
