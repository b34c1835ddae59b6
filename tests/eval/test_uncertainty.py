"""Fitting the sigma calibration, and the command that writes it into a checkpoint."""

import json

import numpy as np
import pytest

from photocal.cli import main
from photocal.eval.uncertainty import KEYS, MIN_FIT, MIN_FIT_FLOOR, fit_floor, fit_scales, zs


def _pairs(n, true_sd, reported_sd, seed=0):
    err = np.random.default_rng(seed).normal(0, true_sd, n)
    return list(zip(err, np.full(n, reported_sd)))


def test_a_scale_makes_one_sigma_hold_68_percent():
    pairs = {k: _pairs(4000, 2.0, 1.0, i) for i, k in enumerate(KEYS)}
    scales = fit_scales(pairs)
    for k in KEYS:
        assert scales[k] == pytest.approx(2.0, rel=0.06)  # twice overconfident
        assert (zs(pairs[k]) / scales[k] <= 1).mean() == pytest.approx(0.683, abs=0.01)
    assert fit_scales({k: _pairs(MIN_FIT - 1, 2.0, 1.0) for k in KEYS}) == dict.fromkeys(KEYS, 1.0)


def test_a_floor_covers_what_the_sigma_misses():
    pairs = _pairs(4000, 3.0, 0.5)  # a tiny posterior sigma, errors of 3 degrees
    floor = fit_floor(pairs)
    assert floor == pytest.approx(np.sqrt(3.0**2 - 0.5**2), rel=0.08)
    assert (zs(pairs, floor) <= 1).mean() == pytest.approx(0.683, abs=0.01)
    assert fit_floor(_pairs(4000, 0.5, 1.0)) == 0.0  # already covered
    assert fit_floor(_pairs(MIN_FIT_FLOOR - 1, 3.0, 0.5)) == 0.0  # too few to fit


def test_fit_uncertainty_writes_a_checkpoint_the_calibrator_reads(folder, tmp_path, capsys):
    from photocal import Calibrator
    from photocal.runtime import read_checkpoint_info

    out = tmp_path / "calibrated.safetensors"
    assert main(["model", "fit-uncertainty", "--fit", str(folder), "-o", str(out), "-q"]) == 0
    fitted = json.loads(capsys.readouterr().out)
    info = read_checkpoint_info(out)
    assert info["uncertainty_scale"] == fitted["uncertainty_scale"]
    assert info["uncertainty_floor_deg"] == fitted["uncertainty_floor_deg"]
    assert sum(fitted["n_fit"].values()) + fitted["n_network"] == 6  # every image counted
    calib = Calibrator.load(out)
    assert calib.std_scale == fitted["uncertainty_scale"]
    assert main(["model", "info", str(out)]) == 0
    assert (
        json.loads(capsys.readouterr().out)["uncertainty_floor_deg"]
        == info["uncertainty_floor_deg"]
    )
    assert main(["model", "fit-uncertainty", "--fit", str(tmp_path), "-o", str(out)]) == 1
    assert "labels.json" in capsys.readouterr().err
