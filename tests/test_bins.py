import math

import numpy as np
import pytest

from photocal.bins import NUM_BINS, Bins, default_bins


@pytest.fixture(scope="module")
def bins():
    return default_bins()


def test_ranges_and_counts(bins):
    assert bins["psi"].range == pytest.approx((-math.pi / 2, math.pi / 2))
    assert bins["rho"].range == pytest.approx((-1.6, 1.6))
    assert bins["vfov"].range == pytest.approx((0.2, 1.8))
    for b in bins.values():
        assert b.n == NUM_BINS
        assert np.all(np.diff(b.edges) > 0)


def test_inverse_normal_widths(bins):
    for name, sigma in (("psi", 0.5), ("rho", 1.0)):
        w = np.diff(bins[name].edges)
        assert w[NUM_BINS // 2] < w[0] / 3  # finer near zero
        assert np.allclose(w, w[::-1], rtol=1e-6)  # symmetric
        # Equal normal mass per bin: width * pdf(center) nearly constant.
        c = bins[name].centers
        mass = w * np.exp(-0.5 * (c / sigma) ** 2)
        assert mass.std() / mass.mean() < 0.02
    assert np.allclose(np.diff(bins["vfov"].edges), 1.6 / NUM_BINS)


@pytest.mark.parametrize("name", ["psi", "rho", "vfov"])
def test_encode_decode_round_trip(bins, name):
    b: Bins = bins[name]
    lo, hi = b.centers[0], b.centers[-1]
    values = np.linspace(lo, hi, 1001)
    target = b.encode(values)
    assert np.allclose(target.sum(-1), 1.0)
    assert np.allclose(b.expectation(target), values, atol=1e-9)
    assert np.all(np.abs(b.argmax(target) - values) <= np.diff(b.edges).max())
    smooth = b.encode(values[100:-100], smoothing=1.5)
    assert np.allclose(smooth.sum(-1), 1.0)
    mid = np.diff(b.edges).max() * 0.5
    assert np.all(np.abs(b.expectation(smooth) - values[100:-100]) < mid + 1e-9)


def test_values_outside_range_clip_and_flag(bins):
    b = bins["rho"]
    assert b.expectation(b.encode([5.0]))[0] == pytest.approx(b.centers[-1])
    assert list(b.saturated([-5.0, 0.0, 5.0])) == [True, False, True]


def test_spread_of_known_distributions(bins):
    b = bins["vfov"]
    p = np.zeros((2, NUM_BINS))
    p[0, 100] = 1.0  # a delta: no spread
    p[1, [50, 150]] = 0.5  # two equal spikes: std = half their distance
    assert b.std(p)[0] == pytest.approx(0.0, abs=1e-9)
    assert b.std(p)[1] == pytest.approx((b.centers[150] - b.centers[50]) / 2, rel=1e-9)
    assert b.expectation(p)[1] == pytest.approx((b.centers[150] + b.centers[50]) / 2)
    assert b.quantile(p[0], 0.5) == pytest.approx(b.centers[100], abs=1e-9)
