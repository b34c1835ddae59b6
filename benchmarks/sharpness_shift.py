"""The sharpness-shortcut check (docs/DATASET.md): does the predicted vFoV move with blur?

    python benchmarks/sharpness_shift.py --folder testset/ [--model M] [--json OUT]

The folder is a labelled folder (``photocal data export``). Each crop is brought to the network's
input resolution (long side) and then blurred (Gaussian sigma 1.5 px) or 4x down-then-up sampled;
prints the median shift of the predicted vFoV against the sharp version. Accuracy itself is
``photocal evaluate``'s job.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from photocal import Calibrator
from photocal.data.labels import load_labels
from photocal.imageio import read_rgb
from photocal.preprocess import letterbox_box


def degrade_to_input(img: np.ndarray, input_size: int, kind: str) -> np.ndarray:
    """Bring an image to the network's input resolution (long side), then blur it."""
    _, _, nw, nh = letterbox_box(img.shape[1], img.shape[0], input_size)
    small = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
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
    ap.add_argument("--model")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    calib = Calibrator.load(args.model)
    labels = load_labels(args.folder)
    shifts = {"blur": [], "downup": []}
    for lab in tqdm(labels, desc="calibrating", unit="img"):
        img = read_rgb(args.folder / lab["file"])
        kinds = ("sharp", "blur", "downup")
        ests = calib.calibrate_batch(
            [degrade_to_input(img, calib.preprocess.input_size, k) for k in kinds]
        )
        for k, e in zip(kinds[1:], ests[1:], strict=True):
            shifts[k].append(abs(e.vfov_deg - ests[0].vfov_deg))
    result = {
        "n": len(labels),
        "vfov_shift_median_deg": {k: float(np.median(v)) for k, v in shifts.items()},
    }
    sh = result["vfov_shift_median_deg"]
    print(
        f"{len(labels)} crops: median vFoV shift, sharp vs blurred (sigma 1.5 px at input "
        f"resolution) {sh['blur']:.2f}°; vs 4x down-up {sh['downup']:.2f}°"
    )
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
