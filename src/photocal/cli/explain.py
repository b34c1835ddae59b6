"""``photocal explain``: where the network looks (smoothed guided backpropagation)."""

from __future__ import annotations

import sys

from ..extras import needs
from .common import IMAGE_OUTPUTS, UsageError, output_file, threads

__all__ = ["register"]


def _labelled(panel, text: str):
    """The head's name in the panel's top-left corner, light on a dark outline."""
    import cv2

    out = panel.copy()
    scale = max(0.5, panel.shape[0] / 600)
    org = (int(10 * scale), int(28 * scale))
    for colour, width in (((0, 0, 0), 4), ((255, 255, 255), 1)):
        cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour,
                    max(1, int(width * scale)), cv2.LINE_AA)  # fmt: skip
    return out


def _cmd_explain(args) -> int:
    import numpy as np

    from ..calibrator import Calibrator, check_min_side
    from ..eval.explain import HEAD_OF, focus_map, focus_overlay, guided
    from ..imageio import read_rgb, write_image
    from .common import set_threads

    if args.samples < 1:
        raise UsageError(f"--samples {args.samples} is impossible: give 1 or more")
    if args.model and not str(args.model).endswith(".safetensors"):
        raise UsageError(f"--model {args.model}: explain needs a .safetensors checkpoint "
                         "(the gradients come from the PyTorch network)")  # fmt: skip
    output_file("-o", args.output, IMAGE_OUTPUTS, inputs=(args.photo,))
    if args.npy:
        output_file("--npy", args.npy, (".npy",), inputs=(args.photo,))
    image = read_rgb(args.photo)
    check_min_side(image.shape[1], image.shape[0], args.photo, "explain")
    calib = Calibrator.load(args.model, backend="torch")  # gradients: the PyTorch network
    if args.threads:
        set_threads(args.threads)
    net = guided(calib.model)
    params = list(HEAD_OF) if args.param == "all" else [args.param]
    maps = [focus_map(calib, image, p, samples=args.samples, net=net) for p in params]
    panels = [_labelled(focus_overlay(image, m), p) for p, m in zip(params, maps)]
    gap = np.full((image.shape[0], 8, 3), 255, np.uint8)
    out = (
        panels[0]
        if len(panels) == 1
        else np.concatenate([x for p in panels for x in (p, gap)][:-1], 1)
    )
    write_image(args.output, out)
    if args.npy:
        np.save(args.npy, np.stack(maps) if len(maps) > 1 else maps[0])
    which = (
        f"the {params[0]} head"
        if len(params) == 1
        else f"the {', '.join(params)} heads, left to right"
    )
    print(f"{args.output}: focus of {which}", file=sys.stderr)
    return 0


def register(sub) -> None:
    e = sub.add_parser(
        "explain",
        help="show where the network looks (smoothed guided backpropagation)",
        description="The network's focus for one head (or all three side by side, roll, pitch, "
        "vfov from left to right): smoothed guided backpropagation of the predicted bin's "
        "logit over noisy copies of the photo, drawn over the photo in colour (inferno: dark "
        "where the head does not look, bright yellow where it looks most).",
    )
    e.add_argument("photo", metavar="PHOTO", help="the photo to explain (JPEG, PNG, ...)")
    e.add_argument("--param", choices=("roll", "pitch", "vfov", "all"), default="all",
                   help="which head (default: all)")  # fmt: skip
    e.add_argument("--samples", type=int, default=25, help="noisy copies averaged (25)")
    e.add_argument("-o", "--output", required=True, help="the overlay image (.png, .jpg)")
    e.add_argument("--npy", help="also save the map(s) as a NumPy array: (H, W) for one head, "
                   "(3, H, W) for all")  # fmt: skip
    e.add_argument("--model", help="a .safetensors checkpoint (default: the shipped model)")
    e.add_argument(
        "--threads", type=threads, default=0, help="CPU threads (0, the default: all the cores)"
    )
    e.set_defaults(func=_cmd_explain)
    needs(e, "torch")
