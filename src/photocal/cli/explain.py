"""``photocal explain``: where the network looks (smoothed guided backpropagation)."""

from __future__ import annotations

import sys

from ..extras import needs
from .common import UsageError

__all__ = ["register"]


def _cmd_explain(args) -> int:
    import numpy as np

    from ..calibrator import Calibrator
    from ..eval.explain import HEAD_OF, focus_map, focus_overlay, guided
    from ..imageio import read_rgb, write_image

    if args.samples < 1:
        raise UsageError(f"--samples {args.samples} is impossible: give 1 or more")
    if args.model and not str(args.model).endswith(".safetensors"):
        raise UsageError(f"--model {args.model}: explain needs a .safetensors checkpoint "
                         "(the gradients come from the PyTorch network)")  # fmt: skip
    image = read_rgb(args.photo)
    calib = Calibrator.load(args.model, backend="torch")  # gradients: the PyTorch network
    net = guided(calib.model)
    params = list(HEAD_OF) if args.param == "all" else [args.param]
    maps = [focus_map(calib, image, p, samples=args.samples, net=net) for p in params]
    panels = [focus_overlay(image, m) for m in maps]
    gap = np.full((image.shape[0], 8, 3), 255, np.uint8)
    out = (
        panels[0]
        if len(panels) == 1
        else np.concatenate([x for p in panels for x in (p, gap)][:-1], 1)
    )
    write_image(args.output, out)
    if args.npy:
        np.save(args.npy, np.stack(maps) if len(maps) > 1 else maps[0])
    print(f"{args.output}: focus of the {', '.join(params)} head(s)", file=sys.stderr)
    return 0


def register(sub) -> None:
    e = sub.add_parser(
        "explain",
        help="show where the network looks (smoothed guided backpropagation)",
        description="The network's focus for one head (or all three side by side): smoothed "
        "guided backpropagation of the predicted bin's logit over noisy copies of the photo, "
        "drawn over the photo in colour.",
    )
    e.add_argument("photo", metavar="PHOTO")
    e.add_argument("--param", choices=("roll", "pitch", "vfov", "all"), default="all")
    e.add_argument("--samples", type=int, default=25, help="noisy copies averaged (25)")
    e.add_argument("-o", "--output", required=True, help="the overlay image (.png, .jpg)")
    e.add_argument("--npy", help="also save the map(s) as a NumPy array (params, H, W)")
    e.add_argument("--model", help="a .safetensors checkpoint (default: the shipped model)")
    e.set_defaults(func=_cmd_explain)
    needs(e, "torch")
