"""How well the reported uncertainties hold: +-1 sigma should hold the truth for 68 % of images.

    python benchmarks/uncertainty.py --fit valset/ [--fit valset-wide/] --test testset/ \
        [--test testset-wide/] [--steep panoramas/VAL_SCENE.exr ...] [--plot P] [--json J]

Fits each source's sigma scale and floor (the network alone, each model of the line fusion)
and (with ``--steep``) the low-confidence threshold on the validation folders exactly as
``photocal model fit-uncertainty`` does (``photocal.eval.uncertainty``), then reports the
coverage of +-1 sigma before and after on each test folder (the test scenes, which neither
training nor early stopping saw): per source (the images each answers in the default
pipeline), for the pipeline over all images, and per quartile of the reported sigma. The plot
shows the first test folder.
To write the fitted values into a checkpoint, use ``photocal model fit-uncertainty``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from photocal import Calibrator
from photocal.eval.uncertainty import (
    KEYS,
    REFINED,
    STEEP_FLAGGED,
    collect,
    coverage,
    fit_uncertainty,
    zs,
)


def _report(calib, folder: Path) -> tuple[dict, dict]:
    """Coverage of +-1 sigma on a labelled test folder, before (raw sigmas) and after the
    calibration ``calib`` carries; and the calibrated |error| / sigma of each source's images
    (for the plot)."""
    fitted = calib.std_scale, calib.std_floor
    calib.std_scale, calib.std_floor = {}, {}  # raw sigmas, calibrated below
    pipe = collect(calib, folder)  # the default pipeline: fused with the lines where they allow
    calib.std_scale, calib.std_floor = fitted
    sources = ("network", *REFINED)
    # (|error|, reported sigma) per source and parameter, as the calibrator would report them
    reported = {}
    for s in sources:
        scale, floor = calib.sigma_calibration(s)
        for k in KEYS:
            a = np.asarray(pipe[s][k], float).reshape(-1, 2)
            sd = np.hypot(scale.get(k, 1.0) * a[:, 1], floor.get(k, 0.0))
            reported[s, k] = np.stack([np.abs(a[:, 0]), sd], 1)
    after = {s: {k: reported[s, k][:, 0] / reported[s, k][:, 1] for k in KEYS} for s in sources}
    result = {"sources": {}}
    print(f"{folder}:")
    print("| source | parameter | n (test) | ±1σ coverage before | after |")
    print("|---|---|---|---|---|")
    for s in sources:
        for k in KEYS:
            before, cov = coverage(zs(pipe[s][k])), coverage(after[s][k])
            result["sources"][f"{s}_{k}"] = {"n": len(after[s][k]), "before": before, "after": cov}
            print(f"| {s} | {k} | {len(after[s][k])} | {before:.1f} % | {cov:.1f} % |")
    overall = {k: coverage(np.concatenate([after[s][k] for s in sources])) for k in KEYS}
    n_all = sum(len(pipe[s]["roll"]) for s in sources)
    print(
        f"default pipeline, all {n_all} images of {folder.name}: ±1σ holds "
        + ", ".join(f"{k} {overall[k]:.1f} %" for k in KEYS)
    )
    result["pipeline"] = {"n": n_all, **{k: overall[k] for k in KEYS}}
    # Reliability by the reported sigma: a global scale can hold 68 % overall while small
    # sigmas are overconfident and large ones not.
    result["pipeline_quartiles"] = {}
    print("| parameter | ±1σ coverage in each quartile of the reported σ (σ ranges, deg) |")
    print("|---|---|")
    for k in KEYS:
        a = np.concatenate([reported[s, k] for s in sources])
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
    return result, after


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", required=True, type=Path, action="append", help="repeat to pool")
    ap.add_argument("--test", required=True, type=Path, action="append", help="repeatable")
    ap.add_argument("--model")
    ap.add_argument(
        "--steep",
        type=Path,
        action="append",
        default=[],
        metavar="PANORAMA",
        help="a validation panorama to fit the low-confidence threshold on (repeatable)",
    )
    ap.add_argument("--plot", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    calib = Calibrator.load(args.model)

    fitted = fit_uncertainty(calib, args.fit, args.steep)
    scales, floors = fitted["uncertainty_scale"], fitted["uncertainty_floor_deg"]
    threshold = fitted["low_confidence_pitch_std_deg"]
    if "n_steep" in fitted:
        print(
            f"low-confidence threshold: pitch sigma {threshold:.2f} deg flags "
            f"{100 * STEEP_FLAGGED:.0f} % of {fitted['n_steep']} steep validation crops"
        )
    else:  # without --steep it follows the pitch scale
        print(f"low-confidence threshold: pitch sigma {threshold:.2f} deg (no --steep: rescaled)")
    fit = ", ".join(map(str, args.fit))
    for s in ("network", *REFINED):
        n = fitted["n_network"] if s == "network" else fitted["n_fit"][s]
        print(
            f"fitted on {fit}: {n} images {s}; "
            + ", ".join(f"{k} {scales[s][k]:.3f} x sigma (+) {floors[s][k]:.2f} deg" for k in KEYS)
        )
    result = {
        "scales": scales,
        "floor_deg": floors,
        "low_confidence_pitch_std_deg": threshold,
        "n_fit": fitted["n_fit"],
        "n_network": fitted["n_network"],
        "test": {},
    }
    plotted = None  # the first test folder's
    for folder in args.test:
        result["test"][str(folder)], after = _report(calib, folder)
        plotted = after if plotted is None else plotted
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from scipy.stats import norm

        grid = np.linspace(0.1, 3, 30)
        fig, ax = plt.subplots(figsize=(5, 5))
        ax.plot(2 * norm.cdf(grid) - 1, 2 * norm.cdf(grid) - 1, "k--", lw=0.8, label="ideal")
        for s in plotted:
            for k in KEYS:
                z = np.abs(plotted[s][k])
                if len(z):
                    ax.plot(
                        2 * norm.cdf(grid) - 1,
                        [(z <= q).mean() for q in grid],
                        label=f"{s} {k} (n={len(z)})",
                    )
        ax.set_xlabel("expected share within ±z sigma (Gaussian)")
        ax.set_ylabel(f"observed share on {args.test[0].name}")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
