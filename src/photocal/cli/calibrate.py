"""``photocal calibrate PATH...``: files, folders (recursive) and globs.

Default output is a table on stdout; ``--json`` prints JSON Lines on stdout and nothing else
there (progress and logs go to stderr). A failed input is reported (a line on stderr, or an
``{"path", "error"}`` object) and skipped; the exit status is 1 if any input failed.
"""

from __future__ import annotations

import glob
import json
import math
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ..atomic import atomic_path
from ..export import CAMERA_HEIGHT, FORMATS
from .common import UsageError, check_camera_flags, finite, flag_error, set_threads, threads

__all__ = ["register", "expand_inputs", "overlay_paths"]


def expand_inputs(
    paths: list[str], allow_uris: bool = False
) -> tuple[list[Path | str], list[tuple[str, str]]]:
    """Files, folders (searched recursively for images), globs and ``@list.txt`` (a path or
    URI a line) -> (images, errors). URIs (``s3://...``) are kept as strings where
    ``allow_uris`` (``--ray``)."""
    from ..imageio import find_images
    from ..ray_batch import is_uri

    files, errors = [], []
    listed = []
    for raw in paths:
        if raw.startswith("@"):
            try:
                lines = Path(raw[1:]).read_text().splitlines()
            except (OSError, UnicodeDecodeError) as exc:
                errors.append((raw, f"{raw[1:]}: cannot read the list ({exc})"))
                continue
            listed += [x.strip() for x in lines if x.strip() and not x.startswith("#")]
        else:
            listed.append(raw)
    for raw in listed:
        if is_uri(raw):
            if allow_uris:
                files.append(raw)
            else:
                errors.append((raw, f"{raw}: a URI is read with --ray only"))
            continue
        p = Path(raw)
        if p.is_dir():
            found = find_images(p)
            if not found:
                errors.append((raw, f"{raw}: no images found in this folder"))
            files += found
        elif p.exists():
            files.append(p)
        elif glob.has_magic(raw):
            found = sorted(Path(q) for q in glob.glob(raw, recursive=True) if Path(q).is_file())
            if not found:
                errors.append((raw, f"{raw}: no files match this pattern"))
            files += found
        else:
            errors.append((raw, f"{raw}: no such file or folder"))
    return files, errors


IN_ROW = "field of view uncertain"  # the warning the table row itself carries


def _table_row(d: dict) -> str:
    from ..metrics import number_or_dash

    def _num(v, digits=1):
        return number_or_dash(v, digits, "-")

    return (
        f"{d['path']}  {d['width']}x{d['height']}  vfov {_num(d['vfov_deg'])}"
        f"±{_num(d['vfov_std_deg'])}°  pitch {_num(d['pitch_deg'])}"
        f"±{_num(d['pitch_std_deg'])}°  roll {_num(d['roll_deg'])}±{_num(d['roll_std_deg'])}°"
        f"  focal {_num(d['focal_px'], 0)} px  horizon {_num(d['horizon_offset'], 3)} h"
        + "".join(f"  ({w})" for w in d["warnings"] if w.startswith(IN_ROW))
    )


def _check_arguments(args) -> None:
    """Usage errors (``ValueError``, exit status 2) before any work or model load."""
    check_camera_flags(args)
    if args.export_dir and not args.export:
        raise ValueError("--export-dir needs --export FORMAT")
    if args.export and not args.export_dir:
        raise ValueError(f"--export {args.export} needs --export-dir DIR")
    if (args.ray_address or args.ray_workers) and not args.ray:
        raise ValueError("--ray-address and --ray-workers need --ray")
    if args.ray and args.overlay:
        raise ValueError("--overlay is not available with --ray (overlays are local files)")
    if args.ray_workers is not None and args.ray_workers < 1:
        raise ValueError(f"--ray-workers {args.ray_workers} is impossible: give 1 or more")
    if args.camera_height is not None and not args.export:
        raise ValueError("--camera-height is the exports' camera height: it needs --export FORMAT")
    if args.camera_height is not None and not args.camera_height > 0:
        raise ValueError(f"--camera-height {args.camera_height:g} is impossible: give metres > 0")
    if args.output:
        from ..jsonl import check_jsonl

        check_jsonl(args.output)
    for flag, folder in (("--overlay", args.overlay), ("--export-dir", args.export_dir)):
        if folder:
            try:
                Path(folder).mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ValueError(
                    f"{flag} {folder}: cannot create the folder ({exc.strerror})"
                ) from None
    if args.model and not Path(args.model).is_file():
        raise ValueError(f"--model {args.model}: no such file")
    if args.output:
        _check_settings(args)


