"""Labelled folders (docs/CONVENTIONS.md): images plus ``labels.json``, a list of
``{"file", "vfov_deg", "pitch_deg", "roll_deg"[, "scene"]}``, ``file`` relative to the folder."""

from __future__ import annotations

import json
import math
from pathlib import Path

from ..imageio import IMAGE_SUFFIXES

__all__ = ["load_labels"]

REQUIRED = ("file", "vfov_deg", "pitch_deg", "roll_deg")


def load_labels(folder: str | Path, ignore: str | Path | None = None) -> list[dict]:
    """Validated label records, in file order. Raises ``ValueError`` with a one-line message.

    Every image in the folder must have a label; images under ``ignore`` (e.g. a report folder
    written inside it) are not looked at.
    """
    folder = Path(folder)
    ignore = Path(ignore).resolve() if ignore else None
    if not folder.is_dir():
        raise ValueError(f"{folder}: no such folder")
    path = folder / "labels.json"
    if not path.exists():
        raise ValueError(
            f"{folder}: no labels.json (a labelled folder holds images and a "
            "labels.json listing their cameras; see docs/CONVENTIONS.md)"
        )
    try:
        records = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(
            f"{path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})"
        ) from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    if not isinstance(records, list):
        raise ValueError(
            f"{path}: must hold a JSON list of label objects, got {type(records).__name__}"
        )
    if not records:
        raise ValueError(f"{path}: lists no images")
    seen = set()
    for i, r in enumerate(records):
        where = f"{path}: entry {i}"
        if not isinstance(r, dict):
            raise ValueError(f"{where}: must be an object, got {type(r).__name__}")
        missing = [k for k in REQUIRED if k not in r]
        if missing:
            raise ValueError(f"{where}: missing {', '.join(repr(k) for k in missing)}")
        for k in REQUIRED[1:]:
            v = r[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{where}: {k} must be a finite number, got {v!r}")
        if not 0 < r["vfov_deg"] < 180 or abs(r["pitch_deg"]) >= 90:
            raise ValueError(
                f"{where}: impossible camera (vfov {r['vfov_deg']}, pitch {r['pitch_deg']})"
            )
        if not isinstance(r["file"], str) or not r["file"]:
            raise ValueError(f"{where}: file must be a path within the folder, got {r['file']!r}")
        if Path(r["file"]).is_absolute() or ".." in Path(r["file"]).parts:
            raise ValueError(
                f"{where}: {r['file']!r} lies outside {folder}: a labelled folder names its own "
                "images, relative to it"
            )
        if r["file"] in seen:
            raise ValueError(f"{where}: {r['file']!r} is listed twice")
        seen.add(r["file"])
        if not (folder / r["file"]).is_file():
            raise ValueError(f"{where}: image {r['file']!r} not found in {folder}")
    unlabelled = sorted(
        str(p.relative_to(folder))
        for p in folder.rglob("*")
        if p.is_file()
        and p.suffix.lower() in IMAGE_SUFFIXES
        and not p.name.startswith(".")
        and str(p.relative_to(folder)) not in seen
        and not (ignore and p.resolve().is_relative_to(ignore))
    )
    if unlabelled:
        raise ValueError(
            f"{folder}: {len(unlabelled)} image(s) have no entry in labels.json, "
            f"e.g. {unlabelled[0]!r}"
        )
    return records
