"""``photocal train``."""

from __future__ import annotations

import sys
from pathlib import Path

from ..extras import needs
from .common import UsageError, finite

__all__ = ["register"]


def _cmd_train(args) -> int:
    from ..training.train import resolve_config, train

    try:  # a bad key, value, backbone or head on the command line is a usage error
        cfg = resolve_config(
            args.set or [],
            args.config,
            data=args.data,
            out=args.out,
            backbone=args.backbone,
            epochs=args.epochs,
            pretrained=False if args.no_pretrained else None,
            max_minutes=args.max_minutes,
            device=args.device,
            amp=True if args.amp else None,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    best = train(cfg, progress=not args.quiet)
    if best:
        print(
            f"best validation: roll {best['roll_median_deg']:.2f}, pitch "
            f"{best['pitch_median_deg']:.2f}, vfov {best['vfov_median_deg']:.2f} deg (median) "
            f"-> {Path(cfg.out) / 'best.safetensors'}",
            file=sys.stderr,
        )
    return 0


def register(sub) -> None:
    t = sub.add_parser(
        "train",
        help="train the calibration network",
        description="Train the calibration network, or resume a run. On several processes "
        "(data-parallel, one per GPU or CPU share): torchrun --nproc-per-node N -m photocal.cli "
        "train ...; the batch size stays the global batch.",
    )
    t.add_argument("--data", help="dataset folder (data build)")
    t.add_argument("--out", help="run folder (resumes if it holds a run)")
    t.add_argument("--config", help="JSON config file")
    t.add_argument(
        "--backbone",
        help="efficientnet-lite0 (default), efficientnet-lite1, "
        "efficientnet-lite2 (the shipped model's) or densenet121",
    )
    t.add_argument("--epochs", type=int)
    t.add_argument("--no-pretrained", action="store_true", help="random initialisation")
    t.add_argument("--max-minutes", type=finite, help="stop resumably after this long")
    t.add_argument(
        "--device",
        help="auto (default: a CUDA GPU where there is one), cpu, cuda or cuda:N; "
        "under torchrun, cuda is each process's own GPU",
    )
    t.add_argument("--amp", action="store_true", help="mixed precision (bfloat16 or float16)")
    t.add_argument("--set", nargs="*", metavar="KEY=VALUE", help="config overrides")
    t.add_argument("-q", "--quiet", action="store_true")
    t.set_defaults(func=_cmd_train)
    needs(t, "torch")
