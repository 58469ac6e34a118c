"""``hil benchmark NAME``: measured speed, tracking and robustness figures (table or ``--json``)."""

from __future__ import annotations

# (benchmark, module that registers it, its one-line help), in the order ``--help`` lists them;
# a module is imported only when its benchmark is run (tests check the help against it).
BENCHMARKS = (
    (
        "tracking",
        "hil.benchmarks.tracking",
        "RC against the integral controller: paper patients x rise times, and 21 ISO cases",
    ),
    (
        "speed",
        "hil.benchmarks.speed",
        "direct-loop speed vs real time, per-step costs, design time",
    ),
    (
        "loop",
        "hil.benchmarks.loop",
        "the loop over CAN + serial on the embedded rig: lockstep speed, real-time latency",
    ),
    (
        "faults",
        "hil.benchmarks.faults",
        "every injected fault through the safety monitor: detection, peak p_aw, recovery",
    ),
    (
        "design",
        "hil.benchmarks.design",
        "identification + design over K seeds on the shipped plant and variants",
    ),
    (
        "campaign",
        "hil.benchmarks.campaign",
        "batched kernel vs the scalar direct loop per core, numpy vs numba, 1 vs 2 workers",
    ),
    (
        "spontaneous",
        "hil.benchmarks.spontaneous",
        "integral, fixed-period RC and triggered RC on breathing patients",
    ),
)
# Kept for callers that iterate the modules.
BENCHMARK_MODULES = tuple(module for _, module, _ in BENCHMARKS)


def register(subparsers) -> None:
    from hil.cli import add_lazy_commands

    parser = subparsers.add_parser("benchmark", help="run a benchmark and print a table or JSON")
    bench_sub = parser.add_subparsers(dest="benchmark", metavar="NAME")
    add_lazy_commands(bench_sub, BENCHMARKS)
    parser.set_defaults(handler=lambda args: parser.print_help() or 2)
