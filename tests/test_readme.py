"""The README's commands are the ones that work: run them as a new user would.

The set-up block is checked as written; every other command of the README runs, in a folder
holding the files it names (a photo, a labelled folder, a panorama), in the README's order.
The long ones run with tiny arguments (fewer crops, steps, samples); nothing is left unrun
except the set-up commands that CI itself runs (the install, this test suite).
"""

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pillow_heif
import pytest
from manhattan import manhattan_image
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]

# Commands CI runs itself, around this suite.
NOT_HERE = {'pip install torch==2.13.0 -e ".[dev]"', "python -m pytest"}

# The long commands, made tiny: (regular expression, replacement).
TINY = [
    (r"(?<!extra)--crops-per-panorama \d+", "--crops-per-panorama 1 --eval-crops-per-panorama 2"),
    (r"--extra-crops-per-panorama \d+", "--extra-crops-per-panorama 1"),
    (r"(photocal data render .*)--n \d+", r"\1--n 1 --width 512 --spp 1"),
    (
        r"(photocal study pairs .*)--n \d+",
        r"\1--n 20 --size 160x120 --spp 2 --min-object-px 8 --min-sentinel-object-px 12 "
        "--sentinel-every 5",
    ),
    (r"^(photocal study (serve|invite) .*)$", r"\1 --batch-size 8 --sentinels 2"),  # 20 pairs
    (r"max_steps=\d+", "max_steps=2"),
    (r"val_every=\d+", "val_every=2"),
    (r"^(photocal train (?!.*--set).*)$", r"\1 --set max_steps=2 val_every=2 batch_size=8"),
    (r"^(photocal train (?=.*--set)(?!.*max_steps).*)$", r"\1 max_steps=2 val_every=2"),
    (
        r"^(torchrun .*photocal\.cli train (?!.*--set).*)$",
        r"\1 --set max_steps=2 val_every=2 batch_size=8",
    ),
    (r"^(photocal insert .*)$", r"\1 --spp 4"),
]


def _blocks() -> list[list[str]]:
    """The README's bash blocks, as commands (continuations joined, comments dropped)."""
    text = (ROOT / "README.md").read_text()
    blocks = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        joined = re.sub(r"\\\n\s*", " ", block)
        cmds = [re.sub(r"\s+#\s.*$", "", line).strip() for line in joined.splitlines()]
        blocks.append([c for c in cmds if c and not c.startswith("#")])
    return blocks


def _commands() -> list[str]:
    return _blocks()[0]


def test_readme_opens_with_install_main_job_and_tests():
    cmds = _commands()
    assert cmds[0].startswith("pip install ") and '-e ".[dev]"' in cmds[0]
    assert cmds[1].startswith("photocal calibrate")
    assert cmds[2] == "python -m pytest"
    assert set(cmds) - {cmds[1]} == NOT_HERE
    ci = (ROOT / ".ci" / "run").read_text()
    assert cmds[0].replace("pip install ", "pip install --quiet ") in ci and cmds[2] in ci


def _env(folder: Path) -> dict:
    bin_dir = str(Path(sys.executable).parent)
    return {
        **os.environ,
        "PATH": bin_dir + os.pathsep + os.environ.get("PATH", ""),
        "PYTHONWARNINGS": "ignore",
        "PHOTOCAL_MESHES": str(folder / "meshes"),
    }


def test_readme_main_job_runs(tmp_path):
    out = subprocess.run(
        _commands()[1], shell=True, cwd=tmp_path, capture_output=True, text=True, timeout=300,
        env=_env(tmp_path),
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "example.jpg" in out.stdout and "vfov" in out.stdout
    overlay = tmp_path / "overlays" / "example.jpg"
    assert overlay.exists() and overlay.stat().st_size > 10_000


def _tiny(cmd: str) -> str:
    for pattern, repl in TINY:
        cmd = re.sub(pattern, repl, cmd)
    return cmd


def _workspace(folder: Path) -> None:
    """The files the README's commands name, as a user would have them."""
    from photocal.calibrator import example_photo_path
    from photocal.camera import Camera
    from photocal.imageio import write_image

    shutil.copy(example_photo_path(), folder / "photo.jpg")
    (folder / "photos" / "trip").mkdir(parents=True)
    for name in ("canon-6d.jpg", "olympus-sp720uz.jpg"):
        shutil.copy(ROOT / "tests" / "fixtures" / name, folder / "photos" / "trip" / name)
    shutil.copy(example_photo_path(), folder / "photos" / "beach.jpg")
    # transfer: a tower photo and a street photo seen by much the same camera
    shutil.copy(example_photo_path(), folder / "tower.jpg")
    with Image.open(example_photo_path()) as im:
        im.crop((40, 30, im.width - 40, im.height - 30)).resize(im.size).save(folder / "street.jpg")
    (folder / "shots" / "day").mkdir(parents=True)
    pillow_heif.register_heif_opener()
    Image.open(example_photo_path()).save(folder / "shots" / "day" / "a.heic")
    crop = Camera.from_vfov(640, 480, np.radians(60), np.radians(-6), np.radians(2))
    write_image(folder / "crop.png", manhattan_image(crop, seed=1))
    pano = np.zeros((256, 512, 3), np.float32)
    pano[:128] = (0.6, 0.8, 1.6)
    pano[128:] = (0.2, 0.18, 0.15)
    write_image(folder / "pano.exr", pano)
    testset = folder / "testset"
    testset.mkdir()
    labels = []
    for i, (v, p, r) in enumerate([(50, 5, -3), (65, -10, 6), (42, 12, 1), (58, -2, -5)]):
        cam = Camera.from_vfov(480, 360, np.radians(v), np.radians(p), np.radians(r))
        write_image(testset / f"t{i}.png", manhattan_image(cam, seed=i, yaw_deg=25 + 5 * i))
        labels.append({"file": f"t{i}.png", "vfov_deg": v, "pitch_deg": p, "roll_deg": r})
    (testset / "labels.json").write_text(json.dumps(labels))


def _serve(cmd: str, folder: Path) -> None:
    """``study serve`` runs until stopped: it must answer, keep /admin locked, and stop."""
    port = int(re.search(r"--port (\d+)", cmd).group(1)) if "--port" in cmd else 8000
    with socket.socket() as s:
        if s.connect_ex(("127.0.0.1", port)) == 0:
            pytest.skip(f"port {port} is taken here")
    proc = subprocess.Popen(
        cmd, shell=True, cwd=folder, env=_env(folder), stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    try:
        deadline, page = time.monotonic() + 120, None
        while page is None and time.monotonic() < deadline and proc.poll() is None:
            try:
                page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5).read()
            except (urllib.error.URLError, ConnectionError):
                time.sleep(0.5)
        assert page and b"<form" in page, proc.stderr.read() if proc.poll() is not None else ""
        with pytest.raises(urllib.error.HTTPError) as locked:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/admin", timeout=5)
        assert locked.value.code == 401
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 15)
        proc.wait(30)


