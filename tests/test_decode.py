import math

import numpy as np
import pytest

from photocal.bins import default_bins
from photocal.camera import rho_to_pitch
from photocal.decode import decode_distributions


def test_decoding_known_distributions():
    bins = default_bins()
    truth = {"psi": np.array([0.1, -0.5]), "rho": np.array([0.3, -1.0]),
             "vfov": np.array([1.0, 0.6])}
    probs = {k: bins[k].encode(v) for k, v in truth.items()}
    d = decode_distributions(probs, bins)
    assert np.allclose(d["roll"], truth["psi"])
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