def overlay_paths(folder: Path, images: list[Path], example: Path | None = None) -> list[Path]:
    """Where each input's overlay goes: its path relative to the inputs' common folder, under
    ``folder``, so that two inputs of the same name in different folders keep both overlays
    (the bundled example goes to the top). ``.jpg`` replaces a JPEG suffix and follows any other;
    where that would give two inputs one overlay (``x.jpg`` and ``x.jpeg``), it follows the whole
    name.

    >>> [p.as_posix() for p in overlay_paths(Path("out"), [Path("/d/a/x.jpg"), Path("/d/b/x.png")])]
    ['out/a/x.jpg', 'out/b/x.png.jpg']
    >>> [p.name for p in overlay_paths(Path("out"), [Path("/d/x.jpg"), Path("/d/x.jpeg")])]
    ['x.jpg.jpg', 'x.jpeg.jpg']
    >>> three = [Path(f"/d/{n}") for n in ("x.jpg", "x.jpeg", "x.jpg.jpg")]
    >>> [p.name for p in overlay_paths(Path("out"), three)]
    ['x.jpg.jpg', 'x.jpeg.jpg', 'x.jpg-2.jpg']
    """
    absolute = [Path(os.path.abspath(p)) for p in images]  # a link keeps its own name
    others = [r.parent for p, r in zip(images, absolute) if p != example]
    base = Path(os.path.commonpath(others)) if others else None
    rels = [
        Path(p.name) if p == example or base is None else r.relative_to(base)
        for p, r in zip(images, absolute)
    ]
    short = [
        rel.parent / (rel.stem if rel.suffix.lower() in (".jpg", ".jpeg") else rel.name)
        for rel in rels
    ]
    out, used = [], {}
    for rel, name in zip(rels, short):
        if short.count(name) > 1 and rels.count(rel) == 1:
            name = rel
        target, k = folder / name.parent / (name.name + ".jpg"), 1
        while used.get(target, rel) != rel:  # taken by another input: a number follows
            k += 1
            target = folder / name.parent / f"{name.name}-{k}.jpg"
        used[target] = rel
        out.append(target)
    return out


