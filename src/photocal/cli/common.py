"""What the command-line modules share: the one-line-error parser, usage errors, argument types.

Exit status: 0 success, 1 some input failed, 2 usage error. Errors are one line on stderr: a
usage error is prefixed with the command, as argparse does (``photocal search: error: ...``), an
error met while working with ``photocal: error:``.
"""

from __future__ import annotations

import argparse

__all__ = [
    "IMAGE_OUTPUTS",
    "RENDER_OUTPUTS",
    "Parser",
    "UsageError",
    "finite",
    "flag_error",
    "output_file",
    "size",
    "triple",
    "threads",
    "check_camera_flags",
    "set_threads",
]


# What an image written by a command may be named (PIL's writers; .npy and the like are not).
IMAGE_OUTPUTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")
RENDER_OUTPUTS = (*IMAGE_OUTPUTS, ".exr")  # a composite may also be kept linear, as EXR


class UsageError(Exception):
    """A bad flag or value: one line on stderr, exit status 2, before any work."""


class Parser(argparse.ArgumentParser):
    """Errors in one line (exit status 2); options spelt out (an abbreviation could silently
    mean another option, e.g. an old ``--admin-token`` taken for ``--admin-token-file``)."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)
        self.set_defaults(command_prog=self.prog)  # the deepest subcommand's wins

    def error(self, message):  # one line, exit status 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def set_threads(n: int) -> None:
    """Torch's intra-op threads, where torch is in use (imported by the model's loading): the
    ONNX backend takes its count when its session is made, and importing torch for it alone
    would cost seconds."""
    import sys

    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)


def flag_error(flag: str, value, exc: Exception) -> str:
    """``exc``'s message for the file given to ``flag``, the flag and the path said once (the
    readers start their messages with the path, spelt as given or normalised).

    >>> flag_error("--light", "./a.jpg", ValueError("a.jpg: no such file"))
    '--light ./a.jpg: no such file'
    """
    from pathlib import Path

    said = str(exc)
    for prefix in (f"{value}: ", f"{Path(value)}: "):
        said = said.removeprefix(prefix)
    return f"{flag} {value}: {said}"


def output_file(flag: str, path, suffixes=(), inputs=()) -> None:
    """Refuse, before any work, an output ``path`` (given to ``flag``) that cannot be written:
    its folder is made, as the writers would, and a scratch file tried in it (permission bits
    do not say: root passes them, and /proc or a read-only mount still refuse). With
    ``suffixes`` its name must end in one of them; it must not be one of the ``inputs`` (the
    files the command reads: an output never replaces them)."""
    import tempfile
    from pathlib import Path

    from ..atomic import same_file

    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{flag} {path}: is a folder: give a file name")
    if suffixes and path.suffix.lower() not in suffixes:
        raise UsageError(
            f"{flag} {path}: unsupported output format '{path.suffix}' (give "
            f"{', '.join(suffixes[:-1])} or {suffixes[-1]})"
            if len(suffixes) > 1
            else f"{flag} {path}: give a {suffixes[0]} file"
        )
    for given in inputs:
        if given is not None and same_file(path, given):
            raise UsageError(f"{flag} {path}: would overwrite the input {given}: give another name")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path.parent):
            pass
    except OSError as exc:
        raise UsageError(f"{flag} {path}: cannot write there ({exc.strerror})") from None


def finite(text: str) -> float:
    """A number flag: finite (``inf`` and ``nan`` parse as floats and then poison the work)."""
    import math

    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"{text} is not a finite number")
    return x


def threads(text: str) -> int:
    """``--threads``: 0 for all, or a count (at most the cores this process may use: more only
    make the threads wait on each other)."""
    import os

    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"{n} is impossible: give 0 (all) or more")
    return min(n, len(os.sched_getaffinity(0)))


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


FLAG_NAMES = {
    "vfov": "--vfov-deg",
    "focal_px": "--focal-px",
    "roll": "--roll-deg",
    "pitch": "--pitch-deg",
}


def check_camera_flags(args) -> None:
    """A usage error (exit 2, before any work) for impossible or conflicting camera flags:
    ``camera.check_given`` on whichever of ``--vfov-deg``, ``--focal-px``, ``--roll-deg`` and
    ``--pitch-deg`` the command has and was given."""
    import math

    from ..camera import check_given

    def rad(name):
        v = getattr(args, name, None)
        return None if v is None else math.radians(v)

    try:
        check_given(
            vfov=rad("vfov_deg"),
            focal_px=getattr(args, "focal_px", None),
            roll=rad("roll_deg"),
            pitch=rad("pitch_deg"),
            names=FLAG_NAMES,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
