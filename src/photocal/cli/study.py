"""``photocal study pairs | serve | analyse``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..extras import needs
from .common import Parser, UsageError, size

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

    if args.n < 1:
        raise UsageError(f"--n {args.n} is impossible: give 1 or more pairs")
    if args.sentinel_every < 2:
        raise UsageError(f"--sentinel-every {args.sentinel_every} is impossible: give 2 or more")
    cfg = PairConfig(
        n=args.n,
        seed=args.seed,
        size=args.size,
        spp=args.spp,
        denoise=not args.no_denoise,
        objects_per_image=args.objects_per_image,
        min_object_px=args.min_object_px,
        min_sentinel_object_px=args.min_sentinel_object_px,
        sentinel_every=args.sentinel_every,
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


def _study_config(args):
    from ..study.store import StudyConfig

    try:
        return StudyConfig(
            batch_size=args.batch_size,
            sentinels_per_batch=args.sentinels,
            votes_per_pair=args.votes_per_pair,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _cmd_serve(args) -> int:
    import logging

    import uvicorn

    from ..study.app import create_app
    from ..web import read_secret

    try:
        token = read_secret(args.admin_token_file, "PHOTOCAL_ADMIN_TOKEN", "admin token")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if token is None:
        raise UsageError("give the admin token in --admin-token-file F or $PHOTOCAL_ADMIN_TOKEN")
    info = None
    if args.info:
        try:
            info = json.loads(Path(args.info).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise UsageError(f"--info {args.info}: not a readable JSON file ({exc})") from None
        if not isinstance(info, dict):
            raise UsageError(f"--info {args.info}: expected a JSON object of texts")
    app = create_app(
        args.pairs,
        args.db,
        token,
        config=_study_config(args),
        info=info,
        completion_url=args.completion_url,
        id_param=args.id_param,
    )
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    print(f"study on http://{args.host}:{args.port}/ (progress: /admin)", file=sys.stderr)
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning", access_log=False)
    return 0


def _cmd_invite(args) -> int:
    from ..study.store import StudyStore

    if args.n < 1:
        raise UsageError(f"--n {args.n} is impossible: give 1 or more")
    store = StudyStore(args.db, _read_manifest(args.pairs), _study_config(args))
    base = args.base_url.rstrip("/")
    lines = ["participant,link"]
    for pid, token in store.invite(args.n):
        lines.append(f"{pid},{base}/invite/{token}")
    text = "\n".join(lines) + "\n"
    if args.out:
        Path(args.out).write_text(text)
        print(f"{args.n} invitation links in {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0


def _cmd_analyse(args) -> int:
    from ..study.analysis import (
        pair_records,
        participant_screening,
        study_votes,
        write_analysis,
    )

    if not Path(args.db).exists():
        raise ValueError(f"{args.db}: no such study database")
    people = participant_screening(args.db)
    flagged = {p["participant"] for p in people if p["flags"]} if args.exclude_flagged else set()
    records = pair_records(args.db, _read_manifest(args.pairs), flagged)
    written = write_analysis(records, args.out, study_votes(args.db, flagged), people)
    n_flagged = sum(bool(p["flags"]) for p in people)
    print(
        f"{len(records)} pairs with votes; {len(people)} participants, {n_flagged} flagged"
        f"{' (left out)' if args.exclude_flagged else ''}; wrote "
        f"{', '.join(p.name for p in written)} to {args.out}",
        file=sys.stderr,
    )
    return 0


def _study_arguments(p) -> None:
    p.add_argument("--pairs", required=True, help="the folder 'photocal study pairs' made")
    p.add_argument("--db", required=True, help="SQLite file for the results (created if new)")
    p.add_argument("--batch-size", type=int, default=25, help="pairs a batch (25)")
    p.add_argument("--sentinels", type=int, default=7, help="sentinel pairs a batch (7)")
    p.add_argument(
        "--votes-per-pair", type=int, default=10, help="accepted votes each pair needs (10)"
    )


def register(sub) -> None:
    s = sub.add_parser("study", help="the human perception study (pairs, web app, analysis)")
    ssub = s.add_subparsers(dest="study_command", required=True, parser_class=Parser)

    p = ssub.add_parser("pairs", help="render truth/distorted image pairs from a labelled folder")
    p.add_argument("folder", help="labelled folder (images + labels.json)")
    p.add_argument("--out", required=True)
    p.add_argument("--n", type=int, default=200, help="number of pairs (200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=size, default=(480, 360), help="WIDTHxHEIGHT (480x360)")
    p.add_argument("--spp", type=int, default=16, help="samples per pixel (16, denoised)")
    p.add_argument("--no-denoise", action="store_true", help="keep the path tracer's noise")
    p.add_argument("--objects-per-image", type=int, default=2)
    p.add_argument(
        "--min-object-px",
        type=int,
        default=24,
        help="an object's least height in the study image, pixels (24); smaller: pair redrawn",
    )
    p.add_argument(
        "--min-sentinel-object-px", type=int, default=40, help="the same for sentinels (40)"
    )
    p.add_argument(
        "--sentinel-every",
        type=int,
        default=10,
        help="every Nth pair is a sentinel (10); a study needs --sentinels + 2 of them",
    )
    p.add_argument(
        "--objects",
        help="comma-separated mesh names (default: sphere, cone, rocket, "
        "barrel, tower, bunny, cow)",
    )
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=_cmd_pairs)
    needs(p, "render")

    v = ssub.add_parser(
        "serve",
        help="run the study web app",
        description="Serve the study. The admin token comes from --admin-token-file or "
        "$PHOTOCAL_ADMIN_TOKEN, never the command line.",
    )
    _study_arguments(v)
    v.add_argument("--admin-token-file", metavar="F", help="the admin token: F's first line")
    v.add_argument(
        "--info",
        metavar="FILE.json",
        help="the consent page's texts: {title, purpose, duration, data, contact}",
    )
    v.add_argument(
        "--completion-url",
        metavar="URL",
        help="where finished participants go; {code} becomes their completion code",
    )
    v.add_argument(
        "--id-param",
        metavar="NAME",
        help="the query parameter a recruitment platform's participant id comes in "
        "(e.g. PROLIFIC_PID)",
    )
    v.add_argument("--host", default="127.0.0.1")
    v.add_argument("--port", type=int, default=8000)
    v.set_defaults(func=_cmd_serve)
    needs(v, "study")

    i = ssub.add_parser("invite", help="signed invitation links, one per participant")
    _study_arguments(i)
    i.add_argument("--n", type=int, required=True, help="how many participants")
    i.add_argument("--base-url", required=True, help="the study's public address")
    i.add_argument("-o", "--out", metavar="FILE.csv", help="write the links here (else stdout)")
    i.set_defaults(func=_cmd_invite)

    a = ssub.add_parser("analyse", help="sensitivity figures and records for the measure")
    a.add_argument("--pairs", required=True)
    a.add_argument("--db", required=True)
    a.add_argument("--out", required=True)
    a.add_argument(
        "--exclude-flagged",
        action="store_true",
        help="leave out the votes of participants flagged as careless (participants.csv)",
    )
    a.set_defaults(func=_cmd_analyse)
    needs(a, "eval")
