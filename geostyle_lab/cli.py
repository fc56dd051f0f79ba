"""The ``geostyle`` command line.

User errors (:class:`geostyle_lab.errors.GeoStyleError`) print one line on stderr and exit
with code 2, without a traceback. Sub-commands live in :mod:`geostyle_lab.commands`.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import sys
import warnings

from geostyle_lab import __version__
from geostyle_lab.commands import COMMANDS
from geostyle_lab.errors import GeoStyleError, describe_write_error


def _named_command(argv: list[str]) -> str | None:
    """The command that ``argv`` names: its first word that is not an option (None: none)."""
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in COMMANDS else None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; with ``argv``, only the command it names is imported (the others: their line)."""
    parser = argparse.ArgumentParser(
        prog="geostyle",
        description="Image-guided geometric stylization of 3D meshes (GeoStyle).",
    )

    parser.add_argument("--version", action="version", version=f"geostyle_lab {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    named = _named_command(argv) if argv is not None else None
    for name, line in COMMANDS.items():
        if argv is not None and name != named:
            sub.add_parser(name, help=line)
            continue
        module = importlib.import_module(f"geostyle_lab.commands.{name.replace('-', '_')}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    saved_format = warnings.formatwarning
    _one_line_warnings(args.command)
    try:
        return _run(args)
    finally:
        warnings.formatwarning = saved_format


def _run(args) -> int:
    try:
        return int(args.func(args) or 0)
    except GeoStyleError as exc:
        print(f"geostyle {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a failed read or write the command did not name itself
        if getattr(exc, "filename", None) is None:
            raise
        writing = (errno.ENOSPC, errno.EFBIG, errno.EROFS, errno.EDQUOT, errno.ENOTDIR, errno.EISDIR)
        line = describe_write_error(exc) if exc.errno in writing else f"{exc.filename}: {exc.strerror}"
        print(f"geostyle {args.command}: error: {line}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"geostyle {args.command}: interrupted", file=sys.stderr)
        return 130


def _one_line_warnings(command: str) -> None:
    """Warnings print as one stderr line ``geostyle CMD: warning: message`` (no source line)."""

    def format_warning(message, category, filename, lineno, line=None):
        text = " ".join(str(message).split())
        return f"geostyle {command}: warning: {text}\n"

    warnings.formatwarning = format_warning


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