def _start_service(cmd: str, folder: Path) -> subprocess.Popen:
    """``photocal serve`` in the background, once it answers (its data in FOLDER/service)."""
    port = int(re.search(r"--port (\d+)", cmd).group(1))
    with socket.socket() as s:
        if s.connect_ex(("127.0.0.1", port)) == 0:
            pytest.skip(f"port {port} is taken here")
    env = {**_env(folder), "PHOTOCAL_SERVICE_DIR": str(folder / "service")}
    proc = subprocess.Popen(cmd, shell=True, cwd=folder, env=env, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)  # fmt: skip
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read()
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5)
            return proc
        except (urllib.error.URLError, ConnectionError):
            time.sleep(0.5)
    os.killpg(proc.pid, 9)
    raise AssertionError(f"{cmd}: did not answer within 120 s")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory, download_cache):
    folder = tmp_path_factory.mktemp("readme")
    _workspace(folder)
    # The registry downloads the other tests made (data fetch and meshes fetch keep theirs in
    # FOLDER/.downloads): the same packages, fetched once.
    for sub in ("panoramas", "meshes"):
        (folder / sub).mkdir()
        (folder / sub / ".downloads").symlink_to(download_cache, target_is_directory=True)
    # the study's pairs use the scanned meshes: fetched here too, so each block can run alone
    fetched = subprocess.run(["photocal", "meshes", "fetch", "-q"], cwd=folder, env=_env(folder),
                             capture_output=True, text=True, timeout=600)  # fmt: skip
    assert fetched.returncode == 0, fetched.stderr
    return folder


# What each block of the README leaves behind (the blocks run in order, in one folder).
MADE = {
    1: ["cams.jsonl", "out/a.heic.jpg"],
    2: ["report/report.md"],
    3: ["catalog.sqlite", "similar.jpg"],
    4: ["pasted.png"],
    5: ["out.png", "meshes/bunny.off"],
    6: ["service/service.sqlite"],
    7: ["pairs/manifest.jsonl", "invites.csv", "analysis"],
    8: [
        "crop.png",
        "runs/mine/best.safetensors",
        "runs/ddp/best.safetensors",
        "runs/shipped/best.safetensors",
    ],
}


@pytest.mark.network  # data fetch and meshes fetch read the package registries
@pytest.mark.parametrize("block", sorted(MADE))
def test_every_readme_command_runs(workspace, block):
    assert len(_blocks()) == len(MADE) + 1  # a new block of commands gets its checks here
    services = []  # `photocal serve` runs beside the block's next commands
    try:
        for cmd in _blocks()[block]:
            assert cmd not in NOT_HERE
            cmd = _tiny(cmd)
            if " study serve " in f" {cmd} ":
                _serve(cmd, workspace)
                continue
            if cmd.startswith("photocal serve"):
                services.append(_start_service(cmd, workspace))
                continue
            t0 = time.monotonic()
            out = subprocess.run(
                cmd, shell=True, cwd=workspace, env=_env(workspace), capture_output=True, text=True,
                timeout=900,
            )  # fmt: skip
            assert out.returncode == 0, f"{cmd}\n{out.stderr[-3000:]}"
            assert "Traceback" not in out.stderr, cmd
            print(f"{time.monotonic() - t0:6.1f} s  {cmd}")
            if cmd.startswith("photocal perceptual"):  # the README's comment gives the answer
                said = re.search(
                    r'perceptual --truth 60,0,0 .*"sensitivity": ([\d.]+)',
                    (ROOT / "README.md").read_text(),
                )
                assert json.loads(out.stdout)["sensitivity"] == float(said.group(1))
            if "--json > cams.jsonl" in cmd:
                rows = [json.loads(x) for x in (workspace / "cams.jsonl").read_text().splitlines()]
                assert len(rows) == 3 and all("vfov_deg" in r for r in rows)
            if cmd.startswith("curl"):
                row = json.loads(out.stdout)
                assert row["path"] == "photo.jpg" and row["width"] == 800 and "overlay_url" in row
    finally:
        for proc in services:
            os.killpg(proc.pid, 15)
            proc.wait(30)
    for made in MADE[block]:
        assert (workspace / made).exists(), made
