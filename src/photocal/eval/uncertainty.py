"""Calibrating the reported uncertainties: +-1 sigma should hold the truth for 68 % of images.

Fitted on labelled validation folders, from one pass of the default pipeline, per source of the
answer (the network alone, or the model of the lines that changed it, ``photocal.refine.MODELS``)
and per parameter (roll, pitch, vFoV), on the images that source answers: a scale on the raw
sigma and a floor added in quadrature, ``hypot(scale * sigma, floor)``. The floor covers what a
sigma cannot know (lens, imperfect lines, a focal length only the prior knows), the scale how far
the sigma's own spread is to be trusted; the two are chosen together so that +-1 sigma holds
68 % in each third of the images sorted by their raw sigma, not only over all of them (a
reliability criterion: one scale or one floor alone over-covers one end and under-covers the
other). With steep validation crops (pitch 45-75 degrees, ``photocal.eval.steep``) also the "low
confidence in pitch" threshold. ``photocal model fit-uncertainty`` writes them into a
checkpoint, where the calibrator reads them (the fusion's prior is the network's raw
distributions: the calibration changes what is reported, not the fused camera).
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
    "fit_sigma",
    "fit_low_confidence",
    "coverage",
    "fit_uncertainty",
]

KEYS = ("roll", "pitch", "vfov")
MIN_FIT = 200  # images the network must answer for its own fit
MIN_FIT_MODEL = 50  # images a model of the lines must answer for its own fit (else pooled)
PARTS = 3  # parts of a source's images, by raw sigma, each fitted to hold 68 %
TARGET = 0.6827
# The fusion's models of the lines (the network alone is the "network" source).
REFINED = tuple(m for m in MODELS if m != "network")
# Share of steep validation crops the low-confidence threshold flags (docs/BENCHMARKS.md).
STEEP_FLAGGED = 0.8
_FLOORS = np.concatenate([[0.0], np.geomspace(0.01, 30.0, 160)])  # degrees
_SCALES = np.geomspace(0.05, 20.0, 181)


def collect(calib, folders, refine: bool = True, progress: bool = True) -> dict:
    """(error, sigma) pairs in degrees, ``{source: {parameter: [...]}}``, over one labelled
    folder or several; the source is the model of the lines that changed the answer, or
    "network". The sigmas are as ``calib`` reports them (raw where its calibration is empty)."""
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


def zs(pairs, floor: float = 0.0, scale: float = 1.0) -> np.ndarray:
    """|error| / sigma, the sigma scaled and widened by a floor (degrees) in quadrature."""
    a = np.asarray(pairs, float).reshape(-1, 2)
    return np.abs(a[:, 0]) / np.hypot(scale * a[:, 1], floor)


def fit_sigma(pairs, parts: int = PARTS) -> tuple[float, float]:
    """``(floor_deg, scale)`` putting the +-1 sigma coverage of each of ``parts`` equal parts of
    ``pairs`` (sorted by sigma) closest to 68.3 %: the worst part's distance is minimised, the
    mean distance breaks ties. On a grid: floors 0-30 degrees, scales 0.05-20."""
    a = np.asarray(pairs, float).reshape(-1, 2)
    order = np.argsort(a[:, 1], kind="stable")
    err, sd = np.abs(a[order, 0]), a[order, 1]
    part = np.minimum(np.arange(len(sd)) * parts // max(len(sd), 1), parts - 1)
    counts = np.bincount(part, minlength=parts)
    starts = np.searchsorted(part, np.arange(parts))  # the parts are contiguous: sorted
    best, arg = math.inf, (0.0, 1.0)
    for floor in _FLOORS:
        covered = err[None] <= np.hypot(_SCALES[:, None] * sd[None], floor)  # (scales, n)
        share = np.add.reduceat(covered, starts, axis=1) / counts
        dev = np.abs(share - TARGET)
        score = dev.max(1) + 1e-3 * dev.mean(1)
        i = int(np.argmin(score))
        if score[i] < best - 1e-12:
            best, arg = score[i], (float(floor), float(_SCALES[i]))
    return arg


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


def coverage(z) -> float:
    """Percent of ``|z|`` within 1."""
    z = np.abs(np.asarray(z))
    return float((z <= 1.0).mean() * 100) if len(z) else float("nan")


def _same_raw_threshold(threshold: float, before: tuple, after: tuple) -> float:
    """The calibrated sigma (degrees) that flags the raw sigma ``threshold`` flagged under the
    network's calibration ``before``, under ``after`` (each ``(floor_deg, scale)``)."""
    (f0, s0), (f1, s1) = before, after
    raw = math.sqrt(max(threshold**2 - f0**2, 0.0)) / s0
    return math.hypot(s1 * raw, f1)


