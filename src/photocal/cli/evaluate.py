"""``photocal evaluate`` and ``photocal perceptual``."""

from __future__ import annotations

import math
import sys
from pathlib import Path

from ..extras import require
from .common import UsageError, triple

__all__ = ["register"]


def _provenance(model: str | None, argv: list[str]) -> dict:
    """What produced a report: photocal's version, the checkpoint and its digest, the date and
    the command line."""
    import datetime
    import shlex

    from .. import __version__
    from ..calibrator import model_file
    from ..registry import sha256_file

    path = model_file(model)
    digest = sha256_file(path) if path.is_file() else "missing"
    return {
        "photocal": __version__,
        "model": str(path) if model else "shipped default",
        "model_sha256": digest,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": shlex.join(["photocal", *argv]),
    }


def _cmd_evaluate(args) -> int:
    from ..data.labels import load_labels
    from ..eval.evaluate import PARAMS, evaluate
    from ..eval.methods import available_methods, make_method

    names = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not names:
        raise UsageError("--methods names no method")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise UsageError(f"--methods names {', '.join(twice)} twice: give each method once")
    known = available_methods()
    for name in names:
        if name not in known:
            raise UsageError(
                f"--methods: unknown method {name!r} (available: {', '.join(sorted(known))})"
            )
    if not args.no_plots:
        require("eval", "plotting in photocal evaluate (--no-plots skips it)")

    load_labels(args.folder, ignore=args.out)  # a bad folder fails before any model loads
    measure = None
    if args.measure:
        from ..perceptual import load_measure

        measure = load_measure(args.measure)
    methods = [make_method(n, model=args.model, constant=args.constant) for n in names]
    summary = evaluate(
        args.folder,
        methods,
        args.out,
        plots=not args.no_plots,
        progress=not args.quiet,
        provenance=_provenance(args.model, args.argv),
        measure=measure,
    )
    print(
        f"{'method':<12} {'n':>5} {'fail':>5} "
        + " ".join(f"{k + ' med':>10} {'AUC@5':>6}" for k in PARAMS)
        + f" {'horizon AUC':>12}"
    )
    for name, s in summary["methods"].items():
        cells = " ".join(
            f"{(s[k]['median'] if s[k]['median'] is not None else float('nan')):>10.2f} "
            f"{s[k]['auc'][1]:>6.1f}"
            for k in PARAMS
        )
        print(f"{name:<12} {s['n']:>5} {s['failures']:>5} {cells} {s['horizon']['auc'][0]:>12.1f}")
    for bad in summary["skipped"]:
        print(f"photocal: error: {bad['error']}; skipped", file=sys.stderr)
    print(f"report: {Path(args.out) / 'report.md'}", file=sys.stderr)
    return 1 if summary["skipped"] else 0


def _cmd_perceptual(args) -> int:
    import json

    from ..camera import check_camera
    from ..perceptual import default_measure, load_measure, perceptual_sensitivity

    for flag, cam in (("--truth", args.truth), ("--estimate", args.estimate)):
        try:
            check_camera(*(math.radians(v) for v in cam))
        except ValueError as exc:
            given = f"{flag} {','.join(f'{v:g}' for v in cam)} (VFOV,PITCH,ROLL)"
            raise UsageError(f"{given}: {exc}") from None
    measure = load_measure(args.measure) if args.measure else default_measure()
    s = perceptual_sensitivity(args.truth, args.estimate, measure)
    print(
        json.dumps(
            {
                "sensitivity": round(s, 2),
                "truth": dict(zip(("vfov_deg", "pitch_deg", "roll_deg"), args.truth)),
                "estimate": dict(zip(("vfov_deg", "pitch_deg", "roll_deg"), args.estimate)),
                "measure": measure.source,
            }
        )
    )
    return 0


def register(sub) -> None:
    ev = sub.add_parser("evaluate", help="score calibration methods on a labelled folder")
    ev.add_argument("folder", help="images plus labels.json (docs/CONVENTIONS.md)")
    ev.add_argument(
        "--methods",
        default="photocal,photocal-raw,constant,vp",
        help="comma-separated methods (photocal,photocal-raw,constant,vp)",
    )
    ev.add_argument("--out", required=True, help="report folder (predictions are cached there)")
    ev.add_argument("--model", help="checkpoint for the photocal and constant methods")
    ev.add_argument(
        "--constant",
        type=triple,
        metavar="VFOV,PITCH,ROLL",
        help="the constant method's camera in degrees (default: the model's training-set mean)",
    )
    ev.add_argument(
        "--measure",
        metavar="FILE.json",
        help="the perceptual measure (default: the shipped one; 'study analyse' fits one)",
    )
    ev.add_argument("--no-plots", action="store_true")
    ev.add_argument("-q", "--quiet", action="store_true")
    ev.set_defaults(func=_cmd_evaluate)

    pc = sub.add_parser("perceptual", help="how noticeable a calibration error is (percent)")
    pc.add_argument(
        "--truth",
        type=triple,
        required=True,
        metavar="VFOV,PITCH,ROLL",
        help="the true camera, degrees",
    )
    pc.add_argument(
        "--estimate",
        type=triple,
        required=True,
        metavar="VFOV,PITCH,ROLL",
        help="the estimated camera, degrees",
    )
    pc.add_argument(
        "--measure",
        metavar="FILE.json",
        help="a measure fitted to a study's votes ('photocal study analyse' writes measure.json)",
    )
    pc.set_defaults(func=_cmd_perceptual)
