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


def add_record_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("recording and viewing")
    group.add_argument(
        "--record",
        metavar="FILE.mcap",
        help="MCAP file to record to (default: runs/<command>-<timestamp>.mcap)",
    )
    group.add_argument("--no-record", action="store_true", help="do not record an MCAP file")
    group.add_argument("--rerun", action="store_true", help="show the run live in a Rerun viewer")
    group.add_argument("--rrd", metavar="FILE.rrd", help="save the Rerun recording to a file")


def resolve_scenario(name: str, overrides: list[str]) -> Scenario:
    scenario = get_scenario(name)
    return with_overrides(scenario, parse_overrides(overrides)) if overrides else scenario


def resolve_plant_factory(spec: str | None) -> PlantFactory:
    return make_plant if spec is None else load_plant_factory(spec)


def open_sinks(args: argparse.Namespace, prefix: str, *, lockstep: bool) -> list[RecordSink]:
    """The sinks asked for on the command line; prints where the MCAP file goes.

    ``lockstep``: a run with no deadline, so the recorder may wait for room instead of dropping.
    """
    sinks: list[RecordSink] = []
    if not args.no_record:
        from hil.recording import McapRecorder, default_recording_path

        path = Path(args.record) if args.record else default_recording_path(prefix=prefix)
        if not path.parent.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(McapRecorder(path, block_when_full=lockstep))
        print(f"recording to {path}", file=sys.stderr)  # stdout may carry --json
    if args.rerun or args.rrd:
        try:
            from hil.rerun_sink import RerunSink
        except ImportError as exc:
            raise ConfigError(f"Rerun is not available: {exc}", where="--rerun") from None
        sinks.append(
            RerunSink(spawn=args.rerun, rrd_path=args.rrd, name=prefix, block_when_full=lockstep)
        )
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
