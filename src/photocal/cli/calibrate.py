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
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ..export import FORMATS
from .common import UsageError, check_camera_flags

__all__ = ["register", "expand_inputs", "overlay_paths"]


def expand_inputs(paths: list[str]) -> tuple[list[Path], list[tuple[str, str]]]:
    """Files, folders (searched recursively for images) and globs -> (images, errors)."""
    from ..imageio import find_images

    files, errors = [], []
    for raw in paths:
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


def _table_row(d: dict) -> str:
    from ..metrics import number_or_dash

    def _num(v, digits=1):
        return number_or_dash(v, digits, "-")

    return (
        f"{d['path']}  {d['width']}x{d['height']}  vfov {_num(d['vfov_deg'])}"
        f"±{_num(d['vfov_std_deg'])}°  pitch {_num(d['pitch_deg'])}"
        f"±{_num(d['pitch_std_deg'])}°  roll {_num(d['roll_deg'])}±{_num(d['roll_std_deg'])}°"
        f"  focal {_num(d['focal_px'], 0)} px  horizon {_num(d['horizon_offset'], 3)} h"
        + "".join(f"  ({w})" for w in d["warnings"] if w.startswith("field of view uncertain"))
    )


def _check_arguments(args) -> None:
    """Usage errors (``ValueError``, exit status 2) before any work or model load."""
    if args.threads < 0:
        raise ValueError(f"--threads {args.threads} is impossible: give 0 (all) or more")
    check_camera_flags(args)
    if args.export_dir and not args.export:
        raise ValueError("--export-dir needs --export FORMAT")
    if args.export and not args.export_dir:
        raise ValueError(f"--export {args.export} needs --export-dir DIR")
    if args.export and not args.camera_height > 0:
        raise ValueError(f"--camera-height {args.camera_height:g} is impossible: give metres > 0")
    for flag, folder in (("--overlay", args.overlay), ("--export-dir", args.export_dir)):
        if folder:
            try:
                Path(folder).mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ValueError(
                    f"{flag} {folder}: cannot create the folder ({exc.strerror})"
                ) from None


def overlay_paths(folder: Path, images: list[Path], example: Path | None = None) -> list[Path]:
    """Where each input's overlay goes: its path relative to the inputs' common folder, under
    ``folder``, so that two inputs of the same name in different folders keep both overlays
    (the bundled example goes to the top). ``.jpg`` replaces a JPEG suffix and follows any other.

    >>> [p.as_posix() for p in overlay_paths(Path("out"), [Path("/d/a/x.jpg"), Path("/d/b/x.png")])]
    ['out/a/x.jpg', 'out/b/x.png.jpg']
    """
    resolved = [p.resolve() for p in images]
    others = [r.parent for p, r in zip(images, resolved) if p != example]
    base = Path(os.path.commonpath(others)) if others else None
    out = []
    for p, r in zip(images, resolved):
        rel = Path(p.name) if p == example or base is None else r.relative_to(base)
        name = rel.stem + ".jpg" if rel.suffix.lower() in (".jpg", ".jpeg") else rel.name + ".jpg"
        out.append(folder / rel.parent / name)
    return out


def _set_threads(n: int) -> None:
    """Torch's intra-op threads, where torch is there (ONNX Runtime takes its own default)."""
    import importlib.util

    if importlib.util.find_spec("torch") is not None:
        import torch

        torch.set_num_threads(n)


