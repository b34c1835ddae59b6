"""Retrieval by horizon on a labelled folder: do the results' true horizons resemble the query's?

    python benchmarks/retrieval.py --folder testset/ [--k 4] [--model M]

Indexes the folder's photos into a temporary catalogue (photocal's estimates), then asks, for
every photo, for its k nearest others by the stored border points. Against the labels' true
cameras: the share of results whose true border points are nearer the query's true ones than
the median pair of photos is (chance: 50 %), and the median true distance of results against
that of random pairs (image heights).
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

import numpy as np

from photocal.apps.catalog import Catalog
from photocal.camera import Camera
from photocal.data.labels import load_labels
from photocal.imageio import image_size


def true_points(folder: Path, lab: dict) -> tuple[float, float]:
    w, h = image_size(folder / lab["file"])
    cam = Camera.from_vfov(
        w, h, *(math.radians(lab[f"{k}_deg"]) for k in ("vfov", "pitch", "roll"))
    )
    (_, yl), (_, yr) = cam.horizon_endpoints()
    return yl / h, yr / h


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", type=Path, required=True)
    ap.add_argument("--k", type=int, default=4)
    ap.add_argument("--model")
    args = ap.parse_args()
    labels = load_labels(args.folder)
    truth = {
        str((args.folder / lab["file"]).resolve()): true_points(args.folder, lab) for lab in labels
    }
    rng = np.random.default_rng(0)
    paths = sorted(truth)
    pairs = [
        math.dist(truth[a], truth[b])
        for a, b in (rng.choice(paths, 2, replace=False) for _ in range(20000))
    ]
    median_pair = float(np.median(pairs))
    with tempfile.TemporaryDirectory() as tmp, Catalog(Path(tmp) / "c.sqlite") as cat:
        report = cat.index(args.folder, model=args.model)
        closer, dists = [], []
        for q in paths:
            points = cat.lookup(q)
            if points is None:
                continue
            for m in cat.search(*points, k=args.k, exclude=q):
                d = math.dist(truth[m.path], truth[q])
                closer.append(d < median_pair)
                dists.append(d)
    print(
        f"{len(paths)} photos ({report.added} indexed, {len(report.failed)} failed); k = {args.k}"
    )
    print(
        f"results nearer the query (true border points) than the median pair: "
        f"{100 * np.mean(closer):.1f} % of {len(closer)} (chance 50 %)"
    )
    print(
        f"median true distance: results {np.median(dists):.3f}, random pairs {median_pair:.3f} "
        "image heights"
    )


if __name__ == "__main__":
    main()
