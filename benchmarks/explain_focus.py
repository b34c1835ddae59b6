"""Where the network looks, measured (the paper's "Feature analysis" claim) and timed.

    python benchmarks/explain_focus.py --folder testset/ [--per-scene 10] [--samples 25] \
        [--gallery docs/gallery/]
    python benchmarks/explain_focus.py --rendered 24 --panoramas panoramas/ [--crops-per-scene 6]
    python benchmarks/explain_focus.py --drawings

For crops of a labelled folder (``--per-scene`` of each scene), the smoothed guided
backpropagation map of each head (``photocal.eval.explain``) against the line segments LSD finds
(``photocal.lines.detect_segments``): the share of the map's mass within 3 px of a segment and the
share of pixels there (their ratio: 1 = no preference for lines), by head and by scene. Then the
time of one ``focus_map`` on a 640-px photo with 25 samples. ``--gallery`` also writes the
roll head's map over the two crops with the most segments and the two with the fewest
(``focus_lines_N.jpg``, ``focus_few_N.jpg``).

``--rendered N`` instead renders N new outdoor scenes of the second scene generator (seeds no
training set uses) with their sky masks — the renderer's own record of which rays hit nothing —
and cuts Table 1 crops from them: the share of each head's mass within 3 px of the sky/ground
boundary against the share of pixels there, and the same near segments, for the crops with
more and with fewer segments than the median.

``--drawings``: the roll head on line drawings of a Manhattan world (the tests' helper), 20, 8
and 4 lines, 4 drawings each: the same ratio for lines where nothing else is in the image.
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
from photocal.data.labels import load_labels
from photocal.eval.explain import HEAD_OF, focus_map, guided
from photocal.imageio import read_rgb
from photocal.lines import detect_segments


def near_segments(image: np.ndarray, px: int = 3) -> np.ndarray:
    mask = np.zeros(image.shape[:2], np.uint8)
    segments, _ = detect_segments(image)
    for x0, y0, x1, y1 in segments:
        cv2.line(mask, (round(x0), round(y0)), (round(x1), round(y1)), 1, 1)
    return cv2.dilate(mask, np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0


def near_boundary(sky: np.ndarray, px: int = 3) -> np.ndarray:
    """Pixels within ``px`` of the boundary between sky (True) and the rest."""
    kernel = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    sky = sky.astype(np.uint8)
    return (cv2.dilate(sky, kernel) > 0) & (cv2.dilate(1 - sky, kernel) > 0)


def share(focus: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(share of the map's mass in ``mask``, share of the pixels there)."""
    return float(focus[mask].sum() / focus.sum()), float(mask.mean())


