"""At what resolution should the fusion look for lines? Sharp rendered photos, several caps.

    python benchmarks/line_resolution.py --render sharp/ --panoramas panoramas/ --n 40 \
        [--side 1600] [--caps 384,512,768,1024,1600] [--detectors fld,lsd] [--json OUT]

The held-out crops of the real panoramas are 640 px wide at most and soft (the panoramas are
small), so they cannot say whether lines found at a photo's full resolution help. Here the
second scene generator's scenes (seeds no training set uses; their skies from the panoramas'
training split) are path traced straight through a Table 1 camera at ``--side`` px on the long
side — sharp edges at any size — tone-mapped like training crops and written as JPEGs with their
labels (``--render`` is a labelled folder; a rerun renders only what is missing). Then, for
every photo decoded at full size, the network once and the fusion with its segments found at
each long side of ``--caps`` by each line detector of ``--detectors``, against the network
alone: median absolute errors (roll / pitch /
vFoV, degrees), the share of photos the lines decide, and the fusion's median time (resizing and
detection included, one thread). Photos are decoded whole here; ``photocal calibrate`` decodes a
JPEG at a 480-px draft first, which at 512 px and below gives the same segments' resolution.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from photocal import Calibrator
from photocal.data.labels import load_labels
from photocal.imageio import read_rgb, write_image
from photocal.lines import DETECTORS
from photocal.metrics import angle_errors
from photocal.refine import DETECTOR, Belief, refine_camera

SEED0 = 8_000_000  # scene seeds: training sets render below 100000 * their --seed


def render_photos(out: Path, panoramas: Path, n: int, side: int, spp: int) -> None:
    from photocal.camera import Camera
    from photocal.data.augment import tonemap
    from photocal.data.render import GENERATORS, training_skies
    from photocal.data.sampling import sample_cameras
    from photocal.rendering import denoiser, mitsuba, perspective_sensor, render

    out.mkdir(parents=True, exist_ok=True)
    path = out / "labels.json"
    labels = json.loads(path.read_text()) if path.exists() else []
    done = {lab["file"] for lab in labels if (out / lab["file"]).exists()}
    labels = [lab for lab in labels if lab["file"] in done]
    skies = training_skies(panoramas)
    mi = mitsuba("rendering sharp photos")
    oidn = denoiser()
    for i in tqdm(range(n), desc="rendering", unit="photo"):
        name = f"{i:04d}.jpg"
        if name in done:
            continue
        rng = np.random.default_rng(SEED0 + i)
        scene, eye, kind, _ = GENERATORS[2](SEED0 + i, skies)
        cams = sample_cameras(64, rng)
        pick = np.flatnonzero(
            (cams["vfov"] > math.radians(25))
            & (cams["vfov"] < math.radians(85))
            & (np.abs(cams["roll"]) < math.radians(45))
        )[0]
        aspect = float(cams["aspect"][pick])
        w, h = (side, round(side / aspect)) if aspect >= 1 else (round(side * aspect), side)
        cam = Camera.from_vfov(w, h, cams["vfov"][pick], cams["pitch"][pick], cams["roll"][pick])
        scene = {**scene, "sensor": perspective_sensor(mi, cam, eye[1], spp)}
        linear = render(mi, scene, seed=i)
        if oidn is not None:
            linear = oidn(np.ascontiguousarray(linear, np.float32), hdr=True)
        write_image(out / name, tonemap(np.maximum(linear, 0.0), rng))
        labels.append(
            {
                "file": name,
                "vfov_deg": math.degrees(cam.vfov),
                "pitch_deg": math.degrees(cam.pitch),
                "roll_deg": math.degrees(cam.roll),
                "scene": f"render2-{kind}",
                "seed": SEED0 + i,
            }
        )
        path.write_text(json.dumps(labels, indent=1) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--render", type=Path, required=True, help="the labelled folder of photos")
    ap.add_argument("--panoramas", type=Path, help="lights the scenes (needed to render)")
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--side", type=int, default=1600)
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--caps", default="384,512,768,1024,1600")
    ap.add_argument("--detectors", default=DETECTOR, help=f"of {', '.join(DETECTORS)} ({DETECTOR})")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    detectors = args.detectors.split(",")
    if not set(detectors) <= set(DETECTORS):
        ap.error(f"--detectors: each one of {', '.join(DETECTORS)}, got {args.detectors!r}")
    try:
        caps = [int(c) for c in args.caps.split(",")]
    except ValueError:
        ap.error(f"--caps must be comma-separated whole numbers of pixels, got {args.caps!r}")
    if min(caps) < 64:
        ap.error("--caps: each long side must be at least 64 px")
    if args.panoramas is not None:
        render_photos(args.render, args.panoramas, args.n, args.side, args.spp)
    cv2.setNumThreads(1)
    calib = Calibrator.load()
    runs = [(d, c) for d in detectors for c in caps]
    errors = {run: [] for run in runs}
    times = {run: [] for run in runs}
    lines = {run: 0 for run in runs}
    network = []
    for lab in tqdm(load_labels(args.render), desc="calibrating", unit="photo"):
        img = read_rgb(args.render / lab["file"])
        truth = [lab[f"{k}_deg"] for k in ("roll", "pitch", "vfov")]
        net = calib.calibrate(img, refine=False)
        if net.pitch is None:
            continue
        network.append(angle_errors(np.degrees([net.roll, net.pitch, net.vfov]), truth))
        belief = Belief.from_distributions(net.distributions, calib.bins)
        for d, c in runs:
            t0 = time.perf_counter()
            r = refine_camera(img, belief, net.roll, net.pitch, net.vfov, work_side=c, detector=d)
            times[d, c].append(time.perf_counter() - t0)
            errors[d, c].append(angle_errors(np.degrees([r.roll, r.pitch, r.vfov]), truth))
            lines[d, c] += r.model != "network"
    med = np.median(network, 0)
    rows = {"network": {"n": len(network), "median_deg": med.tolist()}}
    print(
        "| detector | lines found at (long side) | photos | roll / pitch / vFoV | lines decide "
        "| fusion ms |"
    )
    print("|---|---|---|---|---|---|")
    print(
        f"| | (network alone) | {len(network)} | {med[0]:.2f} / {med[1]:.2f} / {med[2]:.2f} | | |"
    )
    for d, c in runs:
        med = np.median(errors[d, c], 0)
        r = rows[f"{d}@{c}"] = {
            "detector": d,
            "side": c,
            "n": len(errors[d, c]),
            "median_deg": med.tolist(),
            "lines_share": lines[d, c] / max(len(errors[d, c]), 1),
            "fusion_ms_median": 1000 * float(np.median(times[d, c])),
        }
        print(
            f"| {d} | {c} px | {r['n']} | {med[0]:.2f} / {med[1]:.2f} / {med[2]:.2f} | "
            f"{100 * r['lines_share']:.0f} % | {r['fusion_ms_median']:.1f} |"
        )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
