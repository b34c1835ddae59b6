"""Accuracy of a model on a labelled folder of held-out crops, beside the constant prior.

    python benchmarks/heldout_accuracy.py --folder testset/ --dataset dataset/ [--model M]

The folder is what ``photocal data export`` writes (images + labels.json). The constant prior is
the training split's mean camera (its median vfov, mean pitch, zero roll). Also measures how far
the predicted vFoV moves when the same crops are blurred (Gaussian sigma 1.5 px at the network's
input resolution) or 4x down-then-up sampled: the sharpness-shortcut check of the model issue.
Prints Markdown and writes --json.
"""

from __future__ import annotations

import argparse
import json
import math
import tarfile
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from photocal import Calibrator
from photocal.imageio import read_rgb
from photocal.metrics import angle_errors, summarise_errors


def train_prior(dataset: Path) -> dict:
    labels = []
    for shard in sorted(dataset.glob("train-*.tar")):
        with tarfile.open(shard) as tar:
            labels += [json.loads(tar.extractfile(m).read()) for m in tar
                       if m.name.endswith(".json")]
    return {"vfov_deg": math.degrees(float(np.median([x["vfov"] for x in labels]))),
            "pitch_deg": math.degrees(float(np.mean([x["pitch"] for x in labels]))),
            "roll_deg": 0.0}


def degrade_to_input(img: np.ndarray, input_size: int, kind: str) -> np.ndarray:
    """Bring an image to the network's input resolution (long side), then blur it."""
    h, w = img.shape[:2]
    s = input_size / max(h, w)
    small = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    if kind == "sharp":
        return small
    if kind == "blur":
        return cv2.GaussianBlur(small, (0, 0), 1.5)
    sh, sw = small.shape[:2]
    tiny = cv2.resize(small, (max(1, sw // 4), max(1, sh // 4)), interpolation=cv2.INTER_AREA)
    return cv2.resize(tiny, (sw, sh), interpolation=cv2.INTER_LINEAR)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", required=True, type=Path)
    ap.add_argument("--dataset", type=Path, help="dataset folder (for the constant prior)")
    ap.add_argument("--model")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    calib = Calibrator.load(args.model)
    labels = json.loads((args.folder / "labels.json").read_text())
    preds = []
    shifts = {"blur": [], "downup": []}
    for lab in tqdm(labels, desc="calibrating", unit="img"):
        img = read_rgb(args.folder / lab["file"])
        est = calib.calibrate(img)
        preds.append(est)
        variants = {k: degrade_to_input(img, calib.preprocess.input_size, k)
                    for k in ("sharp", "blur", "downup")}
        ests = calib.calibrate_batch(list(variants.values()))
        for k, e in zip(("blur", "downup"), ests[1:]):
            shifts[k].append(abs(e.vfov_deg - ests[0].vfov_deg))

    result = {"n": len(labels), "scenes": sorted({x.get("scene", "") for x in labels})}
    for key in ("roll", "pitch", "vfov"):
        truth = [x[f"{key}_deg"] for x in labels]
        result.setdefault("photocal", {})[key] = summarise_errors(
            angle_errors([getattr(p, f"{key}_deg") for p in preds], truth))
    if args.dataset:
        prior = train_prior(args.dataset)
        result["constant_prior_camera"] = prior
        for key in ("roll", "pitch", "vfov"):
            truth = [x[f"{key}_deg"] for x in labels]
            result.setdefault("constant", {})[key] = summarise_errors(
                angle_errors([prior[f"{key}_deg"]] * len(truth), truth))
    result["sharpness_vfov_shift_median_deg"] = {k: float(np.median(v)) for k, v in
                                                 shifts.items()}

    print(f"{len(labels)} held-out crops of {len(result['scenes'])} scenes: "
          f"{', '.join(result['scenes'])}\n")
    print("| method | param | median ° | mean ° | AUC@1° | AUC@5° | AUC@10° |")
    print("|---|---|---|---|---|---|---|")
    for method in ("photocal", "constant"):
        for key, s in result.get(method, {}).items():
            a = s["auc"]
            print(f"| {method} | {key} | {s['median']:.2f} | {s['mean']:.2f} | {a[0]:.1f} | "
                  f"{a[1]:.1f} | {a[2]:.1f} |")
    sh = result["sharpness_vfov_shift_median_deg"]
    print(f"\nmedian vFoV shift, sharp vs blurred (sigma 1.5 px at input resolution): "
          f"{sh['blur']:.2f}°; vs 4x down-up: {sh['downup']:.2f}°")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
