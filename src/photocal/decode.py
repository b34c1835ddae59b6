"""From the three predicted distributions to camera parameters with uncertainty.

roll = psi; vfov from its head; pitch = atan(-rho * tan(vfov / 2)) from rho and vfov. The point
estimates of rho and vfov are their distributions' expectations; the spread is the standard
deviation, and for pitch the spread of the pitch implied by the rho and vfov distributions (Monte
Carlo over both).

The point estimate of roll is its distribution's median (the estimate of least expected
absolute error): the slope distributions carry part of their mass far from the peak, which pulls
the expectation off it. For rho and vFoV the median did not help, so they keep the expectation
(the measurements: docs/BENCHMARKS.md, "Decoding").
"""

from __future__ import annotations

import numpy as np

from .bins import Bins
from .camera import rho_to_pitch

__all__ = ["decode_distributions"]


def decode_distributions(
    probs: dict[str, np.ndarray], bins: dict[str, Bins], samples: int = 256, seed: int = 0
) -> dict[str, np.ndarray]:
    """``probs[head]`` ``(B, n)`` -> arrays ``(B,)``: ``roll``, ``pitch``, ``vfov``, ``rho``,
    their ``*_std``, and ``rho_saturated`` (most mass in an outermost rho bin)."""
    psi, rho, vfov = (np.asarray(probs[k], dtype=np.float64) for k in ("psi", "rho", "vfov"))
    out = {
        "roll": bins["psi"].quantile(psi, 0.5),
        "roll_std": bins["psi"].std(psi),
        "rho": bins["rho"].expectation(rho),
        "rho_std": bins["rho"].std(rho),
        "vfov": bins["vfov"].expectation(vfov),
        "vfov_std": bins["vfov"].std(vfov),
    }
    out["pitch"] = rho_to_pitch(out["rho"], out["vfov"])
    # Pitch spread: sample rho and vfov bin centres from their distributions.
    rng = np.random.default_rng(seed)
    u_r = rng.random((samples,))
    u_v = rng.random((samples,))
    c_r, c_v = np.cumsum(rho, -1), np.cumsum(vfov, -1)
    c_r /= c_r[:, -1:]
    c_v /= c_v[:, -1:]
    idx_r = np.stack([np.searchsorted(row, u_r) for row in c_r]).clip(0, rho.shape[1] - 1)
    idx_v = np.stack([np.searchsorted(row, u_v) for row in c_v]).clip(0, vfov.shape[1] - 1)
    pitches = rho_to_pitch(bins["rho"].centers[idx_r], bins["vfov"].centers[idx_v])
    out["pitch_std"] = pitches.std(-1)
    # Training labels beyond +-1.6 half-heights are clipped into the outermost bins: a
    # prediction that puts most of its mass there says "beyond the range", not a value.
    out["rho_saturated"] = np.maximum(rho[:, 0], rho[:, -1]) > 0.5
    return out
