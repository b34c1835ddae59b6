"""The perceptual measure of calibration errors (the paper's section 5.3).

How likely is a person to notice that an object was inserted with the estimated camera rather
than the true one? A k-nearest-neighbour regression (k = 15) over the 6-D space of the true values
and the errors of pitch, roll and vFoV, Euclidean after scaling 1:0.2 (pitch, in the paper's image
units), 1:12° (roll) and 1:15° (vFoV), predicts the share of study participants who chose the
ground-truth composite; 50-100 % (confusion to certain detection) maps to a sensitivity of 0-100 %.

Pitch is measured as the horizon in image units (half-heights, docs/CONVENTIONS.md): the value
is the true horizon offset rho, the error the displacement of the horizon the estimated camera
(its pitch and vFoV) puts in the image. Roll and vFoV errors are signed (estimate - truth): the
paper found people tolerate a too-narrow field of view far more than a too-wide one.

The default measure is **not fitted to real study data** — none exist yet. It is fitted to records
reconstructed from the tolerances the paper reports (``reconstructed_records``): pitch errors up
to 0.2 image units unnoticed, roll errors within about ±2.5° unnoticed and 12° or more almost
always seen, with more tolerance when the true roll is large, and vFoV errors from 50° under to
15° over unnoticed. Fit one to real results with :func:`fit_measure` (``photocal study`` writes
them).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from .camera import pitch_to_rho
from .jsonl import read_json

__all__ = [
    "PerceptualMeasure",
    "fit_measure",
    "reconstructed_records",
    "default_measure",
    "load_measure",
    "perceptual_sensitivity",
    "features",
    "add_perceptual",
    "pitch_deg_for_rho_error",
]

K = 15
SCALES = np.array([0.2, 12.0, 15.0, 0.2, 12.0, 15.0])  # pitch (image units), roll, vfov (deg)
FEATURES = ("rho", "roll_deg", "vfov_deg", "rho_error", "roll_error_deg", "vfov_error_deg")
MIRROR = np.array([1.0, -1.0, 1.0, 1.0, -1.0, 1.0])  # the features of the mirror image
MEASURE_FORMAT = "photocal-perceptual-measure/1"


def load_measure(path) -> PerceptualMeasure:
    """A measure written by :meth:`PerceptualMeasure.save` (``photocal study analyse`` writes
    one fitted to a study's votes); ``ValueError`` naming what is wrong with the file."""
    path = Path(path)
    d = read_json(path, "measure file")
    if not isinstance(d, dict) or d.get("format") != MEASURE_FORMAT:
        raise ValueError(f"{path}: not a photocal perceptual measure ({MEASURE_FORMAT})")
    if list(d.get("features", [])) != list(FEATURES) or d.get("scales") != SCALES.tolist():
        raise ValueError(f"{path}: its features or scales are not this photocal's")
    points = np.asarray(d["points"], float)
    share = np.asarray(d["share"], float)
    if points.ndim != 2 or points.shape[1] != 6 or len(share) != len(points):
        raise ValueError(f"{path}: points must be N x 6 with one share each")
    if not (np.isfinite(points).all() and ((share >= 0) & (share <= 1)).all()):
        raise ValueError(f"{path}: points must be finite and shares within [0, 1]")
    return PerceptualMeasure(points, share, int(d.get("k", K)), str(d.get("source", path.name)))


def features(truth: Sequence[float], estimate: Sequence[float]) -> np.ndarray:
    """``(vfov_deg, pitch_deg, roll_deg)`` pairs -> unscaled 6-D features
    ``(rho, roll, vfov, rho error, roll error, vfov error)``; arrays broadcast."""
    tv, tp, tr = (np.asarray(x, float) for x in truth)
    ev, ep, er = (np.asarray(x, float) for x in estimate)
    rho_t = pitch_to_rho(np.radians(tp), np.radians(tv))
    rho_e = pitch_to_rho(np.radians(ep), np.radians(ev))
    return np.stack(np.broadcast_arrays(rho_t, tr, tv, rho_e - rho_t, er - tr, ev - tv), -1)


@dataclass
class PerceptualMeasure:
    """kNN over scaled study records; ``share`` is the share choosing the ground truth."""

    points: np.ndarray  # (N, 6) unscaled features
    share: np.ndarray  # (N,) in [0, 1]
    k: int = K
    source: str = "study"

    def __post_init__(self):
        from scipy.spatial import cKDTree

        if len(self.points) < self.k:
            raise ValueError(
                f"a perceptual measure needs at least {self.k} records, got {len(self.points)}"
            )
        # A composite and its mirror image are judged alike, and a mirror negates the roll and
        # its error: each record stands for its mirror too, so that a roll error of +3 deg and
        # of -3 deg about a level truth score the same (a kNN over a finite set of records is
        # not symmetric by itself).
        both = np.concatenate([self.points, self.points * MIRROR])
        self._shares = np.concatenate([self.share, self.share])
        self._tree = cKDTree(both / SCALES)

    def save(self, path) -> Path:
        """The measure as a JSON file that :func:`load_measure` (and ``photocal perceptual
        --measure``, ``photocal evaluate --measure``) reads: docs/PERCEPTION.md."""
        path = Path(path)
        path.write_text(
            json.dumps(
                {
                    "format": MEASURE_FORMAT,
                    "source": self.source,
                    "k": self.k,
                    "features": list(FEATURES),
                    "scales": SCALES.tolist(),
                    "points": np.round(self.points, 6).tolist(),
                    "share": np.round(self.share, 6).tolist(),
                }
            )
            + "\n"
        )
        return path

    def sensitivity(self, feats: np.ndarray) -> np.ndarray:
        """Percent, 0 (nobody notices) to 100 (everybody does), for ``(..., 6)`` features."""
        f = np.asarray(feats, float)
        _, idx = self._tree.query(f.reshape(-1, 6) / SCALES, k=self.k)
        share = self._shares[idx].mean(-1)
        return (np.clip((share - 0.5) / 0.5, 0.0, 1.0) * 100.0).reshape(f.shape[:-1])


def fit_measure(records: Sequence[dict], k: int = K, source: str = "study") -> PerceptualMeasure:
    """From study records ``{"truth": [vfov, pitch, roll], "estimate": [...], "share": s}``
    (degrees; ``share`` = the share of votes for the ground truth, one record per pair)."""
    if not records:
        raise ValueError("no study records to fit a perceptual measure to")
    t = np.array([r["truth"] for r in records], float)
    e = np.array([r["estimate"] for r in records], float)
    s = np.array([r["share"] for r in records], float)
    pts = features(t.T, e.T)
    return PerceptualMeasure(pts, s, k, source)


def _ramp(x, start, end):
    return np.clip((x - start) / (end - start), 0.0, 1.0)


def _reconstructed_arrays(n: int, seed: int):
    rng = np.random.default_rng(seed)
    tv = rng.uniform(20, 100, n)
    tp = rng.normal(0, 12, n).clip(-40, 40)
    tr = rng.normal(0, 10, n).clip(-40, 40)
    which = rng.integers(0, 3, n)
    multi = rng.random(n) > 0.42
    on = np.stack([(which == i) | (multi & (rng.random(n) < 0.6)) for i in range(3)], -1)
    # Errors: dense near zero and out to the study's ranges (pitch +-30, roll +-20, vfov +-55).
    ev = tv + on[:, 0] * rng.uniform(-55, 55, n)
    ev = np.clip(ev, 5, 150)
    ep = np.clip(tp + on[:, 1] * rng.uniform(-30, 30, n), -85, 85)
    er = tr + on[:, 2] * rng.uniform(-20, 20, n)
    f = features((tv, tp, tr), (ev, ep, er))
    d_pitch = _ramp(np.abs(f[:, 3]), 0.12, 0.45)
    roll_tol = 2.5 + 0.15 * np.abs(tr)
    d_roll = _ramp(np.abs(f[:, 4]), roll_tol, 10.0 + 0.3 * np.abs(tr))
    dv = f[:, 5]
    d_vfov = np.where(dv >= 0, _ramp(dv, 13.0, 30.0), _ramp(-dv, 48.0, 75.0))
    detect = 1 - (1 - d_pitch) * (1 - d_roll) * (1 - d_vfov)
    return np.stack([tv, tp, tr]), np.stack([ev, ep, er]), 0.5 + 0.5 * detect


def reconstructed_records(n: int = 40000, seed: int = 0) -> list[dict]:
    """Study records rebuilt from the tolerances the paper reports (see the module docstring).

    Cameras follow the study's sampling; about 40 % of the pairs distort one parameter, the rest
    several (as in the paper: 4,319 single, 5,947 multiple). Each parameter's detection
    probability is a ramp from its tolerance to certain detection; independent detections
    combine; a record's share choosing the truth is the expected ``0.5 + 0.5 * detection``.
    """
    t, e, share = _reconstructed_arrays(n, seed)
    return [
        {"truth": a.tolist(), "estimate": b.tolist(), "share": float(s)}
        for a, b, s in zip(t.T, e.T, share, strict=True)
    ]


@lru_cache(maxsize=1)
def default_measure() -> PerceptualMeasure:
    """The shipped measure: fitted to :func:`reconstructed_records` (not to real study data)."""
    t, e, share = _reconstructed_arrays(40000, 0)
    return PerceptualMeasure(
        features(t, e), share, source="reconstructed from the paper's reported tolerances"
    )


def perceptual_sensitivity(
    ground_truth: Sequence[float],
    estimate: Sequence[float],
    measure: PerceptualMeasure | None = None,
):
    """Sensitivity in percent for ``(vfov_deg, pitch_deg, roll_deg)`` of the truth and the
    estimate (scalars, or arrays of shape ``(3, ...)``)."""
    for name, cam in (("ground truth", ground_truth), ("estimate", estimate)):
        v = np.asarray(cam[0], float)
        if np.any(~np.isfinite(np.asarray(cam, float))) or np.any((v <= 0) | (v >= 180)):
            raise ValueError(
                f"{name} camera {cam!r} is not a valid (vfov, pitch, roll): the vertical field "
                "of view must lie strictly between 0 and 180 degrees, and every angle be finite"
            )
        if np.any(np.abs(np.asarray(cam[1], float)) >= 90):
            raise ValueError(f"{name} pitch must lie strictly between -90 and 90 degrees")
        if np.any(np.abs(np.asarray(cam[2], float)) >= 90):  # as calibrate's given roll
            raise ValueError(f"{name} roll must lie strictly between -90 and 90 degrees")
    s = (measure or default_measure()).sensitivity(features(ground_truth, estimate))
    return float(s) if np.ndim(s) == 0 else s


def add_perceptual(
    summary: dict,
    records: list[dict],
    predictions: dict[str, list[dict]],
    measure: PerceptualMeasure | None = None,
) -> None:
    """Add each method's perceptual sensitivity (median, mean, share above 50 %) to an
    evaluation summary; a failed estimate counts as 100 % (it is surely noticed)."""
    truth = np.array([[r["vfov_deg"], r["pitch_deg"], r["roll_deg"]] for r in records], float)
    for name, preds in predictions.items():
        est = np.array(
            [[p.get("vfov_deg"), p.get("pitch_deg"), p.get("roll_deg")] for p in preds], dtype=float
        )
        ok = np.all(np.isfinite(est), 1)
        s = np.full(len(truth), 100.0)
        if ok.any():
            s[ok] = (measure or default_measure()).sensitivity(features(truth[ok].T, est[ok].T))
        summary["methods"][name]["perceptual"] = {
            "median": float(np.median(s)),
            "mean": float(np.mean(s)),
            "q75": float(np.quantile(s, 0.75)),
            "share_above_50": float((s > 50).mean() * 100),
            "failures": int((~ok).sum()),
            "values": [round(float(x), 2) for x in s],
        }
    summary["perceptual_measure"] = (measure or default_measure()).source


def pitch_deg_for_rho_error(rho_error: float, vfov_deg: float) -> float:
    """Pitch (degrees, truth at zero pitch) that moves the horizon by ``rho_error`` image units."""
    return -math.degrees(math.atan(rho_error * math.tan(math.radians(vfov_deg) / 2)))
