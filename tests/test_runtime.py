"""The ONNX runtime: the shipped ONNX model is the shipped checkpoint, without torch."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest

from photocal import Calibrator
from photocal.calibrator import default_model_path, example_photo_path
from photocal.cli import main
from photocal.imageio import read_rgb
from photocal.runtime import load_onnx, quantize_onnx, read_checkpoint_info

FIXTURES = Path(__file__).parent / "fixtures"
PHOTOS = [example_photo_path(), *sorted(FIXTURES.glob("*.jpg"))]


# How far the int8 model may answer from the float checkpoint, degrees (roll, pitch, vFoV):
# about the 95th percentile of the differences over 800 validation crops
INT8_AGREEMENT_DEG = {"roll": 0.5, "pitch": 0.5, "vfov": 1.0}


def test_the_shipped_onnx_model_is_the_checkpoint_in_int8():
    torch_calib = Calibrator.load(backend="torch", refine=False)
    onnx_calib = Calibrator.load(backend="onnx", refine=False)
    for photo in PHOTOS:
        a, b = torch_calib.calibrate(photo), onnx_calib.calibrate(photo)
        for k, tol in INT8_AGREEMENT_DEG.items():
            assert math.degrees(abs(getattr(a, k) - getattr(b, k))) < tol, (photo, k)
        assert a.to_json().keys() == b.to_json().keys()
    net, bins, pre, info = load_onnx(default_model_path("onnx"))
    assert pre == torch_calib.preprocess and info == torch_calib.info
    assert all(np.array_equal(bins[k].edges, torch_calib.bins[k].edges) for k in bins)
    meta = net.session.get_modelmeta().custom_metadata_map
    assert json.loads(meta["photocal_quantization"])["calibration_photos"] == 256
    # float weights (an initializer, not a DequantizeLinear's output): the three heads and each
    # network's first three convolutions, nothing else
    graph = onnx.load(default_model_path("onnx")).graph
    weights = {t.name for t in graph.initializer}
    float_ops = [
        n.op_type for n in graph.node if n.op_type in ("Conv", "Gemm") and n.input[1] in weights
    ]
    assert sorted(float_ops) == ["Conv"] * 6 + ["Gemm"] * 3
    assert sum(n.op_type == "Conv" for n in graph.node) == 130  # the rest quantized
    assert _int8_weight_range(graph) <= 64  # see _int8_weight_range


def _int8_weight_range(graph) -> int:
    """The largest |weight| of an int8 graph. Within 64 (7 bits), ONNX Runtime's uint8 x int8
    products cannot saturate in the 16-bit pairwise sums of CPUs without VNNI (AVX2), which
    would make their answers differ from other CPUs' (2 x 255 x 64 <= 32767)."""
    from onnx import numpy_helper

    weights = [
        numpy_helper.to_array(t) for t in graph.initializer if t.data_type == onnx.TensorProto.INT8
    ]
    assert weights
    return int(max(np.abs(w.astype(int)).max() for w in weights))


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
    checkpoint = Calibrator.load(backend="torch")  # the float export computes what it does
    probs = [
        c.predict_distributions([np.full((60, 80, 3), 90, np.uint8)]) for c in (calib, checkpoint)
    ]
    assert all(np.allclose(probs[0][k], probs[1][k], atol=1e-5) for k in probs[0])
    assert main(["calibrate", "--example", "--json", "--model", str(out)]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[0])["vfov_deg"] > 0
    assert main(["model", "info", str(out)]) == 0  # an export's metadata reads like its source
    printed = capsys.readouterr()
    assert json.loads(printed.out) == read_checkpoint_info(default_model_path())
    assert "roll and horizon from" in printed.err and "field of view from" in printed.err

    # int8 from the float export, calibrated on a few photos: smaller, and close to the float
    small = quantize_onnx(out, [read_rgb(p) for p in PHOTOS], tmp_path / "q.onnx")
    assert small.stat().st_size < 0.7 * out.stat().st_size
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx", "q.onnx"]  # nothing left
    quantized, float_ = (Calibrator.load(m, refine=False) for m in (small, out))
    for photo in PHOTOS:
        a, b = float_.calibrate(photo), quantized.calibrate(photo)
        for k, tol in INT8_AGREEMENT_DEG.items():
            assert math.degrees(abs(getattr(a, k) - getattr(b, k))) < tol, (photo, k)
    assert read_checkpoint_info(small) == read_checkpoint_info(out)
    assert _int8_weight_range(onnx.load(small).graph) <= 64
    meta = load_onnx(small)[0].session.get_modelmeta().custom_metadata_map
    assert json.loads(meta["photocal_quantization"])["calibration_photos"] == len(PHOTOS)
    assert main(["model", "info", str(small)]) == 0
    printed = capsys.readouterr()
    assert f"calibrated on {len(PHOTOS)} photos" in printed.err
    assert json.loads(printed.out)["quantization"]["calibration_photos"] == len(PHOTOS)


def test_an_int8_export_needs_photos_to_calibrate_on(tmp_path, capsys):
    out = str(tmp_path / "q.onnx")
    assert main(["model", "export-onnx", out, "--int8", str(tmp_path / "nowhere")]) == 1
    assert "no such folder" in capsys.readouterr().err
    assert main(["model", "export-onnx", out, "--int8", str(PHOTOS[0])]) == 1
    assert "not a folder" in capsys.readouterr().err
    assert main(["model", "export-onnx", out, "--model", str(default_model_path("onnx"))]) == 2
    assert "a .safetensors checkpoint is needed" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["model", "export-onnx", out, "--int8", str(tmp_path / "empty")]) == 1
    assert "no photos and no dataset build" in capsys.readouterr().err
    assert main(["model", "export-onnx", out, "--int8", str(tmp_path), "--int8-photos", "0"]) == 2
    assert "--int8-photos 0: must be at least 1" in capsys.readouterr().err
    assert main(["model", "export-onnx", out, "--int8-photos", "8"]) == 2
    assert "only with --int8" in capsys.readouterr().err
    assert main(["model", "export-onnx", str(tmp_path), "--int8", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    photo = tmp_path / "photo.jpg"  # an export never lands on a file of another kind
    photo.write_bytes(PHOTOS[0].read_bytes())
    assert main(["model", "export-onnx", str(photo)]) == 2
    assert "give a .onnx file" in capsys.readouterr().err
    assert photo.read_bytes() == PHOTOS[0].read_bytes()
    (tmp_path / "val-00000.tar").write_bytes(b"")
    assert main(["model", "export-onnx", out, "--int8", str(tmp_path)]) == 1
    assert "a dataset build without training shards" in capsys.readouterr().err
    assert not (tmp_path / "q.onnx").exists()
    with pytest.raises(ValueError, match="would overwrite the model"):
        quantize_onnx(default_model_path("onnx"), [], default_model_path("onnx"))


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