def _cmd_calibrate(args) -> int:
    try:
        _check_arguments(args)
    except (ValueError, UsageError) as exc:
        print(f"photocal calibrate: error: {exc}", file=sys.stderr)
        return 2
    paths = list(args.paths)
    example = None
    if args.example:
        from ..calibrator import example_photo_path

        example = example_photo_path()
        paths.insert(0, str(example))
    if not paths:
        print(
            "photocal calibrate: error: give images, folders or globs (or --example)",
            file=sys.stderr,
        )
        return 2
    from tqdm import tqdm

    from ..calibrator import Calibrator
    from ..overlay import write_overlay

    if args.threads:
        _set_threads(args.threads)
    files, errors = expand_inputs(paths)
    overlays = (
        dict(zip(files, overlay_paths(Path(args.overlay), files, example))) if args.overlay else {}
    )
    failed = done_before = 0
    for raw, msg in errors:
        failed += 1
        if args.json:
            print(json.dumps({"path": raw, "error": msg}), flush=True)
        else:
            print(f"photocal: error: {msg}", file=sys.stderr)
    record = None
    if args.output:
        done = _finished_paths(Path(args.output))
        if done:
            before = len(files)
            files = [f for f in files if str(f) not in done]
            done_before = before - len(files)
            print(
                f"photocal: {done_before} inputs already in {args.output}, skipped",
                file=sys.stderr,
            )
        Path(args.output).parent.mkdir(parents=True, exist_ok=True)
        record = open(args.output, "a")  # noqa: SIM115 - closed below
    calibrated = 0
    exported = _earlier_results(Path(args.output)) if args.export and args.output else []
    if files:
        calib = Calibrator.load(args.model, refine=not args.no_refine, backend=args.backend)
        vfov = math.radians(args.vfov_deg) if args.vfov_deg else None
        roll = math.radians(args.roll_deg) if args.roll_deg is not None else None
        pitch = math.radians(args.pitch_deg) if args.pitch_deg is not None else None

        def run(path: Path):
            try:
                est = calib.calibrate(
                    path,
                    use_exif=not args.no_exif,
                    vfov=vfov,
                    focal_px=args.focal_px,
                    roll=roll,
                    pitch=pitch,
                )
                if path in overlays:
                    write_overlay(path, est, overlays[path])
                return est.to_json(), None
            except (ValueError, OSError) as exc:
                return None, str(exc)

        bar = tqdm(
            total=len(files),
            desc="calibrating",
            unit="img",
            file=sys.stderr,
            disable=args.quiet or len(files) < 2,
        )
        # Decoding runs in threads (PIL releases the GIL); the network sees one image at a time.
        with ThreadPoolExecutor(max_workers=max(1, args.threads or 2)) as pool:
            for path, (result, error) in zip(files, pool.map(run, files)):
                bar.update(1)
                if record is not None:
                    record.write(json.dumps(result or {"path": str(path), "error": error}) + "\n")
                    record.flush()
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
                        bar.write(f"photocal: warning: {path}: {w}", file=sys.stderr)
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
        written = export(usable, args.export, args.export_dir, camera_height=args.camera_height)
        print(
            f"photocal: {len(usable)} camera{'s' * (len(usable) != 1)} exported as "
            f"{args.export}: {len(written)} file{'s' * (len(written) != 1)} in {args.export_dir}",
            file=sys.stderr,
        )
    return failed


def _earlier_results(path: Path) -> list[dict]:
    """The successful results an earlier run left in ``--output`` (for batch exports, which
    hold every camera of the run)."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and "error" not in row and "path" in row:
            rows.append(row)
    return rows


def _finished_paths(path: Path) -> set[str]:
    """Inputs with a successful result in an earlier ``--output`` file (failures are retried).

    A last line cut short by an interrupted run is dropped from the file (and said on stderr),
    so that the lines appended next start on a line of their own.
    """
    if not path.exists():
        return set()
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        keep = data.rfind(b"\n") + 1
        with open(path, "r+b") as f:
            f.truncate(keep)
        print(
            f"photocal: {path}: dropped a partial last line left by an interrupted run",
            file=sys.stderr,
        )
        data = data[:keep]
    return {row["path"] for row in _earlier_results(path)}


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
        help="run the network on PyTorch or ONNX Runtime (default: torch where installed; "
        "an .onnx model runs on onnx)",
    )
    c.add_argument(
        "--no-exif",
        action="store_true",
        help="ignore the EXIF focal length (by default it is the field of view's "
        "prior, sigma 2 %%, where the file's dimensions are consistent with it)",
    )
    c.add_argument(
        "--use-exif", action="store_true", help="the default, kept for old scripts (no effect)"
    )
    c.add_argument("--vfov-deg", type=float, help="known vertical field of view (degrees)")
    c.add_argument("--focal-px", type=float, help="known focal length in pixels")
    c.add_argument("--roll-deg", type=float, help="known roll (e.g. from the phone's gravity)")
    c.add_argument("--pitch-deg", type=float, help="known pitch (e.g. from the phone's gravity)")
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
        type=float,
        default=1.6,
        metavar="M",
        help="the camera's height above the ground in exports, metres (default 1.6)",
    )
    c.add_argument("--threads", type=int, default=0, help="CPU threads (default: all)")
    c.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=_cmd_calibrate)
