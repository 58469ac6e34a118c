"""From a scenario, a plant factory and a design to the objects one run needs.

The one place that maps a scenario's ventilator settings to the target profile, and a controller
name to a controller, so ``hil run``, ``hil identify`` and the benchmarks build runs the same way.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from hil.loop import RunLog, RunResult, run_direct
from hil.records import RecordSink
from rc.controllers import IntegralController, RepetitiveController
from rc.design import RCDesign, load_design
from rc.profile import BreathProfile
from virtual_bench.plant import PlantFactory, build_plant, make_plant
from virtual_bench.scenarios import Scenario

CONTROLLERS = ("integral", "rc")


def default_design_path() -> Path:
    """The design shipped with the package (what ``hil identify`` + ``hil design`` produce on the
    paper's three patients)."""
    return Path(str(resources.files("hil") / "data" / "default_design.json"))


def load_run_design(path: str | Path | None) -> RCDesign:
    """Load ``path``, or the shipped default design when ``path`` is None."""
    return load_design(default_design_path() if path is None else path)


def profile_for(scenario: Scenario, rise_time_s: float | None = None) -> BreathProfile:
    """The target profile of ``scenario`` (its rise time unless ``rise_time_s`` is given), s."""
    v = scenario.ventilation
    return BreathProfile(
        peep=v.peep_mbar,
        ipap=v.ipap_mbar,
        inspiratory_time_s=v.inspiratory_time_s,
        expiratory_time_s=v.expiratory_time_s,
        rise_time_s=v.rise_time_s if rise_time_s is None else rise_time_s,
        ts=scenario.ts,
    )


def make_controller(
    kind: str, scenario: Scenario, profile: BreathProfile, design: RCDesign | None
) -> IntegralController | RepetitiveController:
    """``"integral"``: C(z) = 0.01257/(z - 1); ``"rc"``: the same plus the design's memory loop.
    Commands are limited to [0, p_max] of the scenario's blower."""
    u_max = scenario.blower.p_max_mbar
    if kind == "integral":
        return IntegralController(u_max=u_max)
    if kind == "rc":
        if design is None:
            raise ValueError("the RC needs a design")
        return RepetitiveController(design, profile.period_samples, u_max=u_max)
    raise ValueError(f"unknown controller {kind!r}; accepted: {', '.join(CONTROLLERS)}")


@dataclass(frozen=True)
class DirectRun:
    """One direct (in-process) run's inputs. Times in s, pressures in mbar."""

    scenario: Scenario
    n_breaths: int
    seed: int = 0
    rise_time_s: float | None = None
    plant_factory: PlantFactory = make_plant
    # samples the controller's reference lags the target (see hil.loop.RunLog): 0 tracks the
    # measured pressure as the paper does; the pilot line's delay (6 here) tracks at the patient
    reference_shift: int = 0

    @property
    def profile(self) -> BreathProfile:
        return profile_for(self.scenario, self.rise_time_s)


def run_controller(
    run: DirectRun,
    kind: str,
    design: RCDesign | None,
    *,
    sinks: Sequence[RecordSink] = (),
    on_breath: Callable[[dict[str, float]], None] | None = None,
    monitored: bool = True,
) -> RunResult:
    """Run controller ``kind`` on a fresh plant of ``run.scenario``, ``run.n_breaths`` breaths.

    ``monitored``: behind the :class:`hil.safety.SafetyMonitor` (limits, alarms, learning stop);
    a safety fault then ends the run with :class:`drivers.errors.SafetyFault` after the safe
    state, with every sample so far handed to the sinks.
    """
    from hil.safety import SafetyMonitor

    profile = run.profile
    plant = build_plant(run.scenario, run.plant_factory)
    controller = make_controller(kind, run.scenario, profile, design)
    n = run.n_breaths * profile.period_samples
    log = RunLog.for_profile(
        kind, profile, n, sinks=sinks, on_breath=on_breath, reference_shift=run.reference_shift
    )
    monitor = (
        SafetyMonitor.for_direct_run(
            controller, profile, plant, emit=log.event, on_fault="end", controller_name=kind
        )
        if monitored
        else None
    )
    return run_direct(plant, controller, log, n, seed=run.seed, monitor=monitor)
