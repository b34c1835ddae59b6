"""Search speed of the catalogue at scale: a synthetic catalogue, timed horizon queries.

    python benchmarks/catalog_search.py [--rows 100000] [--queries 300]

Builds a catalogue of ``--rows`` photos with random cameras (vFoV 30-80, pitch +-25, roll +-20
degrees) in a temporary folder, then times k = 8 searches by border points: queries that are
photos of the same kind ("like a photo", a third of them restricted to vFoV 50 +- 6 degrees),
and points drawn uniformly in the unit square (many far from every photo: the worst case);
prints the median and 95th percentile in ms of each kind.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from photocal.apps.catalog import Catalog, border_points
from photocal.calibrator import CameraEstimate


def _photo(rng) -> CameraEstimate:
    return CameraEstimate(
        640,
        480,
        math.radians(rng.uniform(30, 80)),
        math.radians(rng.uniform(-25, 25)),
        math.radians(rng.uniform(-20, 20)),
        0.1,
        0.05,
        0.02,
        rho=0.0,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=100_000)
    ap.add_argument("--queries", type=int, default=300)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp, Catalog(Path(tmp) / "c.sqlite") as cat:
        t0 = time.perf_counter()
        for i in range(args.rows):
            cat.add(f"/photos/{i:07d}.jpg", (1, 0.0, "x"), _photo(rng), "model")
        cat.db.commit()
        built = time.perf_counter() - t0
        times = {"like a photo": [], "like a photo, vFoV 50 +- 6": [], "uniform point": []}
        for q in range(args.queries):
            kind = list(times)[q % 3]
            points = border_points(_photo(rng)) if q % 3 < 2 else None
            left, right = points or rng.uniform(0.0, 1.0, 2)
            extra = {"vfov_deg": 50.0, "vfov_tol": 6.0} if q % 3 == 1 else {}
            t = time.perf_counter()
            got = cat.search(left, right, k=8, **extra)
            times[kind].append(1000 * (time.perf_counter() - t))
            assert len(got) == 8
        print(f"{len(cat)} rows built in {built:.1f} s")
        for kind, ms in times.items():
            print(
                f"k=8 search ({kind}): median {np.median(ms):.2f} ms, 95th percentile "
                f"{np.percentile(ms, 95):.2f} ms over {len(ms)} queries"
            )


if __name__ == "__main__":
    main()
