"""Calibrate the reported uncertainties: ±1 sigma should hold the truth for 68 % of images.

    python benchmarks/uncertainty.py --fit valset/ --test testset/ \
        [--steep panoramas/VAL_SCENE.exr ...] [--write-model M] [--plot P]

Fits one scale per parameter (roll, pitch, vFoV) for the network's distributions on the
validation scenes — the quantile 0.683 of |error| / sigma over every image, refinement off — and
one floor per parameter, added in quadrature, for the line refinement's posterior, per kind of
refinement (with vertical lines; on the horizon line alone), fitted on the validation images
each kind changes; and reports the coverage of ±1 sigma before and after
on the test scenes, which neither training nor early stopping saw: per source, and for the
default pipeline over all images. With ``--steep`` (the validation panoramas), also the
"low confidence in pitch" threshold: the calibrated network pitch sigma that 80 % of steep
crops (pitch +-45-75 deg, ``photocal.eval.steep``) of those panoramas exceed.
``--write-model`` stores scales, floors and threshold in the checkpoint's metadata (the
calibrator applies them), ``--plot`` draws the reliability diagram.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from photocal import Calibrator
from photocal.eval.labels import load_labels
from photocal.eval.steep import STEEP_CROPS, steep_crops
from photocal.imageio import read_rgb
from photocal.refine import MODELS

KEYS = ("roll", "pitch", "vfov")
MIN_FIT = 200
MIN_FIT_FLOOR = 50  # one additive floor is steadier than a scale on few images
# The fusion's models of the lines (the network alone is the "network" source).
REFINED = tuple(m for m in MODELS if m != "network")
# Share of steep validation crops the low-confidence threshold flags: on run 10, 0.8 -> 9.5 deg,
# 14 % of the Table 1 validation crops flagged; 0.9 -> 8.0 deg, 26 % of them.
STEEP_FLAGGED = 0.8


def collect(calib: Calibrator, folder: Path, refine: bool = True) -> dict:
    """(error, sigma) pairs in degrees per source and parameter."""
    out = {s: {k: [] for k in KEYS} for s in ("network", *REFINED)}
    for lab in tqdm(load_labels(folder), desc=folder.name, unit="img"):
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


def fit_low_confidence(calib: Calibrator, panoramas: list[Path]) -> tuple[float, int]:
    """The pitch sigma (degrees, calibrated) that ``STEEP_FLAGGED`` of the steep crops of
    ``panoramas`` exceed (a horizon placed outside the image counts as exceeding any), and the
    number of crops."""
    sigmas = []
    for pano in panoramas:
        crops = steep_crops(pano)
        for img in tqdm(crops, desc=f"steep {pano.stem}", unit="img", total=STEEP_CROPS):
            est = calib.calibrate(img, refine=False)
            sigmas.append(math.inf if est.pitch is None else math.degrees(est.pitch_std))
    return float(np.quantile(sigmas, 1 - STEEP_FLAGGED)), len(sigmas)


def coverage(z, scale=1.0) -> float:
    z = np.abs(np.asarray(z)) / scale
    return float((z <= 1.0).mean() * 100) if len(z) else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", required=True, type=Path)
    ap.add_argument("--test", required=True, type=Path)
    ap.add_argument("--model")
    ap.add_argument(
        "--steep",
        type=Path,
        action="append",
        default=[],
        metavar="PANORAMA",
        help="a validation panorama to fit the low-confidence threshold on (repeatable)",
    )
    ap.add_argument("--write-model", type=Path)
    ap.add_argument("--plot", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    calib = Calibrator.load(args.model)

    def fitted(z):
        # A scale from fewer than MIN_FIT images would be noise: keep those sigmas as they are.
        return {
            k: float(np.quantile(zs(z[k]), 0.6827)) if len(z[k]) >= MIN_FIT else 1.0 for k in KEYS
        }

    # The network's sigmas first, on every image with the refinement off (what the network
    # says does not depend on whether lines follow); the refinement's prior is the scaled
    # network, so its own posterior sigmas are fitted in a second pass with those scales on.
    calib.std_scale, calib.std_floor = {}, {}
    first = collect(calib, args.fit, refine=False)["network"]
    network = fitted(first)
    calib.std_scale = {"network": network}
    threshold = None
    if args.steep:
        threshold, n_steep = fit_low_confidence(calib, args.steep)
        sd = np.asarray(first["pitch"], float).reshape(-1, 2)[:, 1] * network["pitch"]
        print(
            f"low-confidence threshold: pitch sigma {threshold:.2f} deg flags "
            f"{100 * STEEP_FLAGGED:.0f} % of {n_steep} steep validation crops and "
            f"{100 * (sd > threshold).mean():.1f} % of the {len(sd)} validation images"
        )
    second = collect(calib, args.fit)
    # The lines' posterior sigma misses systematic errors (lens, imperfect lines, a focal
    # length only the prior knows): a floor added in quadrature, not a scale, which would blow
    # up the tiny sigmas of line-rich images; one per kind of refinement, since the horizon
    # line alone is looser than a vertical vanishing point.
    # A model with fewer than MIN_FIT_FLOOR images takes the floors of all fused images pooled
    # (stored as "refined", which the calibrator falls back to).
    pooled = {k: sum((second[s][k] for s in REFINED), []) for k in KEYS}
    floors = {"refined": {k: fit_floor(pooled[k]) for k in KEYS}}
    for s in REFINED:
        floors[s] = (
            {k: fit_floor(second[s][k]) for k in KEYS}
            if len(second[s]["roll"]) >= MIN_FIT_FLOOR
            else dict(floors["refined"])
        )
    for s in REFINED:
        print(
            f"fitted on {args.fit}: {len(second[s]['roll'])} images {s}; floors (deg) "
            + ", ".join(f"{k} {v:.2f}" for k, v in floors[s].items())
        )
    scales = {"network": network, **{s: {k: 1.0 for k in KEYS} for s in REFINED}}
    calib.std_floor = {}  # test coverage before (the refinement's raw sigma) and after
    pipe = collect(calib, args.test)  # the default pipeline: refined where lines allow
    test = {
        "network": collect(calib, args.test, refine=False)["network"],
        **{s: dict(pipe[s]) for s in REFINED},
    }  # a copy: the table below rewrites it
    # Over all images as the pipeline reports them: the network's (already scaled) sigma where
    # it was not refined, the refined sigma with its floor where it was.
    overall = {
        k: coverage(
            np.concatenate(
                [zs(pipe["network"][k])] + [zs(pipe[s][k], floors[s][k]) for s in REFINED]
            )
        )
        for k in KEYS
    }
    result = {
        "scales": scales,
        "refined_floor_deg": floors,
        "test": {},
        "low_confidence_pitch_std_deg": threshold,
        "n_fit": {s: len(second[s]["roll"]) for s in REFINED},
    }
    print("| source | parameter | n (test) | ±1σ coverage before | after |")
    print("|---|---|---|---|---|")
    for s in scales:
        for k in KEYS:
            if s == "network":  # reported already scaled: undo it for "before"
                z = zs(test[s][k]) * scales[s][k]
                after_z = z / scales[s][k]
            else:
                z = zs(test[s][k])
                after_z = zs(test[s][k], floors[s][k])
            before, after = coverage(z), coverage(after_z)
            test[s][k] = after_z  # for the plot: after calibration
            result["test"][f"{s}_{k}"] = {"n": len(test[s][k]), "before": before, "after": after}
            print(f"| {s} | {k} | {len(test[s][k])} | {before:.1f} % | {after:.1f} % |")
    n_all = len(pipe["network"]["roll"]) + sum(len(pipe[s]["roll"]) for s in REFINED)
    print(
        f"default pipeline, all {n_all} test images: ±1σ holds "
        + ", ".join(f"{k} {overall[k]:.1f} %" for k in KEYS)
    )
    result["pipeline"] = {"n": n_all, **{k: overall[k] for k in KEYS}}
    # Reliability by the reported sigma: a global scale can hold 68 % overall while small
    # sigmas are overconfident and large ones not.
    result["pipeline_quartiles"] = {}
    print("| parameter | ±1σ coverage in each quartile of the reported σ (σ ranges, deg) |")
    print("|---|---|")
    for k in KEYS:
        pairs = [
            (e, math.hypot(sd, floors[s][k]) if s != "network" else sd)
            for s in ("network", *REFINED)
            for e, sd in pipe[s][k]
        ]
        a = np.asarray(pairs, float).reshape(-1, 2)
        edges = np.quantile(a[:, 1], [0, 0.25, 0.5, 0.75, 1])
        q = np.clip(np.searchsorted(edges[1:-1], a[:, 1], side="right"), 0, 3)
        cov_q = [coverage(a[q == i, 0] / a[q == i, 1]) for i in range(4)]
        result["pipeline_quartiles"][k] = {"edges_deg": edges.tolist(), "coverage": cov_q}
        print(
            f"| {k} | "
            + " · ".join(
                f"{c:.0f} % ({edges[i]:.2f}–{edges[i + 1]:.2f})" for i, c in enumerate(cov_q)
            )
            + " |"
        )
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from scipy.stats import norm

        grid = np.linspace(0.1, 3, 30)
        fig, ax = plt.subplots(figsize=(5, 5))
        ax.plot(2 * norm.cdf(grid) - 1, 2 * norm.cdf(grid) - 1, "k--", lw=0.8, label="ideal")
        for s in scales:
            for k in KEYS:
                z = np.abs(test[s][k])
                if len(z):
                    ax.plot(
                        2 * norm.cdf(grid) - 1,
                        [(z <= q).mean() for q in grid],
                        label=f"{s} {k} (n={len(z)})",
                    )
        ax.set_xlabel("expected share within ±z sigma (Gaussian)")
        ax.set_ylabel("observed share on the test scenes")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
    if args.write_model:
        from safetensors import safe_open
        from safetensors.torch import save_file

        with safe_open(str(args.write_model), framework="pt") as f:
            meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
        info = json.loads(meta["info"])
        info["uncertainty_scale"] = scales
        info["uncertainty_floor_deg"] = floors
        if threshold is not None:
            info["low_confidence_pitch_std_deg"] = threshold
        meta["info"] = json.dumps(info)
        save_file(tensors, str(args.write_model), metadata=meta)
        print(f"scales written into {args.write_model}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
