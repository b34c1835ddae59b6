"""Light from the photo against the default sky, on crops of panoramas the network did not train on.

    python benchmarks/lighting.py --panoramas panoramas/ --labels testset/ [--crops 24]

Each crop (320x240, a split's camera, a random yaw) of a panorama gets an object inserted three
ways: lit by the panorama itself at the crop's own exposure (the truth: the object as it would
have been photographed with the scene), by the environment made from the crop (``--light
photo``) and by the built-in sky (``--light sky``, its exposure matched to the ground). Against
the true-light composite, over the pixels any of them changes (object and shadow): the mean
absolute error in linear light, and the angle between the shadows' directions where both cast
one. Prints a Markdown table and the medians; ``--gallery DIR`` writes before/after images.
Choices are made with ``--labels valset/`` (validation scenes), reported on the test split.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from photocal.apps.insert import ground_point, insert_object
from photocal.apps.lighting import GROUND_ALBEDO, environment_from_photo, shadow_direction
from photocal.apps.meshes import load_mesh
from photocal.camera import Camera
from photocal.colour import display_decode, display_encode
from photocal.imageio import write_image
from photocal.panorama import crop_from_panorama, load_panorama

W, H = 320, 240


def _linear(img):
    return display_decode(img.astype(np.float32) / 255.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--panoramas", type=Path, required=True)
    ap.add_argument(
        "--labels", type=Path, required=True, help="crops of a split: valset/ or testset/"
    )
    ap.add_argument("--crops", type=int, default=24)
    ap.add_argument("--spp", type=int, default=32)
    ap.add_argument("--gallery", type=Path)
    ap.add_argument("--sun-ratio", type=float, default=1.0, help="environment_from_photo's")
    ap.add_argument("--ground-albedo", type=float, default=GROUND_ALBEDO, help="the same")
    args = ap.parse_args()
    files = {r["scene"]: r["file"] for r in
             json.loads((args.panoramas / "manifest.json").read_text())["panoramas"]}  # fmt: skip
    labels = json.loads((args.labels / "labels.json").read_text())
    scenes = sorted({r["scene"] for r in labels} & set(files))
    rng = np.random.default_rng(0)
    mesh = load_mesh("cylinder", height=1.2)
    rows = []
    print("| crop | scene | light found | MAE photo | MAE sky | photo / sky | shadow ° photo "
          "| shadow ° sky |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    k = 0
    while len(rows) < args.crops and k < 10 * args.crops:
        scene = scenes[k % len(scenes)]
        k += 1
        pool = [r for r in labels if r["scene"] == scene]
        lab = pool[int(rng.integers(len(pool)))]
        cam = Camera.from_vfov(W, H, *(math.radians(lab[key]) for key in
                                       ("vfov_deg", "pitch_deg", "roll_deg")))  # fmt: skip
        at = (W * float(rng.uniform(0.35, 0.65)), H * 0.82)
        try:
            ground_point(cam, *at, 1.6)
        except ValueError:
            continue
        pano = load_panorama(args.panoramas / files[scene])
        yaw = float(rng.uniform(-math.pi, math.pi))
        exposure = 0.18 / max(float(np.median(pano.image)), 1e-6)
        lin = crop_from_panorama(pano, cam, yaw)[..., :3] * exposure
        photo = (np.clip(display_encode(lin), 0, 1) * 255 + 0.5).astype(np.uint8)
        found = environment_from_photo(photo, cam, sun_ratio=args.sun_ratio, ground_at=at,
                                       ground_albedo=args.ground_albedo)  # fmt: skip
        common = {"spp": args.spp, "seed": k}
        truth = insert_object(photo, cam, at, mesh, envmap=pano.image[..., :3] * exposure,
                              envmap_yaw=yaw, match_exposure=False, **common)  # fmt: skip
        mine = insert_object(photo, cam, at, mesh, envmap=found.envmap, match_exposure=False,
                             **common)  # fmt: skip
        sky = insert_object(photo, cam, at, mesh, **common)
        t = _linear(truth.image)
        changed = np.zeros((H, W), bool)
        for r in (truth, mine, sky):
            changed |= np.abs(r.image.astype(int) - photo).max(-1) > 2
        mae = {n: float(np.abs(_linear(r.image) - t)[changed].mean())
               for n, r in (("photo", mine), ("sky", sky))}  # fmt: skip
        st = shadow_direction(photo, truth)
        ang = {}
        for n, r in (("photo", mine), ("sky", sky)):
            s = shadow_direction(photo, r)
            ang[n] = abs((s[0] - st[0] + 180) % 360 - 180) if s and st else float("nan")
        rows.append({"scene": scene, "light": found.light is not None,
                     **{f"mae_{n}": v for n, v in mae.items()},
                     **{f"shadow_{n}": v for n, v in ang.items()}})  # fmt: skip
        print(f"| {len(rows)} | {scene} | {'yes' if found.light is not None else 'no'} | "
              f"{100 * mae['photo']:.2f} | {100 * mae['sky']:.2f} | "
              f"{mae['photo'] / max(mae['sky'], 1e-9):.2f} | {ang['photo']:.0f} | "
              f"{ang['sky']:.0f} |")  # fmt: skip
        if args.gallery and len(rows) <= 4:
            args.gallery.mkdir(parents=True, exist_ok=True)
            strip = np.concatenate([photo, truth.image, mine.image, sky.image], 1)
            write_image(args.gallery / f"lighting_{len(rows)}_{scene}.jpg", strip)
    ratio = [r["mae_photo"] / max(r["mae_sky"], 1e-9) for r in rows]
    print(f"\n{len(rows)} crops of {len(scenes)} scenes ({args.labels}), {args.spp} spp")
    med = {n: 100 * np.median([r[f"mae_{n}"] for r in rows]) for n in ("photo", "sky")}
    print(f"median MAE (x100, linear): photo {med['photo']:.2f}, sky {med['sky']:.2f}; "
          f"median photo / sky {np.median(ratio):.2f}; photo better on "
          f"{sum(x < 1 for x in ratio)} of {len(rows)}")  # fmt: skip
    for n in ("photo", "sky"):
        a = np.array([r[f"shadow_{n}"] for r in rows])
        print(f"shadow direction error, {n}: median {np.nanmedian(a):.0f}° over "
              f"{np.isfinite(a).sum()} crops")  # fmt: skip


if __name__ == "__main__":
    main()