def rendered_scenes(calib, net, args) -> None:
    from photocal.camera import Camera
    from photocal.data.augment import tonemap
    from photocal.data.render import (
        GENERATORS,
        render_panorama,
        render_sky_mask,
        training_skies,
    )
    from photocal.data.sampling import sample_cameras
    from photocal.panorama import Panorama, crop_from_panorama

    skies = training_skies(args.panoramas)
    rng = np.random.default_rng(7)
    found = []  # per crop: (share of pixels near segments, {head: (skyline, segments)})
    scenes = 0
    seed = 7_000_000  # training sets render seeds below 100000 * their --seed
    while scenes < args.rendered:
        seed += 1
        scene, eye, kind, _ = GENERATORS[2](seed, skies)
        if kind in ("room", "corridor", "hall"):
            continue  # no sky
        pano = Panorama(render_panorama(scene, eye, 1024, 16, seed=seed), hdr=True)
        sky = Panorama(render_sky_mask(scene, eye, 1024)[..., None])
        scenes += 1
        cams = sample_cameras(200, rng)
        made = 0
        for vfov, pitch, roll, aspect in zip(cams["vfov"], cams["pitch"], cams["roll"],
                                             cams["aspect"]):  # fmt: skip
            if made == args.crops_per_scene:
                break
            if not (np.radians(25) < vfov < np.radians(85)) or abs(roll) > np.radians(45):
                continue
            cam = Camera.from_vfov(int(round(360 * aspect)), 360, vfov, pitch, roll)
            yaw = float(rng.uniform(-np.pi, np.pi))
            mask = crop_from_panorama(sky, cam, yaw)[..., 0] > 0.5
            if not 0.05 < mask.mean() < 0.95:
                continue  # no boundary to look at
            img = tonemap(crop_from_panorama(pano, cam, yaw), rng)
            boundary, near = near_boundary(mask), near_segments(img)
            maps = {p: focus_map(calib, img, p, samples=args.samples, net=net) for p in HEAD_OF}
            found.append(
                (near.mean(), {p: (share(f, boundary), share(f, near)) for p, f in maps.items()})
            )
            made += 1
    split = float(np.median([n for n, _ in found]))
    print(f"{scenes} rendered outdoor scenes, {len(found)} crops with sky and ground; "
          f"median share of pixels within 3 px of a segment {100 * split:.1f} %")  # fmt: skip
    print("| crops | head | n | mass near the skyline | pixels there | ratio | "
          "mass near segments | pixels there | ratio |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for param in HEAD_OF:
        for name, pick in (
            ("more segments", lambda n: n >= split),
            ("fewer segments", lambda n: n < split),
            ("all", lambda n: True),
        ):
            got = np.array([h[param] for n, h in found if pick(n)])  # (crops, 2, 2)
            if len(got):
                (sm, sp), (lm, lp) = got.mean(0)
                print(f"| {name} | {param} | {len(got)} | {sm:.3f} | {sp:.3f} | {sm / sp:.2f} | "
                      f"{lm:.3f} | {lp:.3f} | {lm / lp:.2f} |")  # fmt: skip


def line_drawings(calib, net, args) -> None:
    import math
    import sys

    sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
    from manhattan import manhattan_image

    from photocal.camera import Camera

    cam = Camera.from_vfov(480, 360, math.radians(55), math.radians(5), math.radians(8))
    print("| lines drawn | focus mass near them | pixels near them | ratio |")
    print("|---|---|---|---|")
    for n in (20, 8, 4):
        got = []
        for seed in range(4):
            img = manhattan_image(cam, seed=seed, n=n)
            near = cv2.dilate((img.min(-1) < 150).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
            got.append(share(focus_map(calib, img, "roll", samples=args.samples, net=net), near))
        mass, pixels = np.mean(got, 0)
        print(f"| {n} | {mass:.3f} | {pixels:.3f} | {mass / pixels:.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", type=Path)
    ap.add_argument("--per-scene", type=int, default=10)
    ap.add_argument("--samples", type=int, default=25)
    ap.add_argument("--gallery", type=Path)
    ap.add_argument("--rendered", type=int, help="outdoor scenes to render (needs --panoramas)")
    ap.add_argument("--panoramas", type=Path, help="the panoramas that light rendered scenes")
    ap.add_argument("--crops-per-scene", type=int, default=6)
    ap.add_argument("--drawings", action="store_true", help="line drawings instead")
    args = ap.parse_args()
    if sum(x is not None for x in (args.folder, args.rendered)) + args.drawings != 1:
        ap.error("give one of --folder, --rendered, --drawings")
    if args.rendered is not None and (args.rendered < 1 or args.panoramas is None):
        ap.error("--rendered needs a number of scenes (at least 1) and --panoramas")
    calib = Calibrator.load(backend="torch")  # gradients: the PyTorch network
    net = guided(calib.model)
    if args.rendered is not None:
        rendered_scenes(calib, net, args)
        return
    if args.drawings:
        line_drawings(calib, net, args)
        return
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
                rows[scene, param].append(share(f, near))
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
            for i, (pixels, file, f) in enumerate(picks, 1):
                img = read_rgb(args.folder / file)
                write_image(args.gallery / f"focus_{name}_{i}.jpg", focus_overlay(img, f))
                print(f"focus_{name}_{i}.jpg: {file}, {100 * pixels:.1f} % of pixels near segments")
    photo = read_rgb(example_photo_path())
    photo = cv2.resize(photo, (640, 480), interpolation=cv2.INTER_AREA)
    t0 = time.perf_counter()
    focus_map(calib, photo, "roll", samples=25, net=net)
    print(f"focus_map, 640x480 photo, 25 samples, one head: {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