def _cmd_calibrate(args) -> int:
    try:
        _check_arguments(args)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    paths = list(args.paths)
    example = None
    if args.example:
        from ..calibrator import example_photo_path

        example = example_photo_path()
        paths.insert(0, str(example))
    if not paths:
        raise UsageError("give images, folders or globs (or --example)")
    from tqdm import tqdm

    calib = None
    if not args.ray:  # a model that cannot be loaded is a bad flag, said before any work
        from ..calibrator import Calibrator
        from ..extras import MissingExtra

        try:
            calib = Calibrator.load(
                args.model, refine=not args.no_refine, backend=args.backend, threads=args.threads
            )
        except MissingExtra:  # not a bad flag: an install to complete (exit 1, its own line)
            raise
        except Exception as exc:  # noqa: BLE001 - each runtime's own errors: one line
            raise UsageError(
                flag_error("--model", args.model or "the shipped model", exc)
            ) from None
        if args.threads:
            set_threads(args.threads)
        if not calib.sigmas_calibrated:
            from ..calibrator import UNCALIBRATED

            print(f"photocal: warning: --model {args.model}: {UNCALIBRATED}", file=sys.stderr)
    files, errors = expand_inputs(paths, allow_uris=args.ray)
    overlays = (
        dict(zip(files, overlay_paths(Path(args.overlay), files, example))) if args.overlay else {}
    )
    inputs = {Path(f).resolve(): f for f in files} if overlays else {}
    for target in overlays.values():
        if target.resolve() in inputs:  # never write over a photo
            raise UsageError(
                f"--overlay {args.overlay}: the overlay of {inputs[target.resolve()]} would "
                "overwrite that photo: give another folder"
            )
    failed = done_before = 0
    record = None
    if args.parquet:
        files, skipped = _skip_done(files, _ParquetSink.finished(Path(args.parquet)), args.parquet)
        done_before = done_before if skipped is None else skipped
    earlier = []  # the successful results already in -o (a batch export holds them too)
    if args.output:
        earlier = _finished_results(Path(args.output))
        files, skipped = _skip_done(files, (r["path"] for r in earlier), args.output)
        done_before = done_before if skipped is None else skipped
        Path(args.output).parent.mkdir(parents=True, exist_ok=True)
        _settings_file(args.output).write_text(json.dumps(_settings(args), indent=1) + "\n")
        record = open(args.output, "a")  # noqa: SIM115 - closed below
    for raw, msg in errors:  # inputs that named nothing readable: failures like the rest
        failed += 1
        if record is not None:
            record.write(json.dumps({"path": raw, "error": msg}) + "\n")
        if args.json:
            print(json.dumps({"path": raw, "error": msg}), flush=True)
        else:
            print(f"photocal: error: {msg}", file=sys.stderr)
    calibrated = 0
    exported = earlier if args.export else []
    if files:
        bar = tqdm(
            total=len(files),
            desc="calibrating",
            unit="img",
            file=sys.stderr,
            disable=args.quiet or len(files) < 2,
        )
        results = _on_ray(args, files) if args.ray else _in_threads(args, files, overlays, calib)
        parquet = _ParquetSink(Path(args.parquet)) if args.parquet else None
        for path, result, error in results:
            bar.update(1)
            row = result or {"path": str(path), "error": error}
            if record is not None:
                record.write(json.dumps(row) + "\n")
                record.flush()
            if parquet is not None:
                parquet.add(row)
            if error:
                failed += 1
                if args.json:
                    print(json.dumps({"path": str(path), "error": error}), flush=True)
                else:
                    bar.write(f"photocal: error: {error}", file=sys.stderr)
                continue
            calibrated += 1
            if args.export:
                exported.append(result)
            if args.json:
                print(json.dumps(result), flush=True)
            else:
                print(_table_row(result), flush=True)
                for w in result["warnings"]:
                    if not w.startswith(IN_ROW):  # said in the row already
                        bar.write(f"photocal: warning: {path}: {w}", file=sys.stderr)
        if parquet is not None:
            parquet.close()
        bar.close()
    if record is not None:
        record.close()
    if args.export:
        failed += _write_exports(exported, args)
    if calibrated + failed + done_before > 1:
        print(
            f"photocal: {calibrated} calibrated, {failed} failed"
            + (f", {done_before} done before" if done_before else ""),
            file=sys.stderr,
        )
    if not files and not failed and not args.output:
        return 1
    return 1 if failed else 0


def _in_threads(args, files, overlays, calib):
    """(path, JSON object or None, error or None) of each input, in order: the model here,
    decoding in threads (PIL releases the GIL), the network one image at a time."""
    from ..overlay import write_overlay

    vfov = math.radians(args.vfov_deg) if args.vfov_deg else None
    roll = math.radians(args.roll_deg) if args.roll_deg is not None else None
    pitch = math.radians(args.pitch_deg) if args.pitch_deg is not None else None

    def run(path: Path):
        try:
            est = calib.calibrate(path, use_exif=not args.no_exif, vfov=vfov,
                                  focal_px=args.focal_px, roll=roll, pitch=pitch)  # fmt: skip
            if path in overlays:
                write_overlay(path, est, overlays[path])
            return path, est.to_json(), None
        except (ValueError, OSError) as exc:
            return path, None, str(exc)

    with ThreadPoolExecutor(max_workers=max(1, args.threads or 2)) as pool:
        yield from pool.map(run, files)


def _on_ray(args, files):
    """The same triples from Ray Data, in the order inputs finish."""
    from ..ray_batch import calibrate_on_ray

    for row in calibrate_on_ray(
        [str(f) for f in files],
        model=args.model,
        backend=args.backend,  # the plain CLI's default: the same answers
        address=args.ray_address,
        workers=args.ray_workers,
        use_exif=not args.no_exif,
        vfov_deg=args.vfov_deg,
        focal_px=args.focal_px,
        roll_deg=args.roll_deg,
        pitch_deg=args.pitch_deg,
        refine=not args.no_refine,
    ):
        error = row.get("error")
        yield row["path"], None if error else row, error


