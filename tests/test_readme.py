"""The README's set-up commands are the ones that work: run them as a new user would."""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```bash\n(.*?)```", text, re.S).group(1)
    return [line for line in block.splitlines() if line.strip()]


def test_readme_opens_with_install_main_job_and_tests():
    cmds = _commands()
    assert cmds[0].startswith("pip install ") and '-e ".[dev]"' in cmds[0]
    assert cmds[1].startswith("photocal calibrate")
    assert cmds[2] == "python -m pytest"
    ci = (ROOT / ".ci" / "run").read_text()
    assert cmds[0].replace("pip install ", "pip install --quiet ") in ci and cmds[2] in ci


def test_readme_main_job_runs(tmp_path):
    args = shlex.split(_commands()[1])
    exe = Path(sys.executable).with_name("photocal")
    cmd = [str(exe) if exe.exists() else "photocal"] + args[1:]
    out = subprocess.run(
        cmd,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    assert out.returncode == 0, out.stderr
    assert "example.jpg" in out.stdout and "vfov" in out.stdout
    overlay = tmp_path / "overlays" / "example.jpg"
    assert overlay.exists() and overlay.stat().st_size > 10_000
