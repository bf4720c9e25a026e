"""The ``dualshield`` command line: one subcommand per module of this package.

Each subcommand module has a one-line docstring (its help), ``add_arguments(parser)`` that
declares its flags and sets ``parser.set_defaults(func=...)``, and nothing heavy at import.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

SUBCOMMANDS = {
    "run": "dualshield.run",
    "precompute": "dualshield.precompute",
    "bench": "dualshield.bench",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dualshield", description="DualShield U-turn experiments.")
    commands = parser.add_subparsers(dest="command", required=True)
    for name, module_name in SUBCOMMANDS.items():
        module = importlib.import_module(module_name)
        module.add_arguments(commands.add_parser(name, help=module.__doc__.strip().splitlines()[0]))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
