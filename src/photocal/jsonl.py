"""JSON Lines files as photocal's batch outputs use them: whole lines only, a last line that an
interrupted run cut short repaired, one line appended at a time.

>>> import tempfile, pathlib
>>> p = pathlib.Path(tempfile.mkdtemp()) / "a.jsonl"
>>> _ = p.write_text('{"a": 1}\\n{"a": 2}\\n{"a"')
>>> repair_jsonl(p), read_jsonl(p), p.read_text()
(True, [{'a': 1}, {'a': 2}], '{"a": 1}\\n{"a": 2}\\n')
"""

from __future__ import annotations

import json
import os
from pathlib import Path

__all__ = ["read_jsonl", "repair_jsonl", "append_jsonl"]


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


def repair_jsonl(path: str | Path) -> bool:
    """Cut a partial last line from ``path``, so that lines appended next start on a line of
    their own; True when there was one."""
    path = Path(path)
    if not path.exists():
        return False
    data = path.read_bytes()
    if not data or data.endswith(b"\n"):
        return False
    with open(path, "r+b") as f:
        f.truncate(data.rfind(b"\n") + 1)
    return True


def append_jsonl(path: str | Path, row, durable: bool = False) -> None:
    """Append one row; ``durable`` waits until it is on disk (fsync)."""
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        if durable:
            os.fsync(f.fileno())
