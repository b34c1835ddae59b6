"""``photocal study pairs | serve | analyse``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..extras import needs
from .common import Parser, size

__all__ = ["register"]


def _read_manifest(pairs: str) -> list[dict]:
    path = Path(pairs) / "manifest.jsonl"
    if not path.exists():
        raise ValueError(
            f"{pairs}: no manifest.jsonl (make the pairs with 'photocal study pairs' first)"
        )
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _cmd_pairs(args) -> int:
    from ..study.pairs import PairConfig, make_pairs

    cfg = PairConfig(
        n=args.n,
        seed=args.seed,
        size=args.size,
        spp=args.spp,
        objects_per_image=args.objects_per_image,
    )
    if args.objects:
        cfg.objects = tuple(o.strip() for o in args.objects.split(",") if o.strip())
    made = make_pairs(args.folder, args.out, cfg, progress=not args.quiet)
    print(
        f"{len(made)} of {cfg.n} pairs in {args.out} "
        f"({sum(p['sentinel'] for p in made)} sentinels)",
        file=sys.stderr,
    )
    return 0 if len(made) == cfg.n else 1


def _cmd_serve(args) -> int:
    import uvicorn

    from ..study.app import create_app

    app = create_app(args.pairs, args.db, args.admin_token)
    print(f"study on http://{args.host}:{args.port}/ (admin: /admin?token=...)", file=sys.stderr)
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning")
    return 0


def _cmd_analyse(args) -> int:
    from ..study.analysis import pair_records, write_analysis

    records = pair_records(args.db, _read_manifest(args.pairs))
    written = write_analysis(records, args.out)
    print(
        f"{len(records)} pairs with votes; wrote {', '.join(p.name for p in written)} to "
        f"{args.out}",
        file=sys.stderr,
    )
    return 0


def register(sub) -> None:
    s = sub.add_parser("study", help="the human perception study (pairs, web app, analysis)")
    ssub = s.add_subparsers(dest="study_command", required=True, parser_class=Parser)

    p = ssub.add_parser("pairs", help="render truth/distorted image pairs from a labelled folder")
    p.add_argument("folder", help="labelled folder (images + labels.json)")
    p.add_argument("--out", required=True)
    p.add_argument("--n", type=int, default=200, help="number of pairs (200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=size, default=(480, 360), help="WIDTHxHEIGHT (480x360)")
    p.add_argument("--spp", type=int, default=24, help="samples per pixel (24)")
    p.add_argument("--objects-per-image", type=int, default=2)
    p.add_argument(
        "--objects",
        help="comma-separated mesh names (default: sphere, cone, rocket, "
        "barrel, tower, bunny, cow)",
    )
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=_cmd_pairs)
    needs(p, "render")

    v = ssub.add_parser("serve", help="run the study web app")
    v.add_argument("--pairs", required=True)
    v.add_argument("--db", required=True, help="SQLite file for the results (created if new)")
    v.add_argument("--admin-token", required=True, help="secret for /admin and the CSV export")
    v.add_argument("--host", default="127.0.0.1")
    v.add_argument("--port", type=int, default=8000)
    v.set_defaults(func=_cmd_serve)
    needs(v, "study")

    a = ssub.add_parser("analyse", help="sensitivity figures and records for the measure")
    a.add_argument("--pairs", required=True)
    a.add_argument("--db", required=True)
    a.add_argument("--out", required=True)
    a.set_defaults(func=_cmd_analyse)
    needs(a, "eval")
