"""Fitting the sigma calibration, and the command that writes it into a checkpoint."""

import json

import numpy as np
import pytest

from photocal.cli import main
from photocal.eval.uncertainty import (
    KEYS,
    MIN_FIT,
    MIN_FIT_FLOOR,
    REFINED,
    fit_floor,
    fit_network_scales,
    fit_scales,
    zs,
)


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


def _folder(network, fused=()):
    out = {s: dict.fromkeys(KEYS, []) for s in REFINED}
    out["network"] = dict.fromkeys(KEYS, network)
    out[REFINED[0]] = dict.fromkeys(KEYS, list(fused))
    return out


def test_the_network_scale_holds_the_worst_folder_on_the_photos_it_answers():
    one = fit_network_scales([_folder(_pairs(4000, 2.0, 1.0))])
    assert one == pytest.approx(dict.fromkeys(KEYS, 2.0), rel=0.06)
    # Two kinds of camera, the network twice and three times overconfident: neither folder's
    # coverage can be 68 %; the scale puts both equally far from it, between the two.
    kinds = ((3000, 2.0, 0), (1000, 3.0, 1))
    two = fit_network_scales([_folder(_pairs(n, sd, 1.0, i)) for n, sd, i in kinds])
    for k in KEYS:
        low, high = ((zs(_pairs(n, sd, 1.0, i)) <= two[k]).mean() for n, sd, i in kinds)
        assert 2.0 < two[k] < 3.0 and low - 0.6827 == pytest.approx(0.6827 - high, abs=0.01)
    # The photos the lines answer have sigmas of their own (their floors): they do not count.
    fused = [(5.0, 1.0)] * 1000
    assert fit_network_scales([_folder(_pairs(4000, 2.0, 1.0), fused)]) == one
    assert fit_network_scales([_folder(_pairs(MIN_FIT - 1, 2.0, 1.0))]) is None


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
    said = capsys.readouterr()
    fitted = json.loads(said.out)
    info = read_checkpoint_info(out)
    assert info["uncertainty_scale"] == fitted["uncertainty_scale"]
    assert info["uncertainty_floor_deg"] == fitted["uncertainty_floor_deg"]
    assert sum(fitted["n_fit"].values()) + fitted["n_network"] == 6  # every image counted
    # Six images fit no scale: the checkpoint's own are kept, and the output says so.
    shipped = Calibrator.load(backend="torch")
    assert fitted["uncertainty_scale"]["network"] == pytest.approx(shipped.std_scale["network"])
    assert "scales not fitted" in said.err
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
    assert "a .safetensors checkpoint is needed" in capsys.readouterr().err
