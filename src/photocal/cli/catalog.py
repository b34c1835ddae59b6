"""``photocal index`` and ``photocal search``: a catalogue of photos and retrieval by horizon."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from ..atomic import same_file
from .common import IMAGE_OUTPUTS, UsageError, finite, output_file

__all__ = ["register", "write_montage"]

THUMB_HEIGHT = 180


def _pair(text: str) -> tuple[float, float]:
    import argparse

    try:
        left, right = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected LEFT,RIGHT in image heights, got {text!r}"
        ) from None
    if not (math.isfinite(left) and math.isfinite(right)):
        raise argparse.ArgumentTypeError(f"border points must be finite, got {text!r}")
    return left, right


def _cmd_index(args) -> int:
    from ..apps.catalog import Catalog

    db = Path(args.db)
    new = not db.exists()
    try:
        with Catalog(args.db) as cat:
            r = cat.index(args.folder, model=args.model, keep_model=args.keep_model,
                          progress=not args.quiet)  # fmt: skip
            n = len(cat)
    except ValueError:
        if new:  # a failed first run (no such folder, no images) leaves no catalogue behind
            for path in (db, db.with_name(db.name + "-wal"), db.with_name(db.name + "-shm")):
                path.unlink(missing_ok=True)
        raise
    print(
        f"photocal: {r.added} added, {r.updated} updated, {r.unchanged} unchanged, "
        f"{r.removed} removed, {len(r.failed)} failed; {n} photo{'' if n == 1 else 's'} "
        f"in {args.db}",
        file=sys.stderr,
    )
    return 1 if r.failed else 0


def _cmd_search(args) -> int:
    from ..apps.catalog import Catalog, border_points

    if (args.vfov_tol is not None) and args.vfov_deg is None:
        raise UsageError("--vfov-tol needs --vfov-deg")
    if args.k < 1:
        raise UsageError(f"-k {args.k} is impossible: give 1 or more")
    if args.vfov_deg is not None and not 0 < args.vfov_deg < 180:
        raise UsageError(f"--vfov-deg {args.vfov_deg:g} is impossible: give 0-180 degrees")
    if args.vfov_tol is not None and args.vfov_tol < 0:
        raise UsageError(f"--vfov-tol {args.vfov_tol:g} is impossible: give 0 or more")
    if args.montage:
        output_file("--montage", args.montage, IMAGE_OUTPUTS, inputs=(args.db, args.like))
    if Path(args.db).is_dir():
        raise ValueError(f"{args.db} is a folder, not a catalogue (make one with 'photocal index')")
    if not Path(args.db).is_file():
        raise ValueError(f"{args.db}: no such catalogue (make one with 'photocal index')")
    query_path = None
    with Catalog(args.db) as cat:
        if args.like:
            query_path = Path(args.like)
            points = cat.lookup(query_path)
            if points is None:  # not catalogued: calibrate it
                from ..calibrator import Calibrator

                est = Calibrator.load(args.model).calibrate(query_path)
                points = border_points(est)
                if points is None:
                    raise ValueError(f"{args.like}: its horizon is outside the frame or unknown")
        else:
            points = args.horizon
        matches = cat.search(
            *points,
            k=args.k,
            vfov_deg=args.vfov_deg,
            vfov_tol=args.vfov_tol,
            exclude=str(query_path.resolve()) if query_path else None,
        )
    for m in matches:
        if args.json:
            print(json.dumps(m.to_json()))
        else:
            print(
                f"{m.distance:8.4f}  {m.path}  horizon {m.horizon_left:.3f} / "
                f"{m.horizon_right:.3f} h  vfov {m.vfov_deg:.1f}°"
            )
    if not matches:
        filters = " within the field-of-view range given" if args.vfov_deg is not None else ""
        print(f"photocal: no catalogued photo matches{filters}", file=sys.stderr)
    if args.montage:
        for m in matches:  # nor a photo the montage shows
            if same_file(args.montage, m.path):
                raise UsageError(
                    f"--montage {args.montage}: would overwrite the catalogued photo {m.path}: "
                    "give another name"
                )
        write_montage(args.montage, query_path, points, matches)
        print(f"montage: {args.montage}", file=sys.stderr)
    return 0


def write_montage(out, query: Path | None, points, matches) -> Path:
    """The query (if a photo) and the results side by side, each with its horizon drawn."""
    from PIL import Image, ImageDraw

    from ..imageio import open_photo

    def tile(path, left, right, label):
        img = open_photo(path)
        w = max(1, round(img.width * THUMB_HEIGHT / img.height))
        img = img.resize((w, THUMB_HEIGHT))
        draw = ImageDraw.Draw(img)
        pts = [(0, left * THUMB_HEIGHT), (w, right * THUMB_HEIGHT)]
        draw.line(pts, fill=(0, 0, 0), width=4)
        draw.line(pts, fill=(255, 220, 0), width=2)
        draw.rectangle([0, 0, 8 * len(label) + 8, 16], fill=(0, 0, 0))
        draw.text((4, 2), label, fill=(255, 255, 255))
        return img

    tiles = []
    if query is not None:
        tiles.append(tile(query, *points, "query"))
    tiles += [
        tile(m.path, m.horizon_left, m.horizon_right, f"{i + 1}: {m.distance:.3f}")
        for i, m in enumerate(matches)
    ]
    if not tiles:
        raise ValueError("nothing to show: no results")
    sheet = Image.new("RGB", (sum(t.width for t in tiles) + 4 * (len(tiles) - 1), THUMB_HEIGHT))
    x = 0
    for t in tiles:
        sheet.paste(t, (x, 0))
        x += t.width + 4
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out, quality=90)
    return out


def register(sub) -> None:
    i = sub.add_parser(
        "index",
        help="calibrate a folder of photos into a catalogue (resumable)",
        description="Calibrate every photo under DIR (recursively) into a SQLite catalogue: "
        "file facts, camera, uncertainty and the horizon's border points (docs/CATALOG.md). "
        "A rerun does only new or changed files and prunes those gone; another model "
        "re-indexes all (unless --keep-model).",
    )
    i.add_argument("folder", metavar="DIR")
    i.add_argument("--db", required=True, help="the catalogue file (created if new)")
    i.add_argument(
        "--model", help="a .safetensors checkpoint or .onnx export (default: the shipped model)"
    )
    i.add_argument(
        "--keep-model",
        action="store_true",
        help="keep photos indexed by another model instead of re-indexing them",
    )
    i.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    i.set_defaults(func=_cmd_index)

    s = sub.add_parser(
        "search",
        help="find catalogued photos whose horizon is like a query's",
        description="The catalogued photos nearest the query by the L2 distance of the "
        "horizon's border points (y at the left and right edges, image heights from the top).",
    )
    s.add_argument("--db", required=True, help="a catalogue made by photocal index")
    q = s.add_mutually_exclusive_group(required=True)
    q.add_argument("--like", metavar="PHOTO", help="a photo (catalogued or calibrated now)")
    q.add_argument("--horizon", type=_pair, metavar="LEFT,RIGHT", help="border points")
    s.add_argument("-k", type=int, default=8, help="how many results (8)")
    s.add_argument("--vfov-deg", type=finite, help="only photos with about this field of view")
    s.add_argument("--vfov-tol", type=finite, help="tolerance for --vfov-deg, degrees (5)")
    s.add_argument("--json", action="store_true", help="JSON Lines on stdout, best first")
    s.add_argument("--montage", metavar="OUT.jpg", help="the query and results side by side")
    s.add_argument("--model", help="checkpoint for calibrating a --like photo not catalogued")
    s.set_defaults(func=_cmd_search)
