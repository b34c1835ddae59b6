"""JSON Lines files as photocal's batch outputs use them: whole lines only, a last line that an
interrupted run cut short repaired, one line appended at a time.

>>> import tempfile, pathlib
>>> p = pathlib.Path(tempfile.mkdtemp()) / "a.jsonl"
>>> _ = p.write_text('{"a": 1}\\n{"a": 2}\\n{"a"')
>>> repair_jsonl(p), read_jsonl(p), p.read_text()
(True, [{'a': 1}, {'a': 2}], '{"a": 1}\\n{"a": 2}\\n')
>>> _ = p.write_text('{"a": 1}\\n{"a": 2}')  # whole, only its newline missing: kept
>>> repair_jsonl(p), p.read_text()
(False, '{"a": 1}\\n{"a": 2}\\n')
"""

from __future__ import annotations

import json
import os
from pathlib import Path

__all__ = ["read_json", "read_jsonl", "repair_jsonl", "append_jsonl", "check_jsonl"]


def read_json(path: str | Path, what: str = "JSON file"):
    """The JSON value in ``path``; ``ValueError`` naming the file and saying it is missing or
    not readable as ``what``."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such {what}") from None
    except (OSError, ValueError) as exc:  # UnicodeDecodeError, JSONDecodeError are ValueErrors
        raise ValueError(f"{path}: not a readable {what} ({exc})") from None


def read_jsonl(path: str | Path) -> list:
    """The rows of ``path`` (none when it does not exist); a damaged line is skipped."""
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut short by an interruption
            continue
    return rows


def check_jsonl(path: str | Path) -> None:
    """Raise ``ValueError`` unless ``path`` is missing, empty or JSON Lines (every whole line a
    JSON value; the last may be cut short): an output file is appended to, so anything else —
    a folder, a photo, notes — would be damaged."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a folder, not a JSON Lines file")
    if not path.exists():
        return
    data = path.read_bytes()
    lines = data.split(b"\n")
    whole = lines[:-1] if not data.endswith(b"\n") else lines
    for number, line in enumerate(whole, 1):
        if not line.strip():
            continue
        try:
            json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise ValueError(
                f"{path} is not a JSON Lines file (line {number}): refusing to append to it"
            ) from None


def repair_jsonl(path: str | Path) -> bool:
    """Make ``path`` end on a line break, so that lines appended next start on a line of their
    own: a last line cut short by an interruption is cut off (True), a whole last line that
    lacks only its newline gets one."""
    path = Path(path)
    if not path.exists():
        return False
    data = path.read_bytes()
    if not data or data.endswith(b"\n"):
        return False
    last = data[data.rfind(b"\n") + 1 :]
    try:
        json.loads(last)
    except (json.JSONDecodeError, UnicodeDecodeError):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)
        return True
    with open(path, "ab") as f:
        f.write(b"\n")
    return False


def append_jsonl(path: str | Path, row, durable: bool = False) -> None:
    """Append one row; ``durable`` waits until it is on disk (fsync)."""
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        if durable:
            os.fsync(f.fileno())
