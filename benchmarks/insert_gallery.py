"""Object-insertion gallery for docs/GALLERY.md, and the rendering time per insertion.

    python benchmarks/insert_gallery.py --panoramas panoramas/ [--out docs/gallery] [--spp 64]
    python benchmarks/insert_gallery.py --photo-only   # after the shipped model changed

Crops (640x480) of held-out test panoramas get objects inserted with their true camera, lit by
the panorama itself; the bundled example photo gets objects with the camera the shipped model
estimates, lit by the default sky. Prints the time of each insertion (CPU). ``--photo-only``
redoes the example photo alone and keeps the crops' rows and times in ``gallery.json``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from photocal import Calibrator
from photocal.apps.insert import insert_object
from photocal.apps.meshes import load_mesh
from photocal.calibrator import example_photo_path
from photocal.camera import Camera
from photocal.colour import display_encode
from photocal.imageio import read_rgb, write_image
from photocal.panorama import crop_from_panorama, load_panorama

CROPS = [  # scene, vfov, pitch, roll, yaw (deg), [(mesh, x, y, object yaw)]
    ("blender-courtyard", 60, -6, 2, 0, [("bunny", 250, 400, 20), ("rocket", 430, 380, 0)]),
    ("blender-sunset", 50, -4, -3, 90, [("cow", 300, 380, -30), ("barrel", 480, 420, 0)]),
    ("open3d-streetlamp", 65, -8, 0, 200, [("tower", 200, 360, 0), ("sphere", 420, 410, 0)]),
]
PHOTO = [("camel", 330, 520, -25), ("cone", 560, 480, 0)]


def insert_into_crops(panoramas: Path, out: Path, spp: int) -> tuple[list[float], list]:
    """The held-out crops with their true cameras: (seconds per insertion, gallery rows)."""
    files = {
        r["scene"]: r["file"]
        for r in json.loads((panoramas / "manifest.json").read_text())["panoramas"]
    }
    times, rows = [], []
    for scene, vfov, pitch, roll, yaw, objects in CROPS:
        pano = load_panorama(panoramas / files[scene])
        cam = Camera.from_vfov(640, 480, *(math.radians(a) for a in (vfov, pitch, roll)))
        exposure = 0.18 / max(float(np.median(pano.image)), 1e-6)
        img = display_encode(crop_from_panorama(pano, cam, math.radians(yaw)) * exposure)
        img = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
        write_image(out / f"{scene}_before.jpg", img)
        for mesh, x, y, oy in objects:
            res = insert_object(
                img,
                cam,
                (x, y),
                load_mesh(mesh),
                yaw_deg=oy,
                envmap=pano.image * exposure,
                envmap_yaw=math.radians(yaw),
                spp=spp,
            )
            img = res.image
            times.append(res.seconds)
            print(f"{scene}: {mesh} at ({x}, {y}) in {res.seconds:.1f} s")
        write_image(out / f"{scene}_after.jpg", img)
        rows.append((scene, f"vFoV {vfov}°, pitch {pitch}°, roll {roll}° (true)"))
    return times, rows


def insert_into_photo(out: Path, spp: int) -> tuple[str, str]:
    """The example photo with the camera the shipped model estimates: its gallery row."""
    photo = read_rgb(example_photo_path())
    est = Calibrator.load().calibrate(example_photo_path())
    cam = Camera.from_vfov(photo.shape[1], photo.shape[0], est.vfov, est.pitch, est.roll)
    img = photo
    for mesh, x, y, oy in PHOTO:
        res = insert_object(img, cam, (x, y), load_mesh(mesh), yaw_deg=oy, spp=spp)
        img = res.image
        print(
            f"example photo: {mesh} at ({x}, {y}) in {res.seconds:.1f} s "
            f"({photo.shape[1]}x{photo.shape[0]})"
        )
    write_image(out / "example_after.jpg", img)
    return (
        "example",
        f"vFoV {est.vfov_deg:.1f}°, pitch {est.pitch_deg:.1f}°, roll "
        f"{est.roll_deg:.1f}° (estimated by the shipped model)",
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--panoramas", type=Path, help="the fetched panoramas (not with --photo-only)")
    ap.add_argument("--out", type=Path, default=Path("docs/gallery"))
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument(
        "--photo-only",
        action="store_true",
        help="redo the example photo only; keep the crops' rows in gallery.json",
    )
    args = ap.parse_args()
    if not args.photo_only and args.panoramas is None:
        ap.error("--panoramas is required (or --photo-only)")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.photo_only:
        kept = json.loads((args.out / "gallery.json").read_text())
        if kept["spp"] != args.spp:
            ap.error(f"gallery.json was rendered at {kept['spp']} spp, not {args.spp}")
        times = kept["seconds_640x480"]
        rows = [r for r in kept["rows"] if r[0] != "example"]
    else:
        times, rows = insert_into_crops(args.panoramas, args.out, args.spp)
        print(
            f"\n640x480 at {args.spp} spp: median {np.median(times):.1f} s per insertion "
            f"(min {min(times):.1f}, max {max(times):.1f})"
        )
    rows.append(insert_into_photo(args.out, args.spp))
    (args.out / "gallery.json").write_text(
        json.dumps({"spp": args.spp, "seconds_640x480": times, "rows": rows}, indent=1) + "\n"
    )


if __name__ == "__main__":
    main()
