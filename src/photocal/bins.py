"""Discretisation of the three network outputs into 256 bins each (paper, section 3.2).

- slope psi (the horizon's angle, = roll) on [-pi/2, pi/2], bin widths following an inverse normal
  distribution with sigma 0.5 (finer bins near 0);
- offset rho (half-heights) on [-1.6, 1.6], inverse normal with sigma 1;
- vertical field of view on [0.2, 1.8] rad, uniform.

"Inverse normal" edges: the edges are normal quantiles at evenly spaced probabilities between the
normal CDF at the range's ends, so each bin holds the same normal probability mass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Bins", "default_bins", "normal_edges", "uniform_edges", "NUM_BINS"]

NUM_BINS = 256


def _norm_cdf(x, sigma):
    from math import erf

    return np.vectorize(lambda t: 0.5 * (1.0 + erf(t / (sigma * math.sqrt(2.0)))))(x)


def _norm_ppf(p, sigma):
    # Inverse normal CDF via bisection-free Newton on erf (numpy only, no scipy at inference).
    p = np.asarray(p, dtype=float)
    x = np.zeros_like(p)
    for _ in range(100):
        cdf = _norm_cdf(x, sigma)
        pdf = np.exp(-0.5 * (x / sigma) ** 2) / (sigma * math.sqrt(2.0 * math.pi))
        step = (cdf - p) / np.maximum(pdf, 1e-300)
        x = x - np.clip(step, -sigma, sigma)
        if np.max(np.abs(step)) < 1e-13:
            break
    return x


def normal_edges(lo: float, hi: float, sigma: float, n: int = NUM_BINS) -> np.ndarray:
    """``n + 1`` edges on ``[lo, hi]`` holding equal N(0, sigma) mass per bin."""
    p = np.linspace(_norm_cdf(lo, sigma), _norm_cdf(hi, sigma), n + 1)
    edges = _norm_ppf(p, sigma)
    edges[0], edges[-1] = lo, hi
    return edges


def uniform_edges(lo: float, hi: float, n: int = NUM_BINS) -> np.ndarray:
    return np.linspace(lo, hi, n + 1)


@dataclass(frozen=True)
class Bins:
    """Bin edges of one head with encoding and decoding of values."""

    edges: np.ndarray  # (n + 1,)

    @property
    def centers(self) -> np.ndarray:
        return 0.5 * (self.edges[1:] + self.edges[:-1])

    @property
    def n(self) -> int:
        return len(self.edges) - 1

    @property
    def range(self) -> tuple[float, float]:
        return float(self.edges[0]), float(self.edges[-1])

    def index(self, values) -> np.ndarray:
        """Index of the bin that holds each value (values outside the range clip)."""
        v = np.asarray(values, dtype=float)
        return np.clip(np.searchsorted(self.edges, v, side="right") - 1, 0, self.n - 1)

    def saturated(self, values) -> np.ndarray:
        """True where a value lies beyond the first or last bin centre (it cannot be decoded)."""
        c = self.centers
        v = np.asarray(values, dtype=float)
        return (v < c[0]) | (v > c[-1])

    def encode(self, values, smoothing: float = 0.0) -> np.ndarray:
        """Target distributions ``(*, n)`` for values ``(*)``.

        The value is split between the two nearest bin centres so that the expectation of the
        target equals the value (values beyond the outer centres clip to them). ``smoothing`` > 0
        convolves the target with a Gaussian of that many bins (label smoothing).
        """
        v = np.asarray(values, dtype=float)
        c = self.centers
        vc = np.clip(v, c[0], c[-1])
        hi = np.clip(np.searchsorted(c, vc, side="right"), 1, self.n - 1)
        lo = hi - 1
        w_hi = (vc - c[lo]) / (c[hi] - c[lo])
        out = np.zeros(v.shape + (self.n,))
        np.put_along_axis(out, lo[..., None], (1.0 - w_hi)[..., None], -1)
        np.put_along_axis(out, hi[..., None], w_hi[..., None], -1)
        if smoothing > 0:
            radius = int(math.ceil(3 * smoothing))
            k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / smoothing) ** 2)
            k /= k.sum()
            flat = out.reshape(-1, self.n)
            flat = np.stack([np.convolve(row, k, mode="same") for row in flat])
            out = (flat / flat.sum(-1, keepdims=True)).reshape(out.shape)
        return out

    def expectation(self, probs) -> np.ndarray:
        return np.asarray(probs, float) @ self.centers

    def argmax(self, probs) -> np.ndarray:
        return self.centers[np.argmax(np.asarray(probs), axis=-1)]

    def std(self, probs) -> np.ndarray:
        """Standard deviation of the distribution around its expectation."""
        p = np.asarray(probs, dtype=float)
        mean = p @ self.centers
        var = p @ (self.centers**2) - mean**2
        return np.sqrt(np.maximum(var, 0.0))

    def quantile(self, probs, q: float) -> np.ndarray:
        """Quantile of the piecewise-uniform density over the bins."""
        p = np.asarray(probs, dtype=float)
        cdf = np.concatenate([np.zeros(p.shape[:-1] + (1,)), np.cumsum(p, -1)], -1)
        cdf /= cdf[..., -1:]
        flat = cdf.reshape(-1, cdf.shape[-1])
        return np.array([np.interp(q, row, self.edges) for row in flat]).reshape(p.shape[:-1])


def default_bins() -> dict[str, Bins]:
    """The paper's three heads: ``psi``, ``rho`` and ``vfov``."""
    return {
        "psi": Bins(normal_edges(-math.pi / 2, math.pi / 2, 0.5)),
        "rho": Bins(normal_edges(-1.6, 1.6, 1.0)),
        "vfov": Bins(uniform_edges(0.2, 1.8)),
    }
