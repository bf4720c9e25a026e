"""The ``dualshield`` command line: one subcommand per module of this package.

Each subcommand module has a one-line docstring (its help), ``add_arguments(parser)`` that
declares its flags and sets ``parser.set_defaults(func=...)``, and nothing heavy at import.

Bad input of any kind (a flag argparse refuses, or a ``ValueError`` / ``OSError`` raised by
the subcommand) ends in one line, ``dualshield <cmd>: error: <message>``, on stderr and exit
status 2; ``--debug`` (before or after the subcommand) shows the traceback instead.
Before a subcommand that plans (``run``, ``bench``, ``tune``, ``figures``) runs, :func:`main` calls
:func:`planners.enable_fast_noise`, which opts this process into JAX's straight-line lowering
of its random hash on the CPU: the same bits, faster noise.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

SUBCOMMANDS = {
    "run": "dualshield.run",
    "precompute": "dualshield.precompute",
    "bench": "dualshield.bench",
    "tune": "dualshield.tune",
    "figures": "dualshield.paper_figures",
    "explain": "dualshield.explain",
}
PLANNING_SUBCOMMANDS = ("run", "bench", "tune", "figures")
USAGE_ERROR = 2  # argparse's exit status for bad input


class UsageError(Exception):
    """Bad input, reported as ``<prog>: error: <message>``."""

    def __init__(self, prog: str, message: str) -> None:
        super().__init__(message)
        self.prog = prog


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line (no usage block) and reach :func:`main`."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(self.prog, message)


def integer_at_least(low: int) -> Callable[[str], int]:
    """An argparse ``type=`` for integers ``>= low``, refused before any work starts."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    return parse


def positive_number(text: str) -> float:
    """An argparse ``type=`` for a finite number > 0 (a horizon in s, a frame rate)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


positive_int = integer_at_least(1)
seed_int = integer_at_least(0)  # numpy's and gymnasium's seeds are non-negative


def check_writable_directory(directory: Path, flag: str) -> None:
    """``ValueError`` unless ``directory``, or its nearest ancestor that exists (it will be
    created below it), is a writable directory: checked before the work, not after it."""
    directory = Path(directory)
    existing = next(path for path in (directory, *directory.absolute().parents) if path.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK):
        raise ValueError(f"{flag} {directory} cannot be written: {existing} is not a writable directory")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="dualshield", description="DualShield U-turn experiments.")
    debug_help = "show the traceback of an error instead of one line"
    parser.add_argument("--debug", action="store_true", help=debug_help)
    commands = parser.add_subparsers(dest="command", required=True)
    for name, module_name in SUBCOMMANDS.items():
        module = importlib.import_module(module_name)
        command = commands.add_parser(name, help=module.__doc__.strip().splitlines()[0])
        # SUPPRESS: when absent here the global flag's value stands.
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=debug_help)
        module.add_arguments(command)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line on ``argv`` (default ``sys.argv[1:]``); return the exit status."""
    # pygame greets on import (and so would every benchmark worker, which inherits the
    # environment); this process is the CLI's own, so quieting it is the CLI's call.
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        args = build_parser().parse_args(argv)
    except UsageError as error:
        return _report(error.prog, str(error))
    if args.command in PLANNING_SUBCOMMANDS:
        from planners import enable_fast_noise

        enable_fast_noise()
    try:
        return int(args.func(args) or 0)
    except (ValueError, OSError) as error:
        if args.debug:
            raise
        return _report(f"dualshield {args.command}", str(error) or type(error).__name__)


def _report(prog: str, message: str) -> int:
    """Print ``<prog>: error: <message>`` as one line on stderr; return argparse's status."""
    print(f"{prog}: error: {' '.join(message.split())}", file=sys.stderr)
    return USAGE_ERROR


if __name__ == "__main__":
    sys.exit(main())