def fit_uncertainty(calib, folder, steep: list[Path] = (), progress: bool = True) -> dict:
    """Fit the scales and floors of every source and (with ``steep`` panoramas) the
    low-confidence threshold on a labelled validation folder, or several (Table 1's cameras and
    wide ones, pooled); returns the checkpoint metadata the calibrator reads
    (``uncertainty_scale``, ``uncertainty_floor_deg``: ``{source: {parameter: value}}``,
    ``low_confidence_pitch_std_deg``), ``n_fit`` (images per model of the lines), ``n_network``
    and ``warnings`` (what could not be fitted, and what was kept instead). ``calib`` ends up
    calibrated with them."""
    folders = [folder] if isinstance(folder, (str, Path)) else list(folder)
    before = {
        "scale": dict(calib.std_scale.get("network", {})),
        "floor": dict(calib.std_floor.get("network", {})),
    }
    calib.std_scale, calib.std_floor = {}, {}
    raw = collect(calib, folders, progress=progress)
    warnings = []
    fits = {}
    # A model of the lines with fewer than MIN_FIT_MODEL images takes the fit of all fused
    # images pooled (stored as "refined", which the calibrator falls back to).
    pooled = {k: sum((raw[s][k] for s in REFINED), []) for k in KEYS}
    if len(pooled["roll"]) < MIN_FIT_MODEL:
        warnings.append(
            f"only {len(pooled['roll'])} images fused with their lines (fewer than "
            f"{MIN_FIT_MODEL}): nothing fitted for them, the fusion's own sigmas stand"
        )
        fits["refined"] = dict.fromkeys(KEYS, (0.0, 1.0))
    else:
        fits["refined"] = {k: fit_sigma(pooled[k]) for k in KEYS}
    for s in REFINED:
        own = len(raw[s]["roll"]) >= MIN_FIT_MODEL
        fits[s] = {k: fit_sigma(raw[s][k]) for k in KEYS} if own else dict(fits["refined"])
    n_network, n_all = (
        len(raw["network"]["roll"]),
        len(raw["network"]["roll"]) + len(pooled["roll"]),
    )
    if n_network >= MIN_FIT:
        fits["network"] = {k: fit_sigma(raw["network"][k]) for k in KEYS}
    elif n_all >= MIN_FIT:  # few photos without lines: judged on every one, lines off
        warnings.append(
            f"only {n_network} images answered by the network alone (fewer than {MIN_FIT}): "
            f"its calibration fitted on all {n_all}, lines off"
        )
        alone = collect(calib, folders, refine=False, progress=progress)["network"]
        fits["network"] = {k: fit_sigma(alone[k]) for k in KEYS}
    else:
        fits["network"] = {
            k: (before["floor"].get(k, 0.0), before["scale"].get(k, 1.0)) for k in KEYS
        }
        warnings.append(
            f"only {n_all} images (fewer than {MIN_FIT}): the network's calibration not "
            "fitted, the checkpoint's own kept (scales "
            + ", ".join(f"{k} {v[1]:.3f}" for k, v in fits["network"].items())
            + ")"
        )
    scales = {s: {k: v[1] for k, v in f.items()} for s, f in fits.items()}
    floors = {s: {k: v[0] for k, v in f.items()} for s, f in fits.items()}
    calib.std_scale, calib.std_floor = scales, floors
    fitted = {}
    if steep:  # the threshold is on the calibrated sigma
        fitted["low_confidence_pitch_std_deg"], fitted["n_steep"] = fit_low_confidence(
            calib, list(steep), progress
        )
    else:  # the same raw sigma as before keeps being flagged
        fitted["low_confidence_pitch_std_deg"] = _same_raw_threshold(
            math.degrees(calib.low_confidence_pitch_std),
            (before["floor"].get("pitch", 0.0), before["scale"].get("pitch", 1.0)),
            fits["network"]["pitch"],
        )
    calib.low_confidence_pitch_std = math.radians(fitted["low_confidence_pitch_std_deg"])
    return {
        "uncertainty_scale": scales,
        "uncertainty_floor_deg": floors,
        **fitted,
        "n_fit": {s: len(raw[s]["roll"]) for s in REFINED},
        "n_network": n_network,
        "warnings": warnings,
    }
