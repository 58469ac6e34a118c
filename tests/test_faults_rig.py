"""Faults over the wire: a FaultyPlant served by the embedded virtual rig (python-can virtual bus
and a pty, lockstep), driven by the rig loop with the safety monitor standing in for the
controller, its blower checks fed by the CAN blower driver's status."""

import numpy as np
import pytest

from drivers.errors import SafetyFault
from hil.loop import RunLog, run_direct
from hil.rig import RigConfig, open_rig
from hil.rig_loop import run_rig_loop
from hil.safety import SafetyMonitor
from hil.session import load_run_design, make_controller, profile_for
from virtual_bench.faults import FaultSchedule, FaultyPlant, parse_fault_option
from virtual_bench.plant import make_plant
from virtual_bench.scenarios import get_scenario

pytestmark = pytest.mark.timeout(120)

SCENARIO = get_scenario("pediatric")
PROFILE = profile_for(SCENARIO)
N = PROFILE.period_samples


def _log(n):
    return RunLog(
        "rc",
        PROFILE.samples(),
        n,
        peep=PROFILE.peep,
        ipap=PROFILE.ipap,
        inspiratory_samples=PROFILE.inspiratory_samples,
        ts=PROFILE.ts,
    )


def _plant(option):
    schedule = FaultSchedule(fault=(parse_fault_option(option),))
    return FaultyPlant(make_plant(SCENARIO), schedule, N * PROFILE.ts)


def _alarms(events):
    return [(e.kind, e.detail.get("state")) for e in events if e.detail.get("state")]


def test_disconnect_over_the_wire_matches_the_direct_loop():
    n = 4 * N
    option = "disconnect@2.1-3"
    design = load_run_design(None)
    # direct
    plant = _plant(option)
    ctl = make_controller("rc", SCENARIO, PROFILE, design)
    log = _log(n)
    mon = SafetyMonitor.for_direct_run(ctl, PROFILE, plant, emit=log.event)
    direct = run_direct(plant, ctl, log, n, monitor=mon)
    # over the embedded rig, lockstep
    ctl = make_controller("rc", SCENARIO, PROFILE, design)
    log = _log(n)
    with open_rig(RigConfig(), plant=_plant(option)) as rig:
        mon = SafetyMonitor(
            ctl,
            peep=PROFILE.peep,
            ipap=PROFILE.ipap,
            blower_status=rig.blower.status,
            emit=log.event,
            period_samples=N,
        )
        wire = run_rig_loop(rig, mon, log, n, seed=0)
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
    assert mon.fault is None
    # re-converged by the end, as in the direct loop
    assert wire.breaths[-1]["e2_sensor"] == pytest.approx(direct.breaths[-1]["e2_sensor"], rel=0.1)


def test_blower_stall_over_the_wire_ends_in_the_safe_state():
    n = 3 * N
    ctl = make_controller("rc", SCENARIO, PROFILE, load_run_design(None))
    log = _log(n)
    with open_rig(RigConfig(), plant=_plant("blower_stall@1.1")) as rig:
        mon = SafetyMonitor(
            ctl,
            peep=PROFILE.peep,
            ipap=PROFILE.ipap,
            blower_status=rig.blower.status,
            emit=log.event,
            on_fault="end",
            period_samples=N,
        )
        with pytest.raises(SafetyFault, match="blower_fault") as info:
            run_rig_loop(rig, mon, log, n, seed=0)
    result = info.value.run_result
    kinds = [e.kind for e in result.events]
    assert "blower_fault" in kinds
    # the monitor's safe state, then the rig loop's: the blower was sent mode Off
    assert kinds.count("safe_state") == 2
    t_fault = 1.1 * N * PROFILE.ts
    t_detect = next(e.t for e in result.events if e.kind == "blower_fault")
    assert 0 < t_detect - t_fault <= 0.2
