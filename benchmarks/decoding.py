"""Point estimates from the predicted distributions: mean or median, head by head.

For each run its checkpoint predicts the crops of the validation and test scenes of ``--data``
(the 8 real held-out scenes, network alone, as ``data_mix.py`` scores them); each of the heads
psi (roll), rho and vFoV is then decoded by its expectation (E) or its median (M), and the
median absolute roll, pitch and vFoV errors are printed for every combination (roll-rho-vFoV,
e.g. ``MEE``: roll by the median, rho and vFoV by the expectation), with the mode (argmax of
every head) for reference.

    python benchmarks/decoding.py --data dataset/ --run real=runs/real --run w64=runs/w64 \
        --out docs/eval/decoding.json
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import torch
from data_mix import checkpoint_of, parse_run, run_parser, write_results  # beside this script
from torch.utils.data import DataLoader

from photocal.camera import rho_to_pitch
from photocal.data.dataset import ShardStream, collate
from photocal.model import HEADS, load_checkpoint


def held_out_distributions(ckpt: Path, data: Path):
    """-> (bins, ``{head: (N, n) probabilities}``, ``{roll, pitch, vfov: (N,) truth}``)."""
    model, bins, pre, _ = load_checkpoint(ckpt)
    probs, truth = {k: [] for k in HEADS}, {k: [] for k in ("roll", "pitch", "vfov")}
    with torch.no_grad():
        for split in ("val", "test"):
            stream = ShardStream(data, split, pre, augment=False, shuffle=False)
            for images, labels in DataLoader(stream, batch_size=64, collate_fn=collate):
                logits = model(images)
                for k in HEADS:
                    probs[k].append(torch.softmax(logits[k], -1).numpy())
                for k in truth:
                    truth[k].extend(label[k] for label in labels)
    return (
        bins,
        {k: np.concatenate(v) for k, v in probs.items()},
        {k: np.asarray(v) for k, v in truth.items()},
    )


def decoded_errors(bins, probs, truth) -> dict[str, list[float]]:
    """Decoding -> median absolute [roll, pitch, vfov] errors in degrees."""
    point = {
        k: {
            "E": bins[k].expectation(probs[k]),
            "M": bins[k].quantile(probs[k], 0.5),
            "A": bins[k].argmax(probs[k]),
        }
        for k in HEADS
    }
    combos = ["".join(c) for c in itertools.product("EM", repeat=3)] + ["AAA"]
    out = {}
    for c in combos:
        roll, rho, vfov = (point[k][d] for k, d in zip(HEADS, c, strict=True))
        est = {"roll": roll, "pitch": rho_to_pitch(rho, vfov), "vfov": vfov}
        out[c] = [
            round(float(np.median(np.degrees(np.abs(est[k] - truth[k])))), 3)
            for k in ("roll", "pitch", "vfov")
        ]
    return out


def main(argv=None) -> int:
    ap = run_parser(__doc__)
    args = ap.parse_args(argv)
    results = {}
    for item in args.run:
        name, path = parse_run(ap, item)
        results[name] = decoded_errors(*held_out_distributions(checkpoint_of(path), args.data))
        for combo, errs in results[name].items():
            print(
                f"{name:>10} {combo}: roll {errs[0]:.2f} pitch {errs[1]:.2f} vfov "
                f"{errs[2]:.2f} sum {sum(errs):.2f}",
                flush=True,
            )
    write_results(args.out, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
