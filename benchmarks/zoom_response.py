"""Does a run's vFoV read the view's geometry? Its response to zooming in, on held-out crops.

A centred crop of ``scale`` s of a photo is the same view through a longer lens:
``tan(vfov'/2) = s tan(vfov/2)``, pitch and roll unchanged. For each run, every held-out crop
(the validation and test scenes of ``--data``, as ``data_mix.py`` scores them, network alone) is
predicted whole and at its centre 0.8 and 0.64, and the median of
``log(tan(vfov'/2) / tan(vfov/2)) / log(s)`` over the crops is printed: 1 for a network that
follows the zoom as geometry says, 0 for one whose vFoV ignores it. Also printed, per run, the
held-out median vFoV error and the rank correlation of predicted and true vFoV, and, for the
data, the median error of always answering the training crops' median vFoV (the floor that
knowing nothing about the photo reaches).

    python benchmarks/zoom_response.py --data dataset/ --run real=runs/real --run w64=runs/w64 \
        --out docs/eval/zoom_response.json
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from data_mix import checkpoint_of, parse_run, run_parser, write_results  # beside this script
from scipy.stats import spearmanr

from photocal.data.augment import zoom_crop
from photocal.data.build import iter_shard, list_shards
from photocal.model import load_checkpoint
from photocal.preprocess import letterbox, to_tensor_layout

SCALES = (0.8, 0.64)


def held_out_crops(data: Path) -> tuple[list[np.ndarray], np.ndarray]:
    images, vfov = [], []
    for split in ("val", "test"):
        for shard in list_shards(data, split):
            for image, label in iter_shard(shard):
                images.append(image)
                vfov.append(label["vfov"])
    return images, np.asarray(vfov)


def constant_floor(data: Path, held_vfov: np.ndarray) -> dict:
    """Median error of answering the training crops' median vFoV for every held-out crop."""
    train = np.asarray(
        [
            label["vfov"]
            for shard in list_shards(data, "train")
            for _, label in iter_shard(shard, decode=False)
        ]
    )
    median = float(np.median(train))
    return {
        "train_median_vfov_deg": round(float(np.degrees(median)), 2),
        "vfov_median_err_deg": round(float(np.degrees(np.median(np.abs(held_vfov - median)))), 3),
    }


def centre(image: np.ndarray, scale: float) -> tuple[np.ndarray, float]:
    """The centred ``scale`` of a crop (as the zoom augmentation cuts it) and the kept share."""
    zoomed, _ = zoom_crop(image, {"vfov": 1.0, "rho": 0.0}, scale, np.inf, 0.0, min_height=1)
    return zoomed, zoomed.shape[0] / image.shape[0]


def predicted_vfov(loaded, images: list[np.ndarray]) -> np.ndarray:
    """vFoV (expectation) of each image, ``loaded`` as :func:`load_checkpoint` returns it."""
    model, bins, pre, _ = loaded
    x = torch.from_numpy(
        np.stack(
            [to_tensor_layout(letterbox(im, pre.input_size), pre.mean, pre.std) for im in images]
        )
    )
    with torch.no_grad():
        probs = [
            torch.softmax(model(x[i : i + 64])["vfov"], -1).numpy() for i in range(0, len(x), 64)
        ]
    return bins["vfov"].expectation(np.concatenate(probs))


def zoom_response(ckpt: Path, images: list[np.ndarray], truth: np.ndarray) -> dict:
    loaded = load_checkpoint(ckpt)
    whole = predicted_vfov(loaded, images)
    out = {
        "vfov_median_err_deg": round(float(np.degrees(np.median(np.abs(whole - truth)))), 3),
        "vfov_rank_correlation": round(float(spearmanr(whole, truth).statistic), 3),
    }
    for s in SCALES:
        crops, kept = zip(*(centre(im, s) for im in images), strict=True)
        zoomed = predicted_vfov(loaded, list(crops))
        ratio = np.log(np.tan(zoomed / 2) / np.tan(whole / 2)) / np.log(np.asarray(kept))
        out[f"response_at_{s}"] = round(float(np.median(ratio)), 3)
    return out


def main(argv=None) -> int:
    ap = run_parser(__doc__)
    args = ap.parse_args(argv)
    runs = [parse_run(ap, item) for item in args.run]
    images, truth = held_out_crops(args.data)
    results = {"constant": constant_floor(args.data, truth)}
    print(
        f"  constant {results['constant']['train_median_vfov_deg']:.1f} deg: vfov "
        f"{results['constant']['vfov_median_err_deg']:.2f} ({len(images)} held-out crops)",
        flush=True,
    )
    for name, path in runs:
        r = results[name] = zoom_response(checkpoint_of(path), images, truth)
        print(
            f"{name:>10}: vfov {r['vfov_median_err_deg']:.2f}, rank correlation "
            f"{r['vfov_rank_correlation']:.2f}, zoom response "
            + ", ".join(f"{r[f'response_at_{s}']:.2f} at {s}" for s in SCALES),
            flush=True,
        )
    write_results(args.out, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
