import math

import numpy as np
import pytest

from photocal.camera import pitch_to_rho
from photocal.data.sampling import sample_cameras, vfov_to_focal_mm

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
    from photocal.data.sampling import SamplerConfig

    d = sample_cameras(20000, np.random.default_rng(3), SamplerConfig(extreme_pitch_prob=0.1))
    steep = np.abs(np.degrees(d["pitch"])) > 35
    assert 0.08 < steep.mean() < 0.13
    assert np.all(np.abs(d["rho"][steep]) > 0.3)
    np.testing.assert_allclose(d["rho"], pitch_to_rho(d["pitch"], d["vfov"]), atol=1e-9)


def test_camera_presets_for_todays_photos():
    from dataclasses import replace

    from photocal.data.sampling import CAMERAS, SamplerConfig, camera_preset

    # Table 1 stays exactly the paper's: the preset draws what the default config draws.
    a = sample_cameras(1000, np.random.default_rng(7), CAMERAS["table1"])
    b = sample_cameras(1000, np.random.default_rng(7), SamplerConfig())
    assert all(np.array_equal(a[k], b[k]) for k in a)
    wide = sample_cameras(N, np.random.default_rng(8), CAMERAS["wide"])
    v = np.degrees(wide["vfov"])
    assert v.min() >= 20 and v.max() <= 100
    assert np.histogram(v, bins=4, range=(20, 100))[0].min() > 0.23 * N  # uniform
    assert np.abs(np.degrees(wide["pitch"])).max() <= 45 + 1e-9
    assert np.quantile(np.abs(np.degrees(wide["roll"])), 0.9) > 35  # beyond Table 1's tails
    assert 0.3 < wide["portrait"].mean() < 0.4
    np.testing.assert_allclose(wide["rho"], pitch_to_rho(wide["pitch"], wide["vfov"]), atol=1e-9)
    np.testing.assert_allclose(wide["vfov"], 2 * np.arctan(12 / wide["focal_mm"]), atol=1e-9)
    mix = sample_cameras(N, np.random.default_rng(9), CAMERAS["mix"])
    # half of 30/80 of the wide part, and the few percent Table 1 has there
    assert 0.17 < (np.degrees(mix["vfov"]) > 70).mean() < 0.23
    # A wide field of view with Table 1's horizon (the wide validation crops).
    flat = sample_cameras(N, np.random.default_rng(10), replace(CAMERAS["wide"], wide_angles=False))
    assert np.quantile(np.abs(np.degrees(flat["roll"])), 0.5) < 5
    level = sample_cameras(N, np.random.default_rng(11), CAMERAS["mix-level"])
    assert 0.17 < (np.degrees(level["vfov"]) > 70).mean() < 0.23
    assert np.quantile(np.abs(np.degrees(level["roll"])), 0.5) < 5  # Table 1's roll
    assert camera_preset("mix", extreme_pitch_prob=0.1).extreme_pitch_prob == 0.1
    with pytest.raises(ValueError, match="unknown camera distribution 'fisheye'"):
        camera_preset("fisheye")
