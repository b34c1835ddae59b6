"""Calibrating the reported uncertainties: +-1 sigma should hold the truth for 68 % of images.

Fitted on labelled validation folders, from one pass of the default pipeline: one floor per
parameter, added in quadrature to the line fusion's posterior sigma, per model of the lines
(``photocal.refine.MODELS``), fitted on the images each model answers; and one scale per
parameter (roll, pitch, vFoV) for the network's sigma, fitted on the images whose answer stays
the network's — photos without usable lines, harder than the average photo, so that a scale
fitted on every image is overconfident there. With several folders (Table 1's cameras and
wide ones) the scale is the one that holds the worst folder's +-1 sigma on those images
closest to 68 %: pooling would let the larger kind of camera decide.
With steep validation crops (pitch 45-75 degrees, ``photocal.eval.steep``) also the "low
confidence in pitch" threshold. ``photocal model fit-uncertainty`` writes them into a
checkpoint, where the calibrator reads them (the fusion's prior is the network's raw
distributions: the scale changes what is reported, not the fused camera).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..data.labels import load_labels
from ..imageio import read_rgb
from ..refine import MODELS
from .steep import STEEP_CROPS, steep_crops

__all__ = [
    "KEYS",
    "REFINED",
    "collect",
    "zs",
    "fit_floor",
    "fit_scales",
    "fit_network_scales",
    "fit_low_confidence",
    "coverage",
    "fit_uncertainty",
]

KEYS = ("roll", "pitch", "vfov")
MIN_FIT = 200  # images below which a scale would be noise: the sigmas stay as they are
MIN_FIT_FLOOR = 50  # one additive floor is steadier than a scale on few images
# The fusion's models of the lines (the network alone is the "network" source).
REFINED = tuple(m for m in MODELS if m != "network")
# Share of steep validation crops the low-confidence threshold flags (docs/BENCHMARKS.md).
STEEP_FLAGGED = 0.8


def collect(calib, folders, refine: bool = True, progress: bool = True) -> dict:
    """(error, sigma) pairs in degrees, ``{source: {parameter: [...]}}``, over one labelled
    folder or several; the source is the model of the lines that changed the answer, or
    "network"."""
    folders = [Path(folders)] if isinstance(folders, (str, Path)) else [Path(f) for f in folders]
    out = {s: {k: [] for k in KEYS} for s in ("network", *REFINED)}
    for folder in folders:
        bar = tqdm(load_labels(folder), desc=folder.name, unit="img", disable=not progress)
        for lab in bar:
            est = calib.calibrate(read_rgb(folder / lab["file"]), refine=refine)
            if est.pitch is None:
                continue
            src = est.refined_by or "network"
            for k in KEYS:
                sd = getattr(est, f"{k}_std")
                err = math.degrees(getattr(est, k)) - lab[f"{k}_deg"]
                if sd and sd > 0:
                    out[src][k].append((err, math.degrees(sd)))
    return out


def zs(pairs, floor: float = 0.0) -> np.ndarray:
    """|error| / sigma, the sigma widened by a floor (degrees) in quadrature."""
    a = np.asarray(pairs, float).reshape(-1, 2)
    return np.abs(a[:, 0]) / np.hypot(a[:, 1], floor)


def fit_floor(pairs) -> float:
    """The floor (degrees) that makes +-1 sigma cover 68.3 % of ``pairs`` (0 if already)."""
    if len(pairs) < MIN_FIT_FLOOR or (zs(pairs) <= 1).mean() >= 0.6827:
        return 0.0
    lo, hi = 0.0, 30.0
    for _ in range(40):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if (zs(pairs, mid) <= 1).mean() < 0.6827 else (lo, mid)
    return hi


def fit_scales(pairs: dict) -> dict:
    """One factor per parameter making +-1 sigma hold 68.3 % of ``pairs[parameter]``."""
    return {
        k: float(np.quantile(zs(pairs[k]), 0.6827)) if len(pairs[k]) >= MIN_FIT else 1.0
        for k in KEYS
    }


def fit_network_scales(per_folder: list[dict]) -> dict | None:
    """The network's sigma scale per parameter from the pipeline's ``(error, sigma)`` pairs of
    each folder (``collect``, raw sigmas), on the images the network answers: the one whose
    worst folder's +-1 sigma coverage there is closest to 68.3 % (ties: the closest on
    average). None where fewer than ``MIN_FIT`` images are the network's."""
    if sum(len(f["network"]["roll"]) for f in per_folder) < MIN_FIT:
        return None
    grid = np.geomspace(0.05, 20.0, 4001)
    out = {}
    for k in KEYS:
        dev = [
            np.abs(np.sort(z).searchsorted(grid, side="right") / len(z) - 0.6827)
            for z in (zs(f["network"][k]) for f in per_folder)
            if len(z)
        ]
        dev = np.array(dev)
        out[k] = float(grid[np.argmin(dev.max(0) + 1e-3 * dev.mean(0))]) if len(dev) else 1.0
    return out


