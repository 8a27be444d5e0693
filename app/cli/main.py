"""The ``ellipsafe`` command line: ``run`` (headless), ``serve`` (browser demo), ``bench``,
``sweep`` and ``fit-robot``, one module of :mod:`app.cli` each.

Building the parser imports nothing heavy (``ellipsafe --help`` and a bad argument answer at
once); a sub-command imports what it runs when it starts. Bad input (a file, an argument) prints
one line naming what is wrong and exits with code 2.
"""

from __future__ import annotations

import argparse
import sys

from app.cli import bench, fit_robot, run, serve, sweep
from planner.exceptions import EllipsafeError

EXIT_USAGE = 2


class _OneLineParser(argparse.ArgumentParser):
    """argparse with one line on bad arguments (no usage dump), exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def build_parser() -> argparse.ArgumentParser:
    """The ``ellipsafe`` parser with every sub-command."""
    parser = _OneLineParser(
        prog="ellipsafe",
        description="Online collision-free trajectory generation in ellipsoid coordinates.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for command in (run, serve, bench, sweep, fit_robot):
        command.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default: the command line), run the sub-command, return its exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except EllipsafeError as exc:
        print(f"ellipsafe: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # e.g. the disk filled up while writing the results
        print(f"ellipsafe: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
