"""``hil benchmark NAME``: measured speed, tracking and robustness figures (table or ``--json``)."""

from __future__ import annotations

import importlib

# Modules that add a benchmark, each with register(subparsers).
BENCHMARK_MODULES = (
    "hil.benchmarks.tracking",
    "hil.benchmarks.speed",
    "hil.benchmarks.loop",
    "hil.benchmarks.faults",
    "hil.benchmarks.design",
)


def register(subparsers) -> None:
    parser = subparsers.add_parser("benchmark", help="run a benchmark and print a table or JSON")
    bench_sub = parser.add_subparsers(dest="benchmark", metavar="NAME")
    for name in BENCHMARK_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        module.register(bench_sub)
    parser.set_defaults(handler=lambda args: parser.print_help() or 2)
