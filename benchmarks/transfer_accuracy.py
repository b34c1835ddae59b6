"""Object transfer against the renderer: pixel height and contact point, transferred vs rendered.

    python benchmarks/transfer_accuracy.py [--n 12]

A pole 1.8 m tall (radius 4 cm) is inserted with Mitsuba into a photo seen by one camera, cut out
by its mask and transferred into a photo seen by another camera at a point; the same pole is
also rendered at that point. Cameras: vFoV 40-75, pitch -15..-3, roll -6..6 degrees, 320x240,
1.6 m above the ground; the points 4-12 m away. Prints the median and worst relative pixel-height
error and contact-point distance (px) over ``--n`` pairs.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from photocal.apps.insert import insert_object
from photocal.apps.meshes import load_mesh
from photocal.apps.transfer import _contact_and_top, transfer_object
from photocal.camera import Camera

W, H = 320, 240


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=12)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        mesh = trimesh.creation.cylinder(radius=0.04, height=1.8, sections=16)
        mesh.apply_translation((0, 0, 0.9))
        mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, (1, 0, 0)))
        mesh.export(Path(tmp) / "pole.ply")
        pole = load_mesh(str(Path(tmp) / "pole.ply"))
    photo = np.full((H, W, 3), 110, np.uint8)
    photo[: H // 3] = (170, 190, 220)
    height_err, contact_err = [], []
    while len(height_err) < args.n:
        cams = [
            Camera.from_vfov(
                W, H, *np.radians([rng.uniform(40, 75), rng.uniform(-15, -3), rng.uniform(-6, 6)])
            )  # fmt: skip
            for _ in range(2)
        ]
        points = []
        for cam in cams:  # a point 4-12 m away, near the middle column
            d = rng.uniform(4, 12)
            p = cam.world_to_pixels(np.array([[rng.uniform(-1, 1), -1.6, d]]))[0]
            points.append((float(p[0]), float(p[1])))
        if not all(0 < x < W and 0 < y < H for x, y in points):
            continue
        src = insert_object(photo, cams[0], points[0], pole, spp=4)
        direct = insert_object(photo, cams[1], points[1], pole, spp=4)
        moved = transfer_object(src.image, cams[0], src.mask, photo, cams[1], at=points[1])
        (xb, yb), (_, yt) = _contact_and_top(direct.mask)
        contact, _ = _contact_and_top(moved.mask)
        height_err.append(abs(moved.height_px / (yb - yt) - 1))
        contact_err.append(math.dist(contact, (xb, yb)))
    print(
        f"{args.n} transfers: pixel height error median {100 * np.median(height_err):.1f} %, "
        f"worst {100 * np.max(height_err):.1f} %; contact point median "
        f"{np.median(contact_err):.2f} px, worst {np.max(contact_err):.2f} px"
    )


if __name__ == "__main__":
    main()
