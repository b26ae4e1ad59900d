"""The ``facesynth`` command line: one verb per pipeline stage.

Each verb lives in its own module under :mod:`facesynth.commands`, which adds its parser with
``add_parser(subparsers)`` and imports heavy dependencies only when it runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from ._core import ConvergenceError, FormatError

#: Verbs in the order the pipeline runs them (module names under facesynth.commands).
COMMANDS = (
    "simulate",
    "simulate_corpus",
    "build",
    "register",
    "filter",
    "segment",
    "library",
    "synth",
    "render",
    "demo",
    "batch",
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every available verb."""
    parser = argparse.ArgumentParser(
        prog="facesynth",
        description="Speech-driven 3D face synthesis from 3D video (Ypsilos et al.).",
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"facesynth {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        module_name = f"facesynth.commands.{name}"
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as missing:
            if missing.name == module_name:
                continue  # that stage is not part of this build yet
            raise
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line; returns the exit status (0 success, 2 bad input or data)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.run(args)
    except (ValueError, OSError, FormatError, ConvergenceError) as err:
        print(f"facesynth {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"facesynth {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
