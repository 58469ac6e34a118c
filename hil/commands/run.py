"""``hil run``: the RC beside the integral controller on a (virtual) patient, breath by breath."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from hil.commands._options import (
    add_fault_options,
    add_plant_options,
    add_record_options,
    close_sinks,
    open_sinks,
    resolve_fault_factory,
    resolve_plant_factory,
    resolve_scenario,
)

DEFAULT_SCENARIO = "pediatric"
DEFAULT_BREATHS = 20


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "run",
        help="run the RC beside the integral controller and report per-breath errors",
        description="Run the repetitive controller (shipped default design unless --design) and "
        "the integral controller C(z) = 0.01257/(z-1) on one scenario, one after the other from "
        "the same seed, and print the error 2-norm per breath at the sensor and at the patient.",
    )
    add_plant_options(parser, DEFAULT_SCENARIO)
    parser.add_argument(
        "--controller",
        choices=("both", "rc", "integral"),
        default="both",
        help="which controller(s) to run (default both)",
    )
    parser.add_argument(
        "--breaths", type=int, default=DEFAULT_BREATHS, help=f"breaths (default {DEFAULT_BREATHS})"
    )
    parser.add_argument(
        "--design", metavar="FILE", help="RC design file (default: the shipped one)"
    )
    parser.add_argument(
        "--rise-time", type=float, metavar="S", help="target rise/fall time, s (default: scenario)"
    )
    parser.add_argument(
        "--pilot-line-delay",
        type=int,
        default=0,
        metavar="SAMPLES",
        help="track at the patient: the controller follows the target delayed by the pilot "
        "line's delay, so the true airway pressure (which the sensor shows that much later) "
        "follows the target; 6 on the virtual rig (default 0: track the measured pressure, as "
        "the paper does)",
    )
    parser.add_argument(
        "--rig",
        default="embedded",
        metavar="embedded|direct|RIG.toml",
        help="where the loop runs: 'embedded' (default: the virtual rig in this process, over "
        "python-can's virtual bus and a pty, through the real drivers, lockstep), 'direct' (plant "
        "and controller in-process, no wire: fastest) or a rig file "
        "(examples/rigs/: embedded, standalone over vcan, real hardware)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object, no table")
    add_fault_options(parser)
    add_record_options(parser)
    parser.set_defaults(handler=run_command)


def _run_one(rig_spec: str, run, kind: str, design, sinks, bar):
    """One controller's run behind the safety monitor, in-process or on a rig (the one place
    the two meet). A safety fault ends it with the rig in its safe state (SafetyFault, exit 3)."""
    from hil.session import run_controller

    if rig_spec == "direct":
        return run_controller(run, kind, design, sinks=sinks, on_breath=lambda m: bar.advance(1))
    from hil.loop import RunLog
    from hil.rig import open_rig, resolve_rig
    from hil.rig_loop import run_rig_loop
    from hil.safety import SafetyLimits, SafetyMonitor
    from hil.session import make_controller
    from virtual_bench.plant import build_plant

    config = resolve_rig(rig_spec)
    profile = run.profile
    # A virtual rig serves the scenario resolved here (with --set overrides and --plant).
    plant = build_plant(run.scenario, run.plant_factory) if config.kind == "embedded" else None
    controller = make_controller(kind, run.scenario, profile, design)
    n = run.n_breaths * profile.period_samples
    log = RunLog.for_profile(
        kind,
        profile,
        n,
        sinks=sinks,
        on_breath=lambda m: bar.advance(1),
        reference_shift=run.reference_shift,
    )
    limits = SafetyLimits()
    if config.clock == "lockstep":
        # no wall-clock deadline in lockstep: a status is stale only past the sample timeout
        limits = dataclasses.replace(limits, status_max_age_s=config.sensor.sample_timeout_s)
    with open_rig(config, plant=plant) as rig:
        monitor = SafetyMonitor(
            controller,
            peep=profile.peep,
            ipap=profile.ipap,
            ts=profile.ts,
            limits=limits,
            blower_status=rig.blower.status,
            emit=log.event,
            on_fault="end",
            period_samples=profile.period_samples,
            controller_name=kind,
        )
        return run_rig_loop(rig, monitor, log, n, seed=run.seed)


def _check_breaths(n: int) -> int:
    from drivers.errors import ConfigError

    if not 1 <= n <= 100_000:
        raise ConfigError(f"{n} breaths", where="--breaths", accepted="1 to 100000")
    return n


def run_command(args: argparse.Namespace) -> int:
    from rich.console import Console

    from hil.design_plots import design_plot_data
    from hil.metrics import convergence_breath
    from hil.progress import progress_bar
    from hil.recording import DESIGN_PLOTS_ATTACHMENT, design_plots_json, software_versions
    from hil.records import json_safe
    from hil.session import DirectRun, default_design_path, load_run_design

    n_breaths = _check_breaths(args.breaths)
    scenario = resolve_scenario(args.scenario, args.overrides)
    run = DirectRun(
        scenario=scenario,
        n_breaths=n_breaths,
        seed=args.seed,
        rise_time_s=args.rise_time,
        plant_factory=resolve_fault_factory(args, resolve_plant_factory(args.plant)),
        reference_shift=args.pilot_line_delay,
    )
    profile = run.profile  # validates the profile before anything is recorded
    if not 0 <= args.pilot_line_delay < profile.period_samples:
        from drivers.errors import ConfigError

        raise ConfigError(
            f"{args.pilot_line_delay} samples",
            where="--pilot-line-delay",
            accepted=f"0 to {profile.period_samples - 1} samples (less than one breath)",
        )
    controllers = ("integral", "rc") if args.controller == "both" else (args.controller,)
    design_path = Path(args.design) if args.design else default_design_path()
    design = load_run_design(design_path) if "rc" in controllers else None

    sinks = open_sinks(args, "run", lockstep=True)
    results = {}
    try:
        metadata = {
            "command": "hil run",
            "argv": sys.argv[1:],
            "scenario": dataclasses.asdict(scenario),
            "profile": {
                "peep_mbar": profile.peep,
                "ipap_mbar": profile.ipap,
                "period_samples": profile.period_samples,
                "inspiratory_samples": profile.inspiratory_samples,
                "rise_time_s": profile.rise_time_s,
                "ts_s": profile.ts,
            },
            "controllers": list(controllers),
            "breaths": n_breaths,
            "seed": args.seed,
            "plant": args.plant or "virtual_bench.plant:make_plant",
            "rig": args.rig,
            "faults": args.fault_options + ([args.faults] if args.faults else []),
            "pilot_line_delay_samples": args.pilot_line_delay,
            "design_file": str(design_path) if design else None,
            "versions": software_versions(),
        }
        attachments = {}
        if design is not None:
            attachments[design_path.name] = design_path.read_bytes()
            attachments[DESIGN_PLOTS_ATTACHMENT] = design_plots_json(design_plot_data(design))
        for sink in sinks:
            sink.start(metadata, attachments)
        with progress_bar(
            total=n_breaths * len(controllers), description="breaths", quiet=args.json
        ) as bar:
            for kind in controllers:
                results[kind] = _run_one(args.rig, run, kind, design, sinks, bar)
    finally:
        close_sinks(sinks)  # what was recorded stays recorded, whatever happened

    summary = {
        "scenario": scenario.name,
        "breaths": n_breaths,
        "seed": args.seed,
        "rise_time_s": profile.rise_time_s,
        "design": str(design_path) if design else None,
        "rig": args.rig,
        "faults": args.fault_options + ([args.faults] if args.faults else []),
        "events": {k: [dataclasses.asdict(e) for e in r.events] for k, r in results.items()},
        "speed_vs_real_time": {k: r.speed_vs_real_time for k, r in results.items()},
        "per_breath": {k: r.breaths for k, r in results.items()},
        "recording": str(sinks[0].path) if sinks and hasattr(sinks[0], "path") else None,
    }
    if "rc" in results:
        e2 = results["rc"].metric("e2_sensor")
        summary["rc_converged_breath"] = convergence_breath(e2)
        if "integral" in results:
            summary["ratio_final"] = float(results["integral"].metric("e2_sensor")[-1] / e2[-1])
    if args.json:
        print(json.dumps(json_safe(summary), allow_nan=False))
        return 0
    console = Console()
    if not console.is_terminal:
        console = Console(width=120)  # a log or a pipe: no need to squeeze the table
    _print_table(console, results, summary, profile)
    return 0


def _print_table(console, results, summary, profile) -> None:
    from rich.table import Table

    table = Table(
        title=f"{summary['scenario']}: error 2-norm per breath, mbar (rise time "
        f"{1000 * profile.rise_time_s:g} ms); tidal volume, mL",
        title_justify="left",
    )
    kinds = list(results)
    short = {"integral": "I", "rc": "RC"}
    table.add_column("breath", justify="right")
    for where in ("sensor", "patient"):
        for kind in kinds:
            table.add_column(f"{short[kind]} @{where}", justify="right")
        if len(kinds) == 2:
            table.add_column(f"I/RC @{where}", justify="right")
    for kind in kinds:
        table.add_column(f"{short[kind]} Vt", justify="right")
    n = min(len(r.breaths) for r in results.values())
    for b in range(n):
        row = [str(b + 1)]
        for where in ("sensor", "patient"):
            values = [results[kind].breaths[b][f"e2_{where}"] for kind in kinds]
            row += [f"{v:.2f}" for v in values]
            if len(kinds) == 2:
                row.append(f"{values[0] / values[1]:.1f}")
        row += [f"{results[kind].breaths[b]['tidal_volume']:.0f}" for kind in kinds]
        table.add_row(*row)
    console.print(table)
    if "ratio_final" in summary:
        console.print(
            "final breath: integral / RC error 2-norm at the sensor = "
            f"{summary['ratio_final']:.1f}x; RC within 10 % of its final error from breath "
            f"{summary['rc_converged_breath']}"
        )
    for kind, r in results.items():
        for e in r.events:
            if e.severity != "info":
                console.print(f"{kind} t={e.t:.3f} s {e.severity} {e.kind}: {e.message}")
    if summary["recording"]:
        console.print(f"recorded to {summary['recording']}  (hil view / hil report)")
