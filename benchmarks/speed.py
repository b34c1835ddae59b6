"""Speed and memory of the shipped model and of crop generation, on this machine's CPU.

    python benchmarks/speed.py [--model M] [--panorama tests/fixtures/courtyard.exr]

Per-image latency at batch 1 (one thread, decode excluded, preprocessing included), throughput at
batch 32 (1 and 2 threads), model load time, peak memory of a process that loads the model and
calibrates one photo, and crop-generation rate. Prints Markdown.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[1] / "src" / "photocal" / "assets" / "example.jpg"


def peak_memory_mib(model: str | None, backend: str | None) -> tuple[float, float]:
    """(peak RSS in MiB, seconds) of a fresh process that loads the model, calibrates one photo.

    Run before this script imports torch: Linux carries a parent's peak RSS over into a child.
    """
    code = (
        "import resource, photocal; "
        f"c = photocal.Calibrator.load({model!r}, backend={backend!r}); "
        f"c.calibrate({str(EXAMPLE)!r}); "
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(out.stdout) / 1024, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model")
    ap.add_argument("--backend", choices=("torch", "onnx"), help="default: the library's")
    ap.add_argument("--panorama", default="tests/fixtures/courtyard.exr")
    args = ap.parse_args()
    peak, cold = peak_memory_mib(args.model, args.backend)

    import numpy as np
    import torch

    from photocal import Calibrator

    def _median_time(fn, repeat: int) -> float:
        times = []
        for _ in range(repeat):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return float(np.median(times))

    def load(threads: int = 1, refine: bool = False) -> Calibrator:
        # threads: ONNX Runtime's, fixed when its session starts (torch's are set below)
        return Calibrator.load(args.model, refine=refine, backend=args.backend, threads=threads)

    t = time.perf_counter()
    calib = load()
    load_s = time.perf_counter() - t
    load_s = min(load_s, _median_time(load, 5))
    rng = np.random.default_rng(0)
    photo = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)

    rows = []
    torch.set_num_threads(1)
    calib.calibrate(photo)
    lat = _median_time(lambda: calib.calibrate(photo), 50)
    rows.append(
        ("latency, batch 1, 1 thread (with mirror averaging)", f"{lat * 1000:.1f} ms / image")
    )
    plain = Calibrator(calib.net, calib.bins, calib.preprocess, flip_tta=False, refine=False)
    lat1 = _median_time(lambda: plain.calibrate(photo), 50)
    rows.append(
        ("latency, batch 1, 1 thread, network alone (no mirror)", f"{lat1 * 1000:.1f} ms / image")
    )
    # The default pipeline on a photo with lines (the bundled example, 640x480): the network
    # with mirror averaging, then the line refinement.
    import cv2

    from photocal.calibrator import example_photo_path
    from photocal.imageio import read_rgb

    lines = cv2.resize(read_rgb(example_photo_path()), (640, 480), interpolation=cv2.INTER_AREA)
    full = load(refine=True)
    full.calibrate(lines)
    lat2 = _median_time(lambda: full.calibrate(lines), 30)
    rows.append(
        (
            "latency, batch 1, 1 thread, default pipeline with line refinement "
            "(640x480 photo with lines)",
            f"{lat2 * 1000:.1f} ms / image",
        )
    )
    batch = [photo] * 32
    for threads in (1, 2):
        torch.set_num_threads(threads)
        many = load(threads)
        many.calibrate_batch(batch)
        dt = _median_time(lambda many=many: many.calibrate_batch(batch), 5)
        rows.append(
            (
                f"throughput, batch 32, {threads} thread{'s' if threads > 1 else ''}",
                f"{32 / dt:.0f} images/s",
            )
        )
    rows.append(("model load (Calibrator.load)", f"{load_s * 1000:.0f} ms"))

    rows.append(("peak memory, load + one photo (RSS)", f"{peak:.0f} MiB"))
    rows.append(("cold start: python, import, load, one photo", f"{cold:.2f} s"))

    from photocal.camera import Camera
    from photocal.panorama import crop_from_panorama, load_panorama

    torch.set_num_threads(os.cpu_count() or 1)
    pano = load_panorama(args.panorama)
    crop_from_panorama(pano, Camera.from_vfov(64, 48, 1.0, 0.0, 0.0))  # builds the pyramid
    for w, h in ((640, 480), (75, 56)):
        cam = Camera.from_vfov(w, h, math.radians(60), math.radians(5), math.radians(2))
        dt = _median_time(lambda cam=cam: crop_from_panorama(pano, cam, 0.3), 20)
        rows.append(
            (f"crop {w}x{h} from a {pano.width}x{pano.height} panorama", f"{1 / dt:.0f} crops/s")
        )

    print(
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, "
        f"Python {platform.python_version()}, torch {torch.__version__}, backend "
        f"{args.backend or 'default'}\n"
    )
    print("| measure | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")


if __name__ == "__main__":
    main()
