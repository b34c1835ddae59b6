"""The plain install (``pip install photocal``, no extras: no torch), in a fresh virtual
environment: every subcommand's help works, the core commands run for real (the network on ONNX
Runtime), and each optional side names its extra in one line with exit status 1, never a
traceback."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.install

SUBCOMMANDS = [
    [],
    ["calibrate"],
    ["index"],
    ["search"],
    ["transfer"],
    ["evaluate"],
    ["perceptual"],
    ["insert"],
    ["meshes"],
    ["meshes", "fetch"],
    ["meshes", "list"],
    ["serve"],
    ["study"],
    ["study", "pairs"],
    ["study", "serve"],
    ["study", "analyse"],
    ["data"],
    ["data", "fetch"],
    ["data", "crop"],
    ["data", "build"],
    ["data", "render"],
    ["data", "export"],
    ["model"],
    ["model", "info"],
    ["model", "fit-uncertainty"],
    ["train"],
]


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """A fresh venv holding photocal and its core dependencies only (no torch) -> its
    ``photocal``."""
    venv = tmp_path_factory.mktemp("plain") / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
    done = subprocess.run([*pip, str(ROOT)], capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-3000:]
    return venv / "bin" / "photocal"


def _run(exe, *args, cwd):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(
        [str(exe), *map(str, args)], capture_output=True, text=True, cwd=cwd, env=env, timeout=300
    )


def test_the_plain_install_has_no_optional_side(plain):
    python = plain.with_name("python")
    optional = ["torch", "OpenEXR", "matplotlib", "mitsuba", "trimesh", "fastapi", "uvicorn"]
    optional += ["pebble", "prometheus_client", "ray"]
    code = f"import importlib.util as u; print([m for m in {optional!r} if u.find_spec(m)])"
    out = subprocess.run([str(python), "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("sub", SUBCOMMANDS, ids=lambda s: " ".join(s) or "photocal")
def test_every_help_works(plain, tmp_path, sub):
    out = _run(plain, *sub, "--help", cwd=tmp_path)
    assert out.returncode == 0 and "usage: photocal" in out.stdout, out.stderr
    assert "Traceback" not in out.stderr


def _labelled_folder(folder: Path) -> Path:
    folder.mkdir()
    rng = np.random.default_rng(0)
    labels = []
    for i in range(2):
        img = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
        Image.fromarray(img).save(folder / f"im{i}.png")
        labels.append({"file": f"im{i}.png", "vfov_deg": 50, "pitch_deg": 0, "roll_deg": 0})
    (folder / "labels.json").write_text(json.dumps(labels))
    return folder


def test_the_core_runs_for_real(plain, tmp_path):
    out = _run(plain, "calibrate", "--example", "--json", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert 40 < json.loads(out.stdout)["vfov_deg"] < 70
    out = _run(plain, "calibrate", "--example", "--json", "--backend", "onnx", cwd=tmp_path)
    assert out.returncode == 0 and 40 < json.loads(out.stdout)["vfov_deg"] < 70, out.stderr
    for fmt, made in (("opencv", "example.yaml"), ("colmap", "cameras.txt")):
        out = _run(plain, "calibrate", "--example", "--export", fmt, "--export-dir", tmp_path / fmt,
                   cwd=tmp_path)  # fmt: skip
        assert out.returncode == 0 and (tmp_path / fmt / made).exists(), out.stderr
    out = _run(plain, "perceptual", "--truth", "60,0,0", "--estimate", "60,0,12", cwd=tmp_path)
    assert out.returncode == 0 and json.loads(out.stdout)["sensitivity"] > 50
    folder = _labelled_folder(tmp_path / "labelled")
    rep = tmp_path / "rep"
    out = _run(plain, "evaluate", folder, "--methods", "constant", "--out", rep, "--no-plots", "-q",
               cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0 and (rep / "report.md").exists(), out.stderr
    pano = tmp_path / "pano.jpg"
    Image.fromarray(np.random.default_rng(1).integers(0, 255, (256, 512, 3), np.uint8)).save(pano)
    crop = tmp_path / "crop.png"
    out = _run(plain, "data", "crop", pano, "--vfov-deg", "60", "-o", crop, cwd=tmp_path)
    assert out.returncode == 0 and crop.exists(), out.stderr
    out = _run(plain, "meshes", "list", cwd=tmp_path)
    assert out.returncode == 0 and "sphere" in out.stdout


def test_each_optional_side_names_its_extra(plain, tmp_path):
    folder = _labelled_folder(tmp_path / "labelled")
    (tmp_path / "pano.exr").write_bytes(b"v/1\x01 not really")
    photo = folder / "im0.png"
    cases = [
        (["evaluate", folder, "--methods", "constant", "--out", tmp_path / "r"], "eval"),
        (
            ["insert", photo, "--at", "80,100", "--mesh", "sphere", "-o", tmp_path / "o.png"],
            "render",
        ),  # fmt: skip
        (["data", "fetch", tmp_path / "p"], "data"),
        (["data", "build", "--panoramas", tmp_path, "--out", tmp_path / "d"], "data"),
        (["data", "render", tmp_path / "r", "--panoramas", tmp_path], "data"),
        (
            ["data", "export", "--panoramas", tmp_path, "--dataset", tmp_path, "--out", tmp_path],
            "data",
        ),  # fmt: skip
        (
            ["data", "crop", tmp_path / "pano.exr", "--vfov-deg", "60", "-o", tmp_path / "c.png"],
            "data",
        ),  # fmt: skip
        (["serve", "--port", "8099", "--data-dir", tmp_path / "svc"], "service"),
        (["study", "pairs", folder, "--out", tmp_path / "pairs"], "render"),
        (
            [
                "study",
                "serve",
                "--pairs",
                tmp_path,
                "--db",
                tmp_path / "s.db",
                "--admin-token-file",
                tmp_path / "admin-token.txt",
            ],
            "study",
        ),  # fmt: skip
        (
            ["study", "analyse", "--pairs", tmp_path, "--db", tmp_path / "s.db", "--out", tmp_path],
            "eval",
        ),  # fmt: skip
        (["model", "export-onnx", tmp_path / "m.onnx"], "torch"),
        (["train", "--data", tmp_path, "--out", tmp_path / "run"], "torch"),
        (["explain", photo, "-o", tmp_path / "f.png"], "torch"),
        (
            ["model", "fit-uncertainty", "--fit", folder, "-o", tmp_path / "m.safetensors"],
            "torch",
        ),  # fmt: skip
        (["calibrate", photo, "--backend", "torch"], "torch"),
        (["calibrate", photo, "--ray"], "ray"),
    ]
    for args, extra in cases:
        out = _run(plain, *args, cwd=tmp_path)
        lines = out.stderr.strip().splitlines()
        assert out.returncode == 1 and len(lines) == 1, (args, out.stderr)
        assert f"pip install 'photocal[{extra}]'" in lines[0] and "Traceback" not in out.stderr
    assert not (tmp_path / "p").exists()  # data fetch downloaded nothing first
