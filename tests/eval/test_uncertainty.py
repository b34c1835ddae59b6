"""Fitting the sigma calibration, and the command that writes it into a checkpoint."""

import json

import numpy as np
import pytest

from photocal.cli import main
from photocal.eval.uncertainty import PARTS, _same_raw_threshold, fit_sigma, zs


def _pairs(n, scale, floor, seed=0):
    """Raw sigmas spread over 0.3-10 degrees and errors drawn with the true sigma
    hypot(scale * sigma, floor)."""
    rng = np.random.default_rng(seed)
    sd = np.exp(rng.uniform(np.log(0.3), np.log(10.0), n))
    return list(zip(rng.normal(0, np.hypot(scale * sd, floor)), sd))


def _thirds(pairs, floor, scale):
    z = zs(sorted(pairs, key=lambda p: p[1]), floor, scale)
    return [(part <= 1).mean() for part in np.array_split(z, PARTS)]


def test_a_scale_and_a_floor_are_recovered_together():
    pairs = _pairs(6000, 1.5, 4.0)  # overconfident by half, and 4 degrees it cannot see
    floor, scale = fit_sigma(pairs)
    assert scale == pytest.approx(1.5, rel=0.1) and floor == pytest.approx(4.0, rel=0.15)
    assert _thirds(pairs, floor, scale) == pytest.approx([0.6827] * PARTS, abs=0.02)
    # A sigma that is right as it is stays as it is.
    floor, scale = fit_sigma(_pairs(6000, 1.0, 0.0, seed=1))
    assert scale == pytest.approx(1.0, rel=0.06) and floor < 0.3


def test_one_scale_alone_would_miss_the_ends_that_the_pair_holds():
    pairs = _pairs(6000, 1.0, 3.0, seed=2)
    # The one scale holding 68 % over all: the smallest sigmas (where the floor dominates) are
    # under-covered and the largest over-covered.
    one = float(np.quantile(zs(pairs), 0.6827))
    low, *_, high = _thirds(pairs, 0.0, one)
    assert low < 0.55 and high > 0.8
    assert max(abs(c - 0.6827) for c in _thirds(pairs, *fit_sigma(pairs))) < 0.02


def test_without_steep_crops_the_threshold_keeps_flagging_the_same_raw_sigma():
    # A floor and a scale before, another pair after: the raw pitch sigma that sat on the
    # threshold before sits on the new one (a ratio of scales would ignore the floors).
    before, after = (5.0, 1.0), (0.0, 1.2)
    raw = 9.0
    threshold = float(np.hypot(before[1] * raw, before[0]))
    new = _same_raw_threshold(threshold, before, after)
    assert new == pytest.approx(np.hypot(after[1] * raw, after[0]), rel=1e-9)
    assert abs(new - threshold * after[1] / before[1]) > 1.0


def test_fit_uncertainty_writes_a_checkpoint_the_calibrator_reads(folder, tmp_path, capsys):
    from photocal import Calibrator
    from photocal.runtime import read_checkpoint_info

    out = tmp_path / "calibrated.safetensors"
    assert main(["model", "fit-uncertainty", "--fit", str(folder), "-o", str(out), "-q"]) == 0
    said = capsys.readouterr()
    fitted = json.loads(said.out)
    info = read_checkpoint_info(out)
    assert info["uncertainty_scale"] == fitted["uncertainty_scale"]
    assert info["uncertainty_floor_deg"] == fitted["uncertainty_floor_deg"]
    assert sum(fitted["n_fit"].values()) + fitted["n_network"] == 6  # every image counted
    # Six images fit nothing: the checkpoint's own values for the network are kept, and the
    # output says so.
    shipped = Calibrator.load(backend="torch")
    assert fitted["uncertainty_scale"]["network"] == pytest.approx(shipped.std_scale["network"])
    assert "calibration not fitted" in said.err
    assert info["low_confidence_pitch_std_deg"] == pytest.approx(
        shipped.info["low_confidence_pitch_std_deg"]
    )  # the same pitch scale: the same threshold
    calib = Calibrator.load(out)
    assert calib.std_scale == fitted["uncertainty_scale"]
    assert main(["model", "info", str(out)]) == 0
    assert (
        json.loads(capsys.readouterr().out)["uncertainty_floor_deg"]
        == info["uncertainty_floor_deg"]
    )
    assert main(["model", "fit-uncertainty", "--fit", str(tmp_path), "-o", str(out)]) == 1
    assert "labels.json" in capsys.readouterr().err
    assert main(["model", "fit-uncertainty", "--fit", str(folder), "-o", "x.onnx"]) == 2
    assert "must be a .safetensors file" in capsys.readouterr().err


def test_fit_uncertainty_calibrates_an_onnx_export_in_place_of_its_metadata(
    folder, tmp_path, capsys
):
    import onnx

    from photocal import Calibrator
    from photocal.calibrator import default_model_path

    src = default_model_path("onnx")
    out = tmp_path / "calibrated.onnx"
    args = ["model", "fit-uncertainty", "--model", str(src), "--fit", str(folder), "-q"]
    assert main([*args, "-o", str(out)]) == 0
    fitted = json.loads(capsys.readouterr().out)
    calib = Calibrator.load(out)
    assert calib.std_scale == fitted["uncertainty_scale"]
    assert calib.std_floor == fitted["uncertainty_floor_deg"]
    # The graph and its int8 weights are the shipped export's, byte for byte.
    assert onnx.load(str(out)).graph == onnx.load(str(src)).graph
    assert main([*args, "-o", str(tmp_path / "x.safetensors")]) == 2
    assert "must be a .onnx file" in capsys.readouterr().err
