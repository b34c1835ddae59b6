"""Object insertion: noise against time, with and without the denoiser; study pair speed.

Inserts one object into the bundled example photo (its true camera: vFoV 55, pitch 8, roll -4)
at several sample counts, with and without Intel Open Image Denoise, and scores each against a
1,024-spp render without denoising (made once, kept in ``--work``): PSNR over the object and its
shadow (the object's mask grown by 25 px) and over the object alone, and the seconds each
insertion takes in a warm process (Mitsuba's kernels compiled by a first render). With
``--pairs LABELLED_FOLDER``, also times ``photocal study pairs`` at its defaults (480x360).
Prints Markdown; ``--gallery DIR`` writes crops of the compared renders.

    python benchmarks/render_quality.py --work runs/render [--pairs testset/ --n 20] \
        [--gallery docs/gallery]
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from photocal.apps.insert import insert_object
from photocal.apps.meshes import load_mesh
from photocal.calibrator import example_photo_path
from photocal.camera import Camera
from photocal.imageio import read_rgb, write_image

CONFIGS = [(64, False), (24, False), (4, True), (8, True), (16, True), (32, True)]


def _insert(photo, camera, mesh, spp: int, denoise: bool):
    t = time.perf_counter()
    res = insert_object(photo, camera, (320, 400), mesh, spp=spp, seed=0, denoise=denoise)
    return res, time.perf_counter() - t


def _psnr(a: np.ndarray, b: np.ndarray, where: np.ndarray) -> float:
    mse = float(((a.astype(np.float64) - b.astype(np.float64))[where] ** 2).mean())
    return 10 * math.log10(255.0**2 / max(mse, 1e-12))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="keeps the 1,024-spp reference")
    ap.add_argument("--mesh", default="cone")
    ap.add_argument("--pairs", type=Path, help="labelled folder: time study pairs from it")
    ap.add_argument("--n", type=int, default=20, help="pairs to time")
    ap.add_argument("--gallery", type=Path, help="write crops of the renders here")
    args = ap.parse_args()

    photo = cv2.resize(read_rgb(example_photo_path()), (640, 480), interpolation=cv2.INTER_AREA)
    camera = Camera.from_vfov(640, 480, math.radians(55), math.radians(8), math.radians(-4))
    mesh = load_mesh(args.mesh)
    args.work.mkdir(parents=True, exist_ok=True)
    ref_path = args.work / f"reference_{args.mesh}_1024.npz"
    if not ref_path.exists():
        res, _ = _insert(photo, camera, mesh, 1024, False)
        np.savez(ref_path, image=res.image, mask=res.mask)
    ref = np.load(ref_path)
    obj = ref["mask"] > 0
    region = cv2.dilate(obj.astype(np.uint8), np.ones((51, 51), np.uint8)) > 0
    _insert(photo, camera, mesh, 2, True)  # compile the kernels, start the denoiser

    print(f"640x480 {args.mesh} in the example photo, against 1,024 spp without denoising\n")
    print("| spp | denoised | seconds | PSNR object + shadow (dB) | PSNR object (dB) |")
    print("|---|---|---|---|---|")
    ys, xs = np.nonzero(region)
    box = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
    for spp, denoise in CONFIGS:
        res, seconds = _insert(photo, camera, mesh, spp, denoise)
        print(
            f"| {spp} | {'yes' if denoise else 'no'} | {seconds:.2f} | "
            f"{_psnr(res.image, ref['image'], region):.2f} | "
            f"{_psnr(res.image, ref['image'], obj):.2f} |"
        )
        if args.gallery:
            name = f"render_{spp}spp{'_denoised' if denoise else ''}.jpg"
            big = cv2.resize(res.image[box], None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
            write_image(args.gallery / name, big)
    if args.gallery:
        big = cv2.resize(ref["image"][box], None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
        write_image(args.gallery / "render_1024spp.jpg", big)

    if args.pairs:
        from photocal.study.pairs import PairConfig, make_pairs

        out = args.work / "pairs"
        shutil.rmtree(out, ignore_errors=True)
        t = time.perf_counter()
        made = make_pairs(args.pairs, out, PairConfig(n=args.n), progress=False)
        seconds = time.perf_counter() - t
        print(
            f"\nstudy pairs (defaults: 480x360, {PairConfig().spp} spp, denoised): "
            f"{len(made)} pairs in {seconds:.1f} s, {seconds / max(len(made), 1):.2f} s a pair "
            "(in one process, meshes loaded and kernels compiled inside the time)",
            file=sys.stdout,
        )


if __name__ == "__main__":
    main()
