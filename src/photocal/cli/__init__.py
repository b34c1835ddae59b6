"""The ``photocal`` command line.

Exit status: 0 success, 1 some input failed, 2 usage error (141 when the reader of the output
went away, as for Unix tools). Errors are one line on stderr.
Each module of this package registers its subcommands the same way, ``register(sub)``; a
subcommand that needs an optional side declares it (``photocal.extras.needs``) and is checked
before it does any work.
"""

from __future__ import annotations

import argparse
import errno
import os
import signal
import sys

from ..extras import check_needs
from . import apps, calibrate, catalog, data, evaluate, explain, model, serve, study, train
from .common import Parser, UsageError

__all__ = ["main", "build_parser"]

# In the order ``photocal --help`` lists them.
COMMANDS = (calibrate, catalog, evaluate, explain, apps, serve, study, data, model, train)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="photocal", description="Single-image camera calibration.")
    p.add_argument("--version", action="version", version=_version())
    sub = p.add_subparsers(dest="command", parser_class=Parser, required=True)
    for module in COMMANDS:
        module.register(sub)
    return p


def _version() -> str:
    from .. import __version__

    return f"photocal {__version__}"


# An operating system's error on a path, as what to fix there
_OS_ERRORS = {
    errno.EEXIST: "already exists, and is not a folder",
    errno.ENOTDIR: "a file stands where a folder is needed",
    errno.ENOENT: "no such file or folder",
    errno.EACCES: "permission denied",
    errno.ENOSPC: "no space left on the device",
    errno.EROFS: "on a read-only file system",
}


def _said(exc: Exception) -> str:
    """One line for an error: an ``OSError`` on a path names the path and the problem."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.errno in _OS_ERRORS:
        return f"{exc.filename}: {_OS_ERRORS[exc.errno]}"
    return str(exc)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    given = list(sys.argv[1:] if argv is None else argv)
    args, unknown = parser.parse_known_args(given)
    if unknown:  # said by the subcommand they were given to, as its own usage errors are
        first = min(given.index(u) for u in unknown if u in given) if given else 0
        before = args.command not in given or first < given.index(args.command)
        prog = "photocal" if before else args.command_prog
        parser.exit(2, f"{prog}: error: unrecognized arguments: {' '.join(unknown)}\n")
    args.argv = given
    try:
        check_needs(args)
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"{getattr(args, 'command_prog', 'photocal')}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (``| head``): stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no error at exit's flush
        return 128 + signal.SIGPIPE
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"photocal: error: {_said(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("photocal: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
