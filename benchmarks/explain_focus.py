"""Where the network looks, measured (the paper's "Feature analysis" claim) and timed.

    python benchmarks/explain_focus.py --folder testset/ [--per-scene 10] [--samples 25] \
        [--gallery docs/gallery/]

For crops of a labelled folder (``--per-scene`` of each scene), the smoothed guided
backpropagation map of each head (``photocal.eval.explain``) against the line segments LSD finds
(``photocal.lines.detect_segments``): the share of the map's mass within 3 px of a segment and the
share of pixels there (their ratio: 1 = no preference for lines), by head and by scene. Then the
time of one ``focus_map`` on a 640-px photo with 25 samples. ``--gallery`` also writes the
roll head's map over the two crops with the most segments and the two with the fewest
(``focus_lines_N.jpg``, ``focus_few_N.jpg``).
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

from photocal import Calibrator
from photocal.calibrator import example_photo_path
from photocal.eval.explain import HEAD_OF, focus_map, guided
from photocal.eval.labels import load_labels
from photocal.imageio import read_rgb
from photocal.lines import detect_segments


def near_segments(image: np.ndarray, px: int = 3) -> np.ndarray:
    mask = np.zeros(image.shape[:2], np.uint8)
    segments, _ = detect_segments(image)
    for x0, y0, x1, y1 in segments:
        cv2.line(mask, (round(x0), round(y0)), (round(x1), round(y1)), 1, 1)
    return cv2.dilate(mask, np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", type=Path, required=True)
    ap.add_argument("--per-scene", type=int, default=10)
    ap.add_argument("--samples", type=int, default=25)
    ap.add_argument("--gallery", type=Path)
    args = ap.parse_args()
    calib = Calibrator.load()
    net = guided(calib.model)
    by_scene = defaultdict(list)
    for lab in load_labels(args.folder):
        if len(by_scene[lab.get("scene", "")]) < args.per_scene:
            by_scene[lab.get("scene", "")].append(lab)
    rows = defaultdict(list)  # (scene, head) -> [(mass share, pixel share)]
    seen = []  # (pixel share near segments, file, roll map)
    for scene, labs in sorted(by_scene.items()):
        for lab in labs:
            img = read_rgb(args.folder / lab["file"])
            near = near_segments(img)
            if not near.any():
                continue
            for param in HEAD_OF:
                f = focus_map(calib, img, param, samples=args.samples, net=net)
                rows[scene, param].append((f[near].sum() / f.sum(), near.mean()))
                if param == "roll":
                    seen.append((near.mean(), lab["file"], f))
    print("| scene | head | crops | focus mass near segments | pixels near segments | ratio |")
    print("|---|---|---|---|---|---|")
    for param in HEAD_OF:
        for scene in [*sorted(by_scene), "all"]:
            pairs = [p for (s, h), v in rows.items() if h == param and scene in (s, "all")
                     for p in v]  # fmt: skip
            if not pairs:
                continue
            mass, pixels = np.mean(pairs, 0)
            print(f"| {scene} | {param} | {len(pairs)} | {mass:.3f} | {pixels:.3f} | "
                  f"{mass / pixels:.2f} |")  # fmt: skip
    if args.gallery:
        from photocal.eval.explain import focus_overlay
        from photocal.imageio import write_image

        args.gallery.mkdir(parents=True, exist_ok=True)
        seen.sort(key=lambda t: t[0])
        for name, picks in (("few", seen[:2]), ("lines", seen[-2:][::-1])):
            for i, (share, file, f) in enumerate(picks, 1):
                img = read_rgb(args.folder / file)
                write_image(args.gallery / f"focus_{name}_{i}.jpg", focus_overlay(img, f))
                print(f"focus_{name}_{i}.jpg: {file}, {100 * share:.1f} % of pixels near segments")
    photo = read_rgb(example_photo_path())
    photo = cv2.resize(photo, (640, 480), interpolation=cv2.INTER_AREA)
    t0 = time.perf_counter()
    focus_map(calib, photo, "roll", samples=25, net=net)
    print(f"focus_map, 640x480 photo, 25 samples, one head: {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
