"""Faults over the wire: a FaultyPlant served by the embedded virtual rig (python-can virtual bus
and a pty, lockstep), composed exactly as ``hil run --rig embedded --fault ...`` composes it, the
safety monitor's blower checks fed by the CAN blower driver's status; and the same run direct."""

import numpy as np
import pytest

from drivers.errors import SafetyFault
from hil.rig import RigConfig
from hil.session import RunSpec, load_run_design, profile_for, run_controller
from virtual_bench.faults import FaultSchedule, parse_fault_option
from virtual_bench.scenarios import get_scenario

pytestmark = pytest.mark.timeout(120)

SCENARIO = get_scenario("pediatric")
PROFILE = profile_for(SCENARIO)
N = PROFILE.period_samples


def _spec(option, n_breaths, rig="direct"):
    schedule = FaultSchedule(fault=(parse_fault_option(option),))
    return RunSpec(SCENARIO, n_breaths, faults=schedule, rig=rig)


def _alarms(events):
    return [(e.kind, e.detail.get("state")) for e in events if e.detail.get("state")]


def test_disconnect_over_the_wire_matches_the_direct_loop():
    option = "disconnect@2.1-3"
    design = load_run_design(None)
    direct = run_controller(_spec(option, 4), "rc", design)
    wire = run_controller(_spec(option, 4, RigConfig()), "rc", design)
    assert (
        _alarms(wire.events)
        == _alarms(direct.events)
        == [
            ("disconnection", "start"),
            ("disconnection", "end"),
        ]
    )
    t_direct = [e.t for e in direct.events if e.kind == "disconnection"]
    t_wire = [e.t for e in wire.events if e.kind == "disconnection"]
    np.testing.assert_allclose(t_wire, t_direct, atol=2 * PROFILE.ts)
    assert wire.monitor.fault is None
    # re-converged by the end, as in the direct loop
    assert wire.breaths[-1]["e2_sensor"] == pytest.approx(direct.breaths[-1]["e2_sensor"], rel=0.1)


def test_blower_stall_over_the_wire_ends_in_the_safe_state():
    with pytest.raises(SafetyFault, match="blower_fault") as info:
        run_controller(_spec("blower_stall@1.1", 3, RigConfig()), "rc", load_run_design(None))
    result = info.value.run_result
    kinds = [e.kind for e in result.events]
    # the cause, then its safe state, once; then the link counters
    faults = [e.kind for e in result.events if e.severity == "fault"]
    assert faults == ["blower_fault", "safe_state"] and kinds[-1] == "link_stats"
    stats = result.events[-1].detail
    # every tick's command went out, then the safe-state frame (the faulting tick sent nothing)
    assert stats["blower"]["commands_sent"] == stats["ticks"] + 1
    t_fault = (N + 1.1 * N) * PROFILE.ts  # after the start-up of one breath period
    t_detect = next(e.t for e in result.events if e.kind == "blower_fault")
    assert 0 < t_detect - t_fault <= 0.2
