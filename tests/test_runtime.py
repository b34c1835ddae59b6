"""The ONNX runtime: the shipped ONNX model is the shipped checkpoint, without torch."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from photocal import Calibrator
from photocal.calibrator import default_model_path, example_photo_path
from photocal.cli import main
from photocal.runtime import load_onnx, read_checkpoint_info

FIXTURES = Path(__file__).parent / "fixtures"
PHOTOS = [example_photo_path(), *sorted(FIXTURES.glob("*.jpg"))]


def test_the_shipped_onnx_model_agrees_with_the_checkpoint():
    torch_calib = Calibrator.load(backend="torch", refine=False)
    onnx_calib = Calibrator.load(backend="onnx", refine=False)
    for photo in PHOTOS:
        a, b = torch_calib.calibrate(photo), onnx_calib.calibrate(photo)
        for k in ("roll", "pitch", "vfov"):
            assert math.degrees(abs(getattr(a, k) - getattr(b, k))) < 0.05, (photo, k)
        assert a.to_json().keys() == b.to_json().keys()
    _, bins, pre, info = load_onnx(default_model_path("onnx"))
    assert pre == torch_calib.preprocess and info == torch_calib.info
    assert all(np.array_equal(bins[k].edges, torch_calib.bins[k].edges) for k in bins)


def test_the_onnx_backend_calibrates_without_importing_torch():
    code = (
        "import sys\nfrom photocal import Calibrator\n"
        "from photocal.calibrator import example_photo_path\n"
        "est = Calibrator.load(backend='onnx').calibrate(example_photo_path())\n"
        "print(round(est.vfov_deg), 'torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    vfov, torch_loaded = out.stdout.split()
    assert 45 < int(vfov) < 65 and torch_loaded == "False"


def test_export_onnx_writes_a_complete_model(tmp_path, capsys):
    out = tmp_path / "m.onnx"
    assert main(["model", "export-onnx", str(out)]) == 0
    # the two networks' 10.6 M weights stored in half precision, nothing else of size
    assert "opset" in capsys.readouterr().err and out.stat().st_size < 25e6
    assert [p.name for p in tmp_path.iterdir()] == ["m.onnx"]  # one self-contained file
    calib = Calibrator.load(out)  # an .onnx path runs on ONNX Runtime
    shipped = Calibrator.load(backend="onnx")
    probs = [
        c.predict_distributions([np.full((60, 80, 3), 90, np.uint8)]) for c in (calib, shipped)
    ]
    assert all(np.allclose(probs[0][k], probs[1][k], atol=1e-6) for k in probs[0])
    assert main(["calibrate", "--example", "--json", "--model", str(out)]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[0])["vfov_deg"] > 0
    assert main(["model", "info", str(out)]) == 0  # an export's metadata reads like its source
    printed = capsys.readouterr()
    assert json.loads(printed.out) == read_checkpoint_info(default_model_path())
    assert "roll and horizon from" in printed.err and "field of view from" in printed.err


def test_backend_choices_are_checked(tmp_path):
    with pytest.raises(ValueError, match="backend must be one of"):
        Calibrator.load(backend="tensorflow")
    with pytest.raises(ValueError, match="runs on the onnx backend"):
        Calibrator.load(default_model_path("onnx"), backend="torch")
    with pytest.raises(ValueError, match="runs .onnx models"):
        Calibrator.load(default_model_path(), backend="onnx")
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not an ONNX model"):
        Calibrator.load(tmp_path / "bad.onnx")
