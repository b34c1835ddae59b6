"""Geometric refinement against the network alone, on a labelled folder of held-out crops.

    python benchmarks/refinement.py --folder testset/ [--model M] [--json OUT]

Groups (the refinement issue's definition): images with lines, where LSD finds at least 30
segments longer than 5 % of the image diagonal, and the rest. Prints median errors of the network
alone, the refined estimate, and the refined estimate with the focal length known (true vFoV
given), per group, and the time refinement adds per image.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from photocal import Calibrator
from photocal.eval.labels import load_labels
from photocal.imageio import read_rgb
from photocal.lines import detect_segments
from photocal.refine import refine_camera


def line_rich(img: np.ndarray) -> bool:
    seg, _ = detect_segments(img, min_length=0.05)
    return len(seg) >= 30


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", required=True, type=Path)
    ap.add_argument("--model")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    calib = Calibrator.load(args.model)
    rows, times = [], []
    for lab in tqdm(load_labels(args.folder), desc="refining", unit="img"):
        img = read_rgb(args.folder / lab["file"])
        est = calib.calibrate(img, refine=False)
        truth = {k: lab[f"{k}_deg"] for k in ("roll", "pitch", "vfov")}
        if est.pitch is None:
            continue
        t0 = time.perf_counter()
        ref = refine_camera(img, est.roll, est.pitch, est.vfov, est.roll_std, est.pitch_std,
                            est.vfov_std)
        times.append(time.perf_counter() - t0)
        known = calib.calibrate(img, vfov=math.radians(truth["vfov"]), refine=False)
        ref_k = refine_camera(img, known.roll, known.pitch, known.vfov, known.roll_std,
                              known.pitch_std, 1e-3, fix_vfov=True)
        row = {"file": lab["file"], "lines": line_rich(img), "refined": ref.refined}
        for name, cam in (("network", (est.roll, est.pitch, est.vfov)),
                          ("refined", (ref.roll, ref.pitch, ref.vfov)),
                          ("network+focal", (known.roll, known.pitch, known.vfov)),
                          ("refined+focal", (ref_k.roll, ref_k.pitch, ref_k.vfov))):
            for k, v in zip(("roll", "pitch", "vfov"), cam, strict=True):
                row[f"{name}_{k}"] = abs(math.degrees(v) - truth[k])
        row["refined_std"] = [math.degrees(x) for x in (ref.roll_std, ref.pitch_std,
                                                        ref.vfov_std)]
        rows.append(row)
    result = {"n": len(rows), "refine_ms_median": float(np.median(times) * 1000),
              "groups": {}}
    for group, sel in (("with lines", [r for r in rows if r["lines"]]),
                       ("without lines", [r for r in rows if not r["lines"]])):
        g = {"n": len(sel), "refined_share": float(np.mean([r["refined"] for r in sel]))
             if sel else 0.0}
        for name in ("network", "refined", "network+focal", "refined+focal"):
            for k in ("roll", "pitch", "vfov"):
                g[f"{name}_{k}"] = float(np.median([r[f"{name}_{k}"] for r in sel])) \
                    if sel else None
        result["groups"][group] = g
    print(f"{result['n']} images; refinement adds {result['refine_ms_median']:.0f} ms (median)")
    print("| group | n | refined | estimate | roll ° | pitch ° | vFoV ° |")
    print("|---|---|---|---|---|---|---|")
    for group, g in result["groups"].items():
        for name in ("network", "refined", "network+focal", "refined+focal"):
            cells = " | ".join("–" if g[f"{name}_{k}"] is None else f"{g[f'{name}_{k}']:.2f}"
                               for k in ("roll", "pitch", "vfov"))
            print(f"| {group} | {g['n']} | {g['refined_share'] * 100:.0f} % | {name} | {cells} |")
    if args.json:
        args.json.write_text(json.dumps({**result, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
