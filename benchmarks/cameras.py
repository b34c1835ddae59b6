"""Fields of view real cameras have: models compared on wide validation crops and on Table 1's.

    python benchmarks/cameras.py --panoramas panoramas/ --wide valset-wide/   # build the crops once
    python benchmarks/cameras.py --panoramas panoramas/ --wide testset-wide/ --split test
    python benchmarks/cameras.py --panoramas panoramas/ --wide valset-wide-s1/ --seed 1  # fold 2
    python benchmarks/cameras.py --wide valset-wide/ --table1 valset/ \\
        --run shipped=src/photocal/models/default.safetensors --run mix=runs/mix/best.safetensors \\
        [--json OUT]

The wide crops are the validation scenes of the default build cut with vFoV uniform in 25–100°
as far as each panorama resolves them (the builder rejects what a source cannot; the accepted
range is printed), pitch and roll as Table 1. For each model, on each folder: the default
pipeline's and the network's median errors (roll / pitch / vFoV, degrees), the 5–95 % range of the
pipeline's vFoV answers, ±1σ coverage per parameter, and the signed vFoV error by true-vFoV band.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from photocal import Calibrator
from photocal.data.labels import load_labels
from photocal.imageio import read_rgb

KEYS = ("roll", "pitch", "vfov")
BANDS = ((25, 40), (40, 55), (55, 70), (70, 85), (85, 100))
WIDE = {"wide_prob": 1.0, "wide_vfov_deg": (25.0, 100.0), "wide_angles": False}


def build_wide(panoramas: Path, out: Path, split: str = "val", seed: int = 0) -> None:
    from photocal.data.build import BuildConfig, build_dataset, export_labelled_folder
    from photocal.data.sampling import SamplerConfig

    shards = out.with_name(out.name + "-shards")
    cfg = BuildConfig(
        seed=seed,
        sampler=SamplerConfig(**WIDE),
        crops_per_panorama={"train": 1, "val": 100, "test": 100},
    )
    build_dataset(panoramas, shards, cfg)
    export_labelled_folder(panoramas, shards, out, split=split)
    v = [lab["vfov_deg"] for lab in load_labels(out)]
    print(
        f"{len(v)} wide {split} crops in {out}; accepted vFoV 5-95 %: "
        f"{np.percentile(v, 5):.1f}-{np.percentile(v, 95):.1f} deg "
        f"(min {min(v):.1f}, max {max(v):.1f})"
    )


def measure(calib: Calibrator, folder: Path) -> dict:
    rows = []
    for lab in tqdm(load_labels(folder), desc=folder.name, unit="img"):
        img = read_rgb(folder / lab["file"])
        truth = {k: lab[f"{k}_deg"] for k in KEYS}
        row = {"true_vfov": truth["vfov"]}
        for name, refine in (("pipeline", True), ("network", False)):
            est = calib.calibrate(img, refine=refine)
            if est.pitch is None:
                row[name] = None
                continue
            row[name] = {k: math.degrees(getattr(est, k)) - truth[k] for k in KEYS}
            row[name + "_std"] = {k: math.degrees(getattr(est, f"{k}_std")) for k in KEYS}
            row[name + "_vfov"] = est.vfov_deg
        rows.append(row)
    out = {"n": len(rows)}
    for name in ("pipeline", "network"):
        ok = [r for r in rows if r[name] is not None]
        out[name] = {k: float(np.median([abs(r[name][k]) for r in ok])) for k in KEYS}
        out[name]["failures"] = len(rows) - len(ok)
        out[name]["coverage"] = {
            k: float(np.mean([abs(r[name][k]) <= r[name + "_std"][k] for r in ok])) for k in KEYS
        }
        answers = [r[name + "_vfov"] for r in ok]
        out[name]["vfov_answers_5_95"] = np.percentile(answers, [5, 95]).round(1).tolist()
        out[name]["signed_vfov_by_band"] = {
            f"{lo}-{hi}": (
                float(np.median([r[name]["vfov"] for r in ok if lo <= r["true_vfov"] < hi]))
                if any(lo <= r["true_vfov"] < hi for r in ok)
                else None
            )
            for lo, hi in BANDS
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--panoramas", type=Path, help="build the wide crops into --wide")
    ap.add_argument("--wide", type=Path, required=True)
    ap.add_argument(
        "--split",
        default="val",
        choices=("val", "test"),
        help="the split --panoramas cuts into --wide",
    )
    ap.add_argument(
        "--seed",
        type=int,
        default=0,
        help="the build's seed, which also draws its scene split (1, 12: folds 2 and 3)",
    )
    ap.add_argument("--table1", type=Path)
    ap.add_argument("--run", action="append", default=[], metavar="NAME=PATH")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    if args.panoramas:
        build_wide(args.panoramas, args.wide, args.split, args.seed)
    result = {}
    for spec in args.run:
        name, _, path = spec.partition("=")
        calib = Calibrator.load(path)
        result[name] = {}
        for label, folder in (("wide", args.wide), ("table1", args.table1)):
            if folder is None:
                continue
            m = measure(calib, folder)
            result[name][label] = m
            for src in ("pipeline", "network"):
                g = m[src]
                print(
                    f"{name} {label} {src}: median roll/pitch/vFoV "
                    + " / ".join(f"{g[k]:.2f}" for k in KEYS)
                    + f" (sum {sum(g[k] for k in KEYS):.2f}); vFoV answers 5-95 % "
                    f"{g['vfov_answers_5_95']}; ±1σ "
                    + " / ".join(f"{100 * g['coverage'][k]:.0f} %" for k in KEYS)
                    + "; signed vFoV error by true band "
                    + ", ".join(
                        f"{b}: {'–' if v is None else f'{v:+.1f}'}"
                        for b, v in g["signed_vfov_by_band"].items()
                    )
                )
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
