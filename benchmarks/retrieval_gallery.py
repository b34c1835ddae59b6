"""The retrieval and object-transfer gallery of docs/GALLERY.md, on the exported test crops.

    python benchmarks/retrieval_gallery.py --folder testset/ --out docs/gallery/

Indexes the labelled folder (photocal data export) into a catalogue, then: three queries (the
crops at the 10th, 50th and 90th percentile of their estimated horizon height) with their top 4
as montages (``retrieval_N.jpg``); and two transfers: a pole 1.8 m tall inserted (Mitsuba) into
the first query crop, cut out by its mask and pasted into its nearest and its 4th-nearest
results at the same relative x (``transfer_N.jpg``: source | target | result).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

from photocal.apps.catalog import Catalog
from photocal.apps.insert import insert_object
from photocal.apps.transfer import mismatch, transfer_object
from photocal.calibrator import Calibrator
from photocal.cli.catalog import write_montage
from photocal.imageio import read_rgb


def _pole(tmp: Path):
    import trimesh

    from photocal.apps.meshes import load_mesh

    mesh = trimesh.creation.cylinder(radius=0.06, height=1.8, sections=24)
    mesh.apply_translation((0, 0, 0.9))
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, (1, 0, 0)))
    mesh.export(tmp / "pole.ply")
    return load_mesh(str(tmp / "pole.ply"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    calib = Calibrator.load()
    record = {"queries": [], "transfers": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        with Catalog(tmp / "c.sqlite") as cat:
            cat.index(args.folder, calibrator=calib)
            rows = [r for r in cat if r["horizon_left"] is not None]
            mid = np.array([(r["horizon_left"] + r["horizon_right"]) / 2 for r in rows])
            order = np.argsort(mid)
            picks = [rows[order[int(q * (len(rows) - 1))]] for q in (0.1, 0.5, 0.9)]
            results = []
            for i, q in enumerate(picks, 1):
                points = (q["horizon_left"], q["horizon_right"])
                matches = cat.search(*points, k=4, exclude=q["path"])
                write_montage(args.out / f"retrieval_{i}.jpg", Path(q["path"]), points, matches)
                results.append((q, matches))
                record["queries"].append(
                    {"query": Path(q["path"]).name, "horizon": points,
                     "results": [m.to_json() | {"path": Path(m.path).name} for m in matches]}
                )  # fmt: skip
        q, matches = results[0]
        src_img = read_rgb(q["path"])
        src_cam = calib.calibrate(q["path"]).camera
        h, w = src_img.shape[:2]
        horizon = max(q["horizon_left"], q["horizon_right"]) * h
        at = (0.5 * w, horizon + 0.45 * (h - horizon))
        placed = insert_object(src_img, src_cam, at, _pole(tmp), spp=32)
        for i, m in enumerate((matches[0], matches[-1]), 1):
            dst_img = read_rgb(m.path)
            dst_cam = calib.calibrate(m.path).camera
            res = transfer_object(placed.image, src_cam, placed.mask, dst_img, dst_cam)
            panels = [Image.fromarray(x) for x in (placed.image, dst_img, res.image)]
            panels = [x.resize((round(x.width * 300 / x.height), 300)) for x in panels]
            strip = Image.new("RGB", (sum(x.width for x in panels) + 12, 300), "white")
            for x, left in zip(
                panels, (0, panels[0].width + 6, panels[0].width + panels[1].width + 12)
            ):
                strip.paste(x, (left, 0))
            strip.save(args.out / f"transfer_{i}.jpg", quality=90)
            record["transfers"].append(
                {"source": Path(q["path"]).name, "target": Path(m.path).name,
                 "height_m": round(res.height_m, 3), "height_px": round(res.height_px, 1),
                 "mismatch_percent": round(mismatch(src_cam, dst_cam), 1)}
            )  # fmt: skip
    (args.out / "retrieval_gallery.json").write_text(json.dumps(record, indent=1) + "\n")
    print(json.dumps(record["transfers"], indent=1))


if __name__ == "__main__":
    main()