def fit_low_confidence(calib, panoramas: list[Path], progress: bool = True) -> tuple[float, int]:
    """The pitch sigma (degrees, calibrated) that ``STEEP_FLAGGED`` of the steep crops of
    ``panoramas`` exceed (a horizon placed outside the image counts as exceeding any), and the
    number of crops."""
    sigmas = []
    for pano in panoramas:
        crops = steep_crops(pano)
        bar = tqdm(crops, desc=f"steep {Path(pano).stem}", unit="img", total=STEEP_CROPS,
                   disable=not progress)  # fmt: skip
        for img in bar:
            est = calib.calibrate(img, refine=False)
            sigmas.append(math.inf if est.pitch is None else math.degrees(est.pitch_std))
    return float(np.quantile(sigmas, 1 - STEEP_FLAGGED)), len(sigmas)


def coverage(z, scale=1.0) -> float:
    """Percent of ``|z| / scale`` within 1."""
    z = np.abs(np.asarray(z)) / scale
    return float((z <= 1.0).mean() * 100) if len(z) else float("nan")


def fit_uncertainty(calib, folder, steep: list[Path] = (), progress: bool = True) -> dict:
    """Fit the floors, the network's scales and (with ``steep`` panoramas) the low-confidence
    threshold on a labelled validation folder, or several (Table 1's cameras and wide ones);
    returns the checkpoint metadata the calibrator reads (``uncertainty_scale``,
    ``uncertainty_floor_deg``, ``low_confidence_pitch_std_deg``), ``n_fit`` (images per model
    of the lines) and ``warnings`` (what could not be fitted, and what was kept instead).
    ``calib`` ends up calibrated with them."""
    folders = [folder] if isinstance(folder, (str, Path)) else list(folder)
    before = dict(calib.std_scale.get("network", {}))
    calib.std_scale, calib.std_floor = {}, {}
    per_folder = [collect(calib, f, progress=progress) for f in folders]
    second = {s: {k: sum((f[s][k] for f in per_folder), []) for k in KEYS} for s in per_folder[0]}
    warnings = []
    # The lines' posterior sigma misses systematic errors (lens, imperfect lines, a focal
    # length only the prior knows): a floor added in quadrature, not a scale, which would blow
    # up the tiny sigmas of line-rich images; one per model of the lines. A model with fewer
    # than MIN_FIT_FLOOR images takes the floors of all fused images pooled (stored as
    # "refined", which the calibrator falls back to).
    pooled = {k: sum((second[s][k] for s in REFINED), []) for k in KEYS}
    if len(pooled["roll"]) < MIN_FIT_FLOOR:
        warnings.append(
            f"only {len(pooled['roll'])} images fused with their lines (fewer than "
            f"{MIN_FIT_FLOOR}): no floors fitted, the fusion's own sigmas stand"
        )
    floors = {"refined": {k: fit_floor(pooled[k]) for k in KEYS}}
    for s in REFINED:
        floors[s] = (
            {k: fit_floor(second[s][k]) for k in KEYS}
            if len(second[s]["roll"]) >= MIN_FIT_FLOOR
            else dict(floors["refined"])
        )
    network = fit_network_scales(per_folder)
    n_all = len(second["network"]["roll"]) + len(pooled["roll"])
    if network is None and n_all >= MIN_FIT:  # few photos without lines: judged on every one
        warnings.append(
            f"only {len(second['network']['roll'])} images answered by the network alone "
            f"(fewer than {MIN_FIT}): its scales fitted on all {n_all}, lines off"
        )
        network = fit_scales(collect(calib, folders, refine=False, progress=progress)["network"])
    elif network is None:
        network = {k: before.get(k, 1.0) for k in KEYS}
        warnings.append(
            f"only {n_all} images (fewer than {MIN_FIT}): the network's scales not fitted, the "
            "checkpoint's own kept (" + ", ".join(f"{k} {v:.3f}" for k, v in network.items()) + ")"
        )
    scales = {"network": network, **{s: {k: 1.0 for k in KEYS} for s in REFINED}}
    calib.std_scale, calib.std_floor = scales, floors
    fitted = {}
    if steep:  # the threshold is on the scaled sigma
        fitted["low_confidence_pitch_std_deg"], fitted["n_steep"] = fit_low_confidence(
            calib, list(steep), progress
        )
    else:  # the same raw sigma as before keeps being flagged
        ratio = network["pitch"] / before.get("pitch", 1.0)
        fitted["low_confidence_pitch_std_deg"] = (
            math.degrees(calib.low_confidence_pitch_std) * ratio
        )
    calib.low_confidence_pitch_std = math.radians(fitted["low_confidence_pitch_std_deg"])
    return {
        "uncertainty_scale": scales,
        "uncertainty_floor_deg": floors,
        **fitted,
        "n_fit": {s: len(second[s]["roll"]) for s in REFINED},
        "n_network": len(second["network"]["roll"]),
        "warnings": warnings,
    }
