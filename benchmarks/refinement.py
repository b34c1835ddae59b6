"""The fusion of network and lines against its parts, per scene, on labelled folders of held-out
crops.

    python benchmarks/refinement.py --folder testset/ [--folder valset-fold2/ ...] [--model M]
        [--json OUT]

For every crop: the network alone, the default pipeline (network and lines fused,
``photocal.refine``) and the classical ``vp`` method (``photocal.lines``, which answers only where
it finds orthogonal vanishing points). Prints median absolute errors (roll / pitch / vFoV,
degrees) per scene and over all crops, on all crops and on those where ``vp`` answers, the share
of crops per fusion model, and the time the fusion adds (median, one image at a time, segment
detection included). The targets it checks: per scene, the pipeline within 1.05 x + 0.1 deg of
``vp`` where ``vp`` answers and of the network alone on all crops.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections import Counter
from pathlib import Path

import numpy as np
from tqdm import tqdm

from photocal import Calibrator
from photocal.data.labels import load_labels
from photocal.imageio import read_rgb
from photocal.lines import calibrate_from_lines
from photocal.refine import Belief, refine_camera

KEYS = ("roll", "pitch", "vfov")


def errors(cam, truth) -> list[float] | None:
    if cam is None or any(v is None for v in cam):
        return None
    return [abs(math.degrees(v) - t) for v, t in zip(cam, truth, strict=True)]


def medians(rows, key) -> list[float] | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return np.median(vals, 0).round(2).tolist() if vals else None


def fmt(m) -> str:
    return "–" if m is None else " / ".join(f"{v:.2f}" for v in m)


def within(a, b) -> bool:
    """``a`` no worse than ``1.05 b + 0.1`` for every parameter."""
    return a is None or b is None or all(x <= 1.05 * y + 0.1 for x, y in zip(a, b, strict=True))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", required=True, type=Path, action="append")
    ap.add_argument("--model")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    calib = Calibrator.load(args.model)
    rows, times = [], []
    for folder in args.folder:
        for lab in tqdm(load_labels(folder), desc=folder.name, unit="img"):
            img = read_rgb(folder / lab["file"])
            truth = [lab[f"{k}_deg"] for k in KEYS]
            net = calib.calibrate(img, refine=False)
            row = {"file": str(folder / lab["file"]), "scene": lab.get("scene", folder.name)}
            vp = calibrate_from_lines(img)
            row["vp"] = errors((vp.roll, vp.pitch, vp.vfov), truth) if vp.ok else None
            if net.pitch is None:  # the horizon beyond the network's range: nothing to fuse
                row.update(network=None, pipeline=None, model="network")
                rows.append(row)
                continue
            t0 = time.perf_counter()
            fused = refine_camera(
                img,
                Belief.from_distributions(net.distributions, calib.bins),
                net.roll,
                net.pitch,
                net.vfov,
            )
            times.append(time.perf_counter() - t0)
            row["network"] = errors((net.roll, net.pitch, net.vfov), truth)
            row["pipeline"] = errors((fused.roll, fused.pitch, fused.vfov), truth)
            row["model"] = fused.model
            rows.append(row)
    scenes = sorted({r["scene"] for r in rows})
    out = {
        "n": len(rows),
        "fusion_ms_median": float(np.median(times) * 1000),
        "models": dict(Counter(r["model"] for r in rows)),
        "scenes": {},
    }
    print(
        f"{len(rows)} crops; the fusion adds {out['fusion_ms_median']:.1f} ms (median); "
        f"models {out['models']}"
    )
    print("| scene | n | network | pipeline | vp answers | vp | pipeline there | targets |")
    print("|---|---|---|---|---|---|---|---|")
    for scene in [*scenes, "all"]:
        sel = rows if scene == "all" else [r for r in rows if r["scene"] == scene]
        there = [r for r in sel if r["vp"] is not None]
        g = {
            "n": len(sel),
            "network": medians(sel, "network"),
            "pipeline": medians(sel, "pipeline"),
            "vp_n": len(there),
            "vp": medians(there, "vp"),
            "pipeline_where_vp": medians(there, "pipeline"),
        }
        g["meets"] = within(g["pipeline"], g["network"]) and within(g["pipeline_where_vp"], g["vp"])
        out["scenes"][scene] = g
        print(
            f"| {scene} | {g['n']} | {fmt(g['network'])} | {fmt(g['pipeline'])} | "
            f"{g['vp_n']} | {fmt(g['vp'])} | {fmt(g['pipeline_where_vp'])} | "
            f"{'met' if g['meets'] else 'not met'} |"
        )
    if args.json:
        args.json.write_text(json.dumps({**out, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
