import math

import numpy as np
import pytest

from photocal.camera import pitch_to_rho
from photocal.sampling import sample_cameras, vfov_to_focal_mm

N = 100_000


@pytest.fixture(scope="module")
def draws():
    return sample_cameras(N, np.random.default_rng(1))


def _norm_ppf(q):
    from scipy.stats import norm

    return norm.ppf(q)


def test_focal_length_lognormal(draws):
    from scipy.stats import lognorm

    f = vfov_to_focal_mm(draws["vfov"])
    assert np.allclose(f, draws["focal_mm"])
    qs = [0.05, 0.25, 0.5, 0.75, 0.95]
    want = lognorm(s=0.8, loc=14, scale=17).ppf(qs)
    got = np.quantile(f, qs)
    assert np.allclose(got, want, rtol=0.03), (got, want)
    assert f.min() > 14.0


def test_horizon_normal_half_heights(draws):
    rho = pitch_to_rho(draws["pitch"], draws["vfov"])
    assert np.allclose(rho, draws["rho"], atol=1e-9)
    assert abs(rho.mean() - 0.046) < 0.01
    assert abs(rho.std() - 0.6) < 0.01
    qs = np.array([0.1, 0.5, 0.9])
    assert np.allclose(np.quantile(rho, qs), 0.046 + 0.6 * _norm_ppf(qs), atol=0.015)


def test_roll_cauchy_mixture(draws):
    roll = draws["roll"]
    # Mixture CDF: P(|roll| < x) = sum_i p_i * (2 / pi) * atan(x / gamma_i).
    p = np.array([0.33, 0.66]) / 0.99
    for x in (0.001, 0.01, 0.1, 0.5):
        want = sum(pi * 2 / math.pi * math.atan(x / g) for pi, g in zip(p, (0.001, 0.1)))
        assert abs(np.mean(np.abs(roll) < x) - want) < 0.01, x
    assert abs(np.median(roll)) < 0.002


def test_aspect_ratios_and_portrait(draws):
    a = draws["aspect"]
    portrait = draws["portrait"]
    assert abs(portrait.mean() - 0.2) < 0.01
    assert np.all(a[portrait] <= 1) and np.all(a[~portrait] >= 1)
    land = np.where(portrait, 1 / a, a)
    for value, prob in zip((1.0, 5 / 4, 4 / 3, 3 / 2, 16 / 9), (0.1, 0.1, 0.6, 0.1, 0.1)):
        assert abs(np.mean(np.isclose(land, value)) - prob) < 0.01


def test_reproducible_from_seed():
    a = sample_cameras(10, np.random.default_rng(5))
    b = sample_cameras(10, np.random.default_rng(5))
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_extreme_pitch_share_puts_horizons_outside():
    from photocal.sampling import SamplerConfig

    d = sample_cameras(20000, np.random.default_rng(3), SamplerConfig(extreme_pitch_prob=0.1))
    steep = np.abs(np.degrees(d["pitch"])) > 35
    assert 0.08 < steep.mean() < 0.13
    assert np.all(np.abs(d["rho"][steep]) > 0.3)
    np.testing.assert_allclose(d["rho"], pitch_to_rho(d["pitch"], d["vfov"]), atol=1e-9)