class _ParquetSink:
    """Results as Parquet files in a folder (a part file every 500 results and at the end;
    columns: path, error, the angles, and the whole JSON object); a rerun skips the inputs a
    part file holds without an error."""

    COLUMNS = ("vfov_deg", "pitch_deg", "roll_deg", "focal_px", "width", "height")

    def __init__(self, folder: Path):
        self.folder, self.rows = folder, []
        folder.mkdir(parents=True, exist_ok=True)
        self.stamp = time.strftime("%Y%m%d-%H%M%S")
        self.part = 0

    @staticmethod
    def finished(folder: Path) -> set[str]:
        if not folder.is_dir():
            return set()
        import pyarrow.parquet as pq

        done = set()
        for part in sorted(folder.glob("part-*.parquet")):
            table = pq.read_table(part, columns=["path", "error"]).to_pydict()
            done |= {p for p, e in zip(table["path"], table["error"]) if e is None}
        return done

    def add(self, row: dict) -> None:
        self.rows.append(row)
        if len(self.rows) >= 500:
            self.flush()

    def flush(self) -> None:
        if not self.rows:
            return
        import pyarrow as pa
        import pyarrow.parquet as pq

        cols = {
            "path": [r["path"] for r in self.rows],
            "error": [r.get("error") for r in self.rows],
        }
        for c in self.COLUMNS:
            cols[c] = [r.get(c) for r in self.rows]
        cols["json"] = [json.dumps(r) for r in self.rows]
        target = self.folder / f"part-{self.stamp}-{self.part:05d}.parquet"
        with atomic_path(target) as partial:  # a killed run leaves whole parts only
            pq.write_table(pa.table(cols), partial)
        self.part += 1
        self.rows = []

    close = flush


def _write_exports(results: list[dict], args) -> int:
    """The run's cameras (and an earlier run's, from ``--output``) in ``--export``'s format;
    returns how many photos could not be exported (no pitch: reported, the others written)."""
    from ..export import export, shot

    usable, failed = [], 0
    for row in results:
        try:
            shot(row)
        except ValueError as exc:
            failed += 1
            print(f"photocal: error: cannot export {exc}", file=sys.stderr)
            continue
        usable.append(row)
    if usable:
        height = CAMERA_HEIGHT if args.camera_height is None else args.camera_height
        written = export(usable, args.export, args.export_dir, camera_height=height)
        print(
            f"photocal: {len(usable)} camera{'s' * (len(usable) != 1)} exported as "
            f"{args.export}: {len(written)} file{'s' * (len(written) != 1)} in {args.export_dir}",
            file=sys.stderr,
        )
    return failed


def _settings(args) -> dict:
    """What the answers of a run depend on besides the photos: the model (its file's size and
    time stamp) and the flags that change an answer."""
    from .. import __version__
    from ..calibrator import default_backend

    model = Path(args.model).resolve() if args.model else None
    st = model.stat() if model else None
    return {
        "photocal": __version__,
        "model": str(model) if model else "shipped",
        "model_file": [st.st_size, st.st_mtime_ns] if st else None,
        "backend": args.backend or default_backend(args.model),
        "refine": not args.no_refine,
        "exif": not args.no_exif,
        **{k: getattr(args, k) for k in ("vfov_deg", "focal_px", "roll_deg", "pitch_deg")},
    }


def _settings_file(output: str | Path) -> Path:
    return Path(f"{output}.settings.json")


def _check_settings(args) -> None:
    """A resumed ``-o`` file must hold answers made as this run makes them: its settings are
    kept beside it, and a run with others is refused (their answers would be mixed)."""
    kept = _settings_file(args.output)
    if not (kept.is_file() and Path(args.output).is_file() and Path(args.output).stat().st_size):
        return
    try:
        before = json.loads(kept.read_text())
    except (OSError, ValueError):
        return  # unreadable: nothing to compare with
    now = _settings(args)
    changed = [k for k in now if before.get(k) != now[k]]
    if changed:
        said = ", ".join(f"{k} {before.get(k)!r} then, {now[k]!r} now" for k in changed)
        raise ValueError(
            f"-o {args.output} holds answers made with other settings ({said}): give another "
            "-o file, or the same settings"
        )


