"""What the command-line modules share: the one-line-error parser, usage errors, argument types.

Exit status: 0 success, 1 some input failed, 2 usage error. Errors are one line on stderr.
"""

from __future__ import annotations

import argparse

__all__ = ["Parser", "UsageError", "size", "triple"]


class UsageError(Exception):
    """A bad flag or value: one line on stderr, exit status 2, before any work."""


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit status 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, got '{text}'") from None
    if w < 1 or h < 1 or w * h > 100_000_000:
        raise argparse.ArgumentTypeError(f"size {w}x{h} is out of range")
    return w, h


def triple(text: str) -> tuple[float, float, float]:
    try:
        parts = tuple(float(x) for x in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected VFOV,PITCH,ROLL in degrees, got {text!r}")
    return parts
