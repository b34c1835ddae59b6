import math

import numpy as np
import pytest

from photocal.bins import default_bins
from photocal.camera import rho_to_pitch
from photocal.decode import decode_distributions


def test_decoding_known_distributions():
    bins = default_bins()
    truth = {
        "psi": np.array([0.1, -0.5]),
        "rho": np.array([0.3, -1.0]),
        "vfov": np.array([1.0, 0.6]),
    }
    probs = {k: bins[k].encode(v) for k, v in truth.items()}
    d = decode_distributions(probs, bins)
    # roll is the median of the piecewise-uniform density over the bins: within 0.06 deg
    assert np.allclose(d["roll"], truth["psi"], atol=1e-3)
    assert np.allclose(d["vfov"], truth["vfov"])
    assert np.allclose(d["pitch"], rho_to_pitch(truth["rho"], truth["vfov"]))
    assert np.all(d["roll_std"] < 0.01) and np.all(d["pitch_std"] < math.radians(1))
    assert not d["rho_saturated"].any()


def test_wide_distributions_give_wide_spreads_and_saturation_is_flagged():
    bins = default_bins()
    n = bins["vfov"].n
    flat = np.full((1, n), 1.0 / n)
    probs = {"psi": flat, "rho": flat, "vfov": flat}
    d = decode_distributions(probs, bins)
    assert d["vfov_std"][0] == pytest.approx(1.6 / math.sqrt(12), rel=0.02)
    assert d["pitch_std"][0] > math.radians(10)
    edge = np.zeros((1, n))
    edge[0, -1] = 1.0
    d = decode_distributions({"psi": flat, "rho": edge, "vfov": flat}, bins)
    assert d["rho_saturated"][0]


def test_roll_is_the_median_so_a_far_tail_does_not_pull_it():
    bins = default_bins()
    psi = 0.8 * bins["psi"].encode([math.radians(2.0)]) + 0.2 * bins["psi"].encode(
        [math.radians(60.0)]
    )
    probs = {"psi": psi, "rho": bins["rho"].encode([0.0]), "vfov": bins["vfov"].encode([1.0])}
    d = decode_distributions(probs, bins)
    assert abs(math.degrees(d["roll"][0]) - 2.0) < 0.5
    assert math.degrees(bins["psi"].expectation(psi)[0]) > 13  # what the mean would have said
