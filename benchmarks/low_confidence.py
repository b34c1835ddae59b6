"""How well the "low confidence in pitch" warning picks out the cameras the network gets wrong.

    python benchmarks/low_confidence.py --folder testset/ \
        --panorama panoramas/blender-courtyard.exr [--panorama ...] [--model M] [--json OUT]

Two sets: the labelled folder (Table 1 cameras; share flagged and the default pipeline's median
pitch error of the flagged and the unflagged crops), and steep cameras cut from held-out
panoramas (vFoV 40 deg, pitch +-45/60/75 deg, 8 yaws: 48 crops each, which the network never saw
in training): the share of them flagged, in all and by panorama. The 48 crops of one panorama
share its scene, so one panorama is a sample of one: give all the test scenes. A crop counts as
flagged when the calibrator warns of low pitch confidence or places the horizon outside what it
can express (``pitch`` is None).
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
from photocal.eval.steep import flagged, steep_crops
from photocal.imageio import read_rgb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", required=True, type=Path, help="a labelled folder (test crops)")
    ap.add_argument(
        "--panorama",
        required=True,
        type=Path,
        action="append",
        help="a held-out panorama to cut the steep cameras from (repeatable)",
    )
    ap.add_argument("--model")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    calib = Calibrator.load(args.model)
    errors = {True: [], False: []}
    for lab in tqdm(load_labels(args.folder), desc="test crops", unit="img"):
        est = calib.calibrate(read_rgb(args.folder / lab["file"]))
        err = math.inf if est.pitch is None else abs(est.pitch_deg - lab["pitch_deg"])
        errors[flagged(est)].append(err)
    by_panorama = {
        pano.stem: [flagged(calib.calibrate(img)) for img in steep_crops(pano)]
        for pano in tqdm(args.panorama, desc="steep panoramas", unit="pano")
    }
    steep = [f for flags in by_panorama.values() for f in flags]
    n = len(errors[True]) + len(errors[False])
    result = {
        "test_crops": n,
        "test_flagged_share": len(errors[True]) / max(n, 1),
        "pitch_median_deg_flagged": float(np.median(errors[True])) if errors[True] else None,
        "pitch_median_deg_unflagged": float(np.median(errors[False])) if errors[False] else None,
        "steep_crops": len(steep),
        "steep_flagged_share": float(np.mean(steep)),
        "steep_flagged_share_by_panorama": {k: float(np.mean(v)) for k, v in by_panorama.items()},
    }
    print(
        f"steep crops flagged: {sum(steep)} of {len(steep)} "
        f"({100 * result['steep_flagged_share']:.0f} %); test crops flagged "
        f"{len(errors[True])} of {n} ({100 * result['test_flagged_share']:.0f} %), median pitch "
        f"error flagged {result['pitch_median_deg_flagged']:.1f}°, unflagged "
        f"{result['pitch_median_deg_unflagged']:.1f}°"
    )
    for name, share in result["steep_flagged_share_by_panorama"].items():
        print(f"  {name}: {100 * share:.0f} % of its steep crops flagged")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
