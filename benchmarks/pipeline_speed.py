"""The whole default pipeline against the classical lu-vp-detect, photo file to JSON, one thread.

    pip install --no-deps lu-vp-detect==1.0.4      # the reference (uses OpenCV's LSD only)
    OMP_NUM_THREADS=1 python benchmarks/pipeline_speed.py --folder testset/ [--n 200] \\
        [--height 384] [--model M] [--onnx float.onnx]

The labelled folder's crops are first written as JPEGs ``--height`` pixels tall (aspect kept) to a
temporary folder; then, one photo at a time in one process on one thread, the methods taking
turns on each photo (the machine's drift falls on all alike): ``photocal``'s default
pipeline (decode, network with and without mirror averaging, on PyTorch and on ONNX Runtime,
fusion with the lines, the JSON object serialised), the fusion alone (on the decoded pixels,
network excluded), and lu-vp-detect's ``find_vps`` with the true focal length given (it decodes
the file itself; under OpenCV 5 its LSD's segments are given the layout of OpenCV 4, which it
indexes — without that it raises on every photo, after detecting the segments). Prints median and
mean milliseconds per photo, the ratio, and on how many photos lu-vp-detect raised. ONNX Runtime,
PyTorch and OpenCV are held to one thread here (ONNX Runtime's default is every core);
``OMP_NUM_THREADS=1`` holds NumPy's BLAS, which both methods use.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from photocal import Calibrator
from photocal.data.labels import load_labels
from photocal.imageio import read_rgb, write_image


class _LSDWithOpenCV4Layout:
    """OpenCV's LSD giving its segments as ``(N, 1, 4)``, the layout of OpenCV 4 that
    lu-vp-detect 1.0.4 indexes: OpenCV 5 gives ``(N, 4)``, on which it raises on every photo."""

    def __init__(self, lsd):
        self.lsd = lsd

    def detect(self, image):
        lines, *rest = self.lsd.detect(image)
        lines = np.zeros((0, 4), np.float32) if lines is None else lines
        return (lines.reshape(-1, 1, 4), *rest)


class _OpenCV4:
    """``cv2`` as lu-vp-detect expects it (only its LSD's output layout differs)."""

    def __getattr__(self, name):
        return getattr(cv2, name)

    @staticmethod
    def createLineSegmentDetector(*args, **kwargs):  # noqa: N802 - OpenCV's name
        return _LSDWithOpenCV4Layout(cv2.createLineSegmentDetector(*args, **kwargs))


def interleaved(methods: dict, n: int) -> dict:
    """Milliseconds of each of ``methods`` (name -> function of a photo's index) on photos 0..n-1,
    the methods taking turns on each photo, so that the machine's drift (a third within
    minutes on a shared machine) falls on all of them alike."""
    for fn in methods.values():
        fn(0)  # warm
    out = {name: [] for name in methods}
    for i in range(n):
        for name, fn in methods.items():
            t = time.perf_counter()
            fn(i)
            out[name].append(time.perf_counter() - t)
    return {name: np.array(t) * 1000 for name, t in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", required=True, type=Path)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--model", help="the checkpoint of the PyTorch rows (default: the shipped one)")
    ap.add_argument(
        "--onnx",
        action="append",
        default=[],
        metavar="M.onnx",
        help="another ONNX export to time beside the shipped one (repeatable)",
    )
    args = ap.parse_args()
    import lu_vp_detect.vp_detection
    from lu_vp_detect import VPDetection

    if int(cv2.__version__.split(".")[0]) >= 5:
        lu_vp_detect.vp_detection.cv2 = _OpenCV4()

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    if os.environ.get("OMP_NUM_THREADS") != "1":
        print("note: OMP_NUM_THREADS is not 1: NumPy's BLAS may use more than one thread")
    labels = load_labels(args.folder)[: args.n]
    with tempfile.TemporaryDirectory() as tmp:
        items = []
        for lab in labels:
            img = read_rgb(args.folder / lab["file"])
            h, w = img.shape[:2]
            width = round(w * args.height / h)
            img = cv2.resize(img, (width, args.height), interpolation=cv2.INTER_AREA)
            path = Path(tmp) / (Path(lab["file"]).stem + ".jpg")
            write_image(path, img)
            focal = args.height / (2 * math.tan(math.radians(lab["vfov_deg"]) / 2))
            items.append((path, focal, width))

        def pipeline(calib):  # photo file to JSON
            return lambda i: json.dumps(calib.calibrate(items[i][0]).to_json())

        methods = {}
        for backend in ("torch", "onnx"):
            for tta in (True, False):
                model = args.model if backend == "torch" else None  # the shipped ONNX model
                calib = Calibrator.load(model, flip_tta=tta, backend=backend, threads=1)
                methods[f"photocal ({backend}), mirror averaging {'on' if tta else 'off'}"] = (
                    pipeline(calib)
                )
        for path in args.onnx:  # e.g. a float export beside the shipped int8 one
            methods[f"photocal ({Path(path).name}), mirror averaging on"] = pipeline(
                Calibrator.load(path, threads=1)
            )
        calib = Calibrator.load(args.model, threads=1)
        from photocal.refine import Belief, refine_camera

        prepared = []
        for path, _, _ in items:
            img = read_rgb(path)
            est = calib.calibrate(img, refine=False)
            prepared.append((img, Belief.from_distributions(est.distributions, calib.bins), est))

        def fusion(i):
            img, belief, est = prepared[i]
            refine_camera(img, belief, est.roll, est.pitch or 0.0, est.vfov)

        methods["photocal fusion alone"] = fusion
        failed = set()

        def lu(i):
            path, focal, width = items[i]
            try:
                VPDetection(
                    length_thresh=30,
                    principal_point=(width / 2, args.height / 2),
                    focal_length=focal,
                    seed=0,
                ).find_vps(str(path))
            except (IndexError, ValueError):  # it raises on a photo without enough lines
                failed.add(i)

        methods["lu-vp-detect (focal given)"] = lu
        rows = interleaved(methods, len(items))
        print(f"lu-vp-detect raised on {len(failed)} of {len(items)} photos")
    ref = np.median(rows["lu-vp-detect (focal given)"])
    print(f"{len(items)} photos, {args.height} px tall, one thread")
    print("| method | median ms | mean ms | median / lu-vp-detect |")
    print("|---|---|---|---|")
    for name, t in rows.items():
        print(f"| {name} | {np.median(t):.1f} | {t.mean():.1f} | {np.median(t) / ref:.2f} |")


if __name__ == "__main__":
    main()
