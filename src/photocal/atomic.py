"""Files written whole or not at all: a killed process leaves the old file, or none, under the
name, never half a one (a write to a hidden name beside it, then ``os.replace``)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_path", "same_file", "write_atomic"]


@contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """A path beside ``target`` to write to; it becomes ``target`` when the block ends, and is
    removed if the block raises."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(f".{target.name}.partial")
    try:
        yield partial
        os.replace(partial, target)
    finally:
        partial.unlink(missing_ok=True)


def write_atomic(path: str | Path, data: bytes) -> None:
    """``data`` written to ``path`` whole or not at all."""
    with atomic_path(path) as partial:
        partial.write_bytes(data)


def same_file(a: str | Path, b: str | Path) -> bool:
    """Whether paths ``a`` and ``b`` name one file (so that writing ``a`` would replace ``b``):
    the same path once links are followed, or, both existing, one file by its device and
    inode, as a hard link is."""
    a, b = Path(a), Path(b)
    if a.resolve() == b.resolve():
        return True
    return a.exists() and b.exists() and os.path.samefile(a, b)
