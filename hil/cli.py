"""The ``hil`` command: one entry point for running, designing, recording and benchmarking.

Each subcommand lives in its own module under :mod:`hil.commands` (benchmarks under
:mod:`hil.benchmarks`) and exposes ``register(subparsers)``; heavy imports happen inside the
handlers so ``hil --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from drivers.errors import BenchError
from rc.errors import RCParameterError

# Modules that add subcommands, in the order ``hil --help`` lists them.
COMMAND_MODULES = (
    "hil.commands.run",
    "hil.commands.design",
    "hil.commands.scenarios",
    "hil.commands.benchmark",
    "hil.commands.view",
    "hil.commands.report",
    "hil.commands.bench",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hil",
        description="Ventilator repetitive-control bench: run, identify, design, benchmark.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # a command not built yet; its absence must not break the others
                continue
            raise
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except BenchError as exc:
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except RCParameterError as exc:  # a design, profile or controller parameter: user input
        print(f"hil {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"hil {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
