"""A camera fitted to the predicted perspective field, against the heads, on held-out crops.

For a run trained with ``field_weight`` > 0: its last weights (the weight average when the run
kept one) with the field head kept in ``last.pt`` predict, for each of the 8 held-out scenes'
crops of ``--data``, the three heads' distributions and the 3x3 perspective field (latitude and
up vector per cell). The field is decoded as Perspective Fields decodes its own: the pitch, roll
and vFoV whose field matches the prediction best (robust least squares from the heads'
estimate). Both decodings' median errors are printed and, with ``--out``, written as JSON.

    python benchmarks/field_fit.py --data dataset/ --run runs/field --out field_fit.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from data_mix import write_results  # beside this script
from scipy.optimize import least_squares
from torch.utils.data import DataLoader

from photocal.bins import default_bins
from photocal.data.dataset import ShardStream, collate, field_targets
from photocal.decode import decode_distributions
from photocal.model import HEADS, CalibrationNet, make_field_head
from photocal.preprocess import Preprocess

KEYS = ("roll", "pitch", "vfov")


def load_run(run: Path) -> tuple[CalibrationNet, torch.nn.Conv2d, Preprocess]:
    cfg = json.loads((run / "config.json").read_text())
    ck = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    if "field_head" not in ck:
        raise SystemExit(f"{run}: not trained with field_weight > 0 (no field head in last.pt)")
    model = CalibrationNet(cfg["backbone"], head="spatial")
    if "ema" in ck:
        model.load_state_dict(
            {k.removeprefix("module."): v for k, v in ck["ema"].items() if k.startswith("module.")}
        )
    else:
        model.load_state_dict(ck["model"])
    field = make_field_head()
    field.load_state_dict(ck["field_head"])
    return model.eval(), field.eval(), Preprocess(cfg["input_size"], cfg["effective_height"])


def fit_camera(label: dict, start: dict, predicted: np.ndarray, input_size: int) -> dict:
    """The camera whose :func:`field_targets` come closest to ``predicted`` (3, 3, 3)."""
    w, h = label["width"], label["height"]

    def residual(p):
        cam = dict(zip(("pitch", "roll", "vfov"), p, strict=True))
        return (field_targets(cam, w, h, input_size) - predicted).ravel()

    r = least_squares(
        residual,
        [start["pitch"], start["roll"], start["vfov"]],
        bounds=([-1.5, -1.5, 0.2], [1.5, 1.5, 2.5]),
        loss="soft_l1",
        f_scale=0.1,
    )
    return dict(zip(("pitch", "roll", "vfov"), r.x, strict=True))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, type=Path, help="a built dataset (its val/test)")
    ap.add_argument("--run", required=True, type=Path, help="a run folder trained with a field")
    ap.add_argument("--out", type=Path, help="write the figures as JSON here too")
    args = ap.parse_args(argv)
    model, field, pre = load_run(args.run)
    bins = default_bins()
    errors = {"heads": {k: [] for k in KEYS}, "field": {k: [] for k in KEYS}}
    latitude = []
    with torch.no_grad():
        for split in ("val", "test"):
            stream = ShardStream(args.data, split, pre, augment=False, shuffle=False, field=True)
            for images, labels in DataLoader(stream, batch_size=64, collate_fn=collate):
                f = model.feature_map(images)
                logits = model.heads_from(f)
                est = decode_distributions(
                    {k: torch.softmax(logits[k], -1).numpy() for k in HEADS}, bins
                )
                for i, (label, pred) in enumerate(zip(labels, field(f).numpy(), strict=True)):
                    start = {k: float(est[k][i]) for k in KEYS}
                    fitted = fit_camera(label, start, pred, pre.input_size)
                    latitude.append(np.degrees(np.abs(label["field"][0] - pred[0]).mean()))
                    for k in KEYS:
                        errors["heads"][k].append(np.degrees(abs(start[k] - label[k])))
                        errors["field"][k].append(np.degrees(abs(fitted[k] - label[k])))
    out = {
        "run": str(args.run),
        "n": len(latitude),
        "field_latitude_error_median_deg": round(float(np.median(latitude)), 2),
    }
    for how, errs in errors.items():
        out[how] = {f"{k}_median_deg": round(float(np.median(v)), 2) for k, v in errs.items()}
        print(
            f"{how:>6}: roll {out[how]['roll_median_deg']:.2f} pitch "
            f"{out[how]['pitch_median_deg']:.2f} vfov {out[how]['vfov_median_deg']:.2f} deg "
            f"(median, {out['n']} held-out crops)"
        )
    print(
        f"field latitude error per cell (median over crops of the mean): "
        f"{out['field_latitude_error_median_deg']:.2f} deg"
    )
    write_results(args.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