def _skip_done(files, finished, where) -> tuple[list, int | None]:
    """``files`` less those an earlier run finished (said on stderr), and how many were
    skipped (None where nothing was finished). An input is known by its absolute path from the
    current folder: ``./a.jpg`` and ``/abs/a.jpg`` are the ``a.jpg`` an earlier run wrote."""
    done = {os.path.abspath(p) for p in finished}
    if not done:
        return files, None
    left = [f for f in files if os.path.abspath(f) not in done]
    print(f"photocal: {len(files) - len(left)} inputs already in {where}, skipped",
          file=sys.stderr)  # fmt: skip
    return left, len(files) - len(left)


def _finished_results(path: Path) -> list[dict]:
    """The successful results an earlier run left in ``--output`` (failures are retried; a
    batch export holds every camera of the run).

    A last line cut short by an interrupted run is dropped from the file (and said on stderr),
    so that the lines appended next start on a line of their own.
    """
    from ..jsonl import read_jsonl, repair_jsonl

    if repair_jsonl(path):
        print(
            f"photocal: {path}: dropped a partial last line left by an interrupted run",
            file=sys.stderr,
        )
    return [
        row
        for row in read_jsonl(path)
        if isinstance(row, dict) and "error" not in row and "path" in row
    ]


def register(sub) -> None:
    c = sub.add_parser(
        "calibrate",
        help="estimate field of view, pitch, roll and horizon",
        description="Estimate each photo's vertical field of view, pitch, roll and horizon line.",
    )
    c.add_argument("paths", nargs="*", metavar="PATH", help="images, folders or glob patterns")
    c.add_argument(
        "--example", action="store_true", help="also calibrate the bundled example photo"
    )
    c.add_argument("--json", action="store_true", help="JSON Lines on stdout")
    c.add_argument("--overlay", metavar="DIR", help="write each image with its horizon drawn")
    c.add_argument(
        "-o",
        "--output",
        metavar="FILE.jsonl",
        help="also append JSON Lines to FILE; a rerun skips inputs already done",
    )
    c.add_argument("--model", help="a .safetensors or .onnx model (default: the shipped model)")
    c.add_argument(
        "--backend",
        choices=("torch", "onnx"),
        help="run the network on PyTorch or ONNX Runtime (default: onnx for the shipped model "
        "and .onnx files, torch for a .safetensors checkpoint)",
    )
    exif = c.add_mutually_exclusive_group()
    exif.add_argument(
        "--no-exif",
        action="store_true",
        help="ignore the EXIF focal length (by default it is the field of view's "
        "prior, sigma 2 %%, where the file's dimensions are consistent with it)",
    )
    exif.add_argument(
        "--use-exif", action="store_true", help="the default, kept for old scripts (no effect)"
    )
    c.add_argument("--vfov-deg", type=finite, help="known vertical field of view (degrees)")
    c.add_argument("--focal-px", type=finite, help="known focal length in pixels")
    c.add_argument("--roll-deg", type=finite, help="known roll (e.g. from the phone's gravity)")
    c.add_argument("--pitch-deg", type=finite, help="known pitch (e.g. from the phone's gravity)")
    c.add_argument(
        "--no-refine",
        action="store_true",
        help="the network alone (no fitting to the image's lines)",
    )
    c.add_argument(
        "--export",
        choices=FORMATS,
        metavar="FORMAT",
        help=f"also write the cameras for another tool: {', '.join(FORMATS)} "
        "(docs/CONVENTIONS.md states each format's axes)",
    )
    c.add_argument("--export-dir", metavar="DIR", help="where --export writes its files")
    c.add_argument(
        "--camera-height",
        type=finite,
        metavar="M",
        help=f"the camera's height above the ground in exports, metres (default {CAMERA_HEIGHT})",
    )
    c.add_argument(
        "--ray",
        action="store_true",
        help="calibrate on Ray Data (local by default; inputs may be s3:// gs:// URIs)",
    )
    c.add_argument("--ray-address", metavar="ADDR", help="a running Ray cluster's address")
    c.add_argument("--ray-workers", type=int, metavar="N", help="Ray actors (default: the CPUs)")
    c.add_argument(
        "--parquet",
        metavar="DIR",
        help="also write the results as Parquet files in DIR; a rerun skips inputs done",
    )
    c.add_argument(
        "--threads", type=threads, default=0, help="CPU threads (0, the default: all the cores)"
    )
    c.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=_cmd_calibrate)
