"""Command-line options shared by the commands that run a plant (run, identify, benchmarks), and
their resolution into the objects the runs take. Resolved once, here, at the edge."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drivers.errors import ConfigError
from hil.records import RecordSink
from virtual_bench.plant import PlantFactory, load_plant_factory, make_plant
from virtual_bench.scenarios import Scenario, get_scenario, parse_overrides, with_overrides


def add_plant_options(parser: argparse.ArgumentParser, default_scenario: str | None) -> None:
    if default_scenario is not None:
        parser.add_argument(
            "--scenario",
            default=default_scenario,
            help=f"named scenario (see `hil scenarios`) or a scenario TOML file "
            f"(default {default_scenario})",
        )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one scenario value, e.g. --set patient.compliance=0.02 (repeatable)",
    )
    parser.add_argument(
        "--plant",
        metavar="MODULE:FACTORY",
        help="your own plant model: factory(scenario) returns a virtual_bench Plant",
    )
    parser.add_argument("--seed", type=int, default=0, help="plant noise seed (default 0)")


def add_fault_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("fault injection (virtual rig)")
    group.add_argument(
        "--fault",
        dest="fault_options",
        action="append",
        default=[],
        metavar="KIND@START[-END][,k=v]",
        help="inject a fault, e.g. disconnect@6.3-8 or sensor_offset@10s-14s,offset_mbar=-3 "
        "(breaths, or seconds with 's'; repeatable; kinds in virtual_bench.faults)",
    )
    group.add_argument("--faults", metavar="FILE.toml", help="inject the faults of a schedule file")


def resolve_fault_factory(args: argparse.Namespace, factory: PlantFactory) -> PlantFactory:
    """``factory`` wrapped in a :class:`virtual_bench.faults.FaultyPlant` when faults are asked."""
    if not args.fault_options and not args.faults:
        return factory
    from virtual_bench.faults import (
        FaultSchedule,
        FaultyPlant,
        load_fault_file,
        schedules_from_options,
    )

    specs = schedules_from_options(args.fault_options).fault
    if args.faults:
        specs = load_fault_file(args.faults).fault + specs
    if any(f.kind == "rate" for f in specs):
        raise ConfigError(
            "a rate change needs a loop that changes the period mid-run",
            where="--fault rate",
            accepted="the other fault kinds here; rate changes in `hil benchmark faults`",
        )
    schedule = FaultSchedule(name="hil run", fault=specs)

    def faulty(scenario: Scenario):
        return FaultyPlant(factory(scenario), schedule, scenario.ventilation.period_s)

    return faulty


def add_record_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("recording and viewing")
    group.add_argument(
        "--record",
        metavar="FILE.mcap",
        help="MCAP file to record to (default: runs/<command>-<UTC time>-<pid>.mcap); written "
        "as FILE.partial.mcap until the run ends, which a killed run leaves behind",
    )
    group.add_argument("--no-record", action="store_true", help="do not record an MCAP file")
    group.add_argument("--rerun", action="store_true", help="show the run live in a Rerun viewer")
    group.add_argument("--rrd", metavar="FILE.rrd", help="save the Rerun recording to a file")
    group.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --record or --rrd file (else it is refused)",
    )


def resolve_scenario(name: str, overrides: list[str]) -> Scenario:
    scenario = get_scenario(name)
    return with_overrides(scenario, parse_overrides(overrides)) if overrides else scenario


def resolve_plant_factory(spec: str | None) -> PlantFactory:
    return make_plant if spec is None else load_plant_factory(spec)


def open_sinks(args: argparse.Namespace, prefix: str, *, lockstep: bool) -> list[RecordSink]:
    """The sinks asked for on the command line; prints where the MCAP file goes.

    Every destination is checked before any is created: an existing ``--record`` or ``--rrd``
    file is refused unless ``--overwrite``, as is one path for both. If a sink cannot be made,
    those already made are discarded (nothing was recorded yet).

    ``lockstep``: a run with no deadline, so the recorder may wait for room instead of dropping.
    """
    from hil.recording import check_new_file, default_recording_path, same_file

    overwrite = getattr(args, "overwrite", False)
    record = None
    if not args.no_record:
        if args.record:
            Path(args.record).parent.mkdir(parents=True, exist_ok=True)
            record = check_new_file(args.record, overwrite=overwrite, option="--record")
        else:
            directory = Path("runs")
            directory.mkdir(parents=True, exist_ok=True)
            record = default_recording_path(directory, prefix=prefix)
    if args.rrd:
        check_new_file(args.rrd, overwrite=overwrite, option="--rrd")
        if record is not None and same_file(record, args.rrd):
            raise ConfigError(
                "--record and --rrd name the same file",
                where=f"--rrd {args.rrd}",
                accepted="two different files (FILE.mcap and FILE.rrd)",
            )
    sinks: list[RecordSink] = []
    try:
        if record is not None:
            from hil.recording import McapRecorder

            sinks.append(McapRecorder(record, overwrite=overwrite, block_when_full=lockstep))
        if args.rerun or args.rrd:
            try:
                from hil.rerun_sink import RerunSink
            except ImportError as exc:
                raise ConfigError(f"Rerun is not available: {exc}", where="--rerun") from None
            sinks.append(
                RerunSink(
                    spawn=args.rerun, rrd_path=args.rrd, overwrite=overwrite, name=prefix,
                    block_when_full=lockstep,
                )
            )  # fmt: skip
    except BaseException:
        for sink in sinks:
            sink.discard()
        raise
    if record is not None:
        print(f"recording to {record}", file=sys.stderr)  # stdout may carry --json
    return sinks


def close_sinks(sinks: list[RecordSink]) -> None:
    """Close every sink, even if one fails, so nothing already recorded is lost."""
    errors = []
    for sink in sinks:
        try:
            sink.close()
        except Exception as exc:  # keep closing the others
            errors.append(exc)
    if errors:
        raise errors[0]
