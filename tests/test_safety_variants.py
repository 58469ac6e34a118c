"""Safety that follows the rig: thresholds derived from the declared plant, overrides from the rig
file, and no alarm for the integral controller alone on plants the shipped monitor was not tuned
on (a blower twice as slow, a hose twice as long, 6 more samples on the pilot line), over the
named scenarios and their hose and leak variants."""

import math
import os

import pytest

from drivers.errors import ConfigError
from hil.rig import load_rig_config
from hil.safety import DERIVED_DEFAULTS, OCCLUSION_MARGIN_MBAR, SafetyLimits, derived_limits
from hil.session import RunSpec, run_controller
from virtual_bench.faults import FaultSchedule, parse_fault_option
from virtual_bench.scenarios import get_scenario, scenario_names, variant_names, with_overrides

STARTUP_EVENTS = ["learning_stopped", "armed", "learning_resumed"]
# A FaultyPlant with nothing wrong: the run has the blower status checks too.
IDLE = FaultSchedule(fault=(parse_fault_option("sensor_offset@0s,offset_mbar=0"),))


def plant_variants(scenario):
    """The plants of issue 9 item 5, as ``--set`` overrides of ``scenario``."""
    hose = scenario.hose
    return {
        "nominal": {},
        "slow-blower": {"blower.time_constant_s": 2 * scenario.blower.time_constant_s},
        "long-hose-x2": {
            "hose.delay_samples": 2 * hose.delay_samples,
            "hose.resistance": 2 * hose.resistance,
            "hose.resistance_quadratic": 2 * hose.resistance_quadratic,
        },
        "pilot-line+6": {"sensor.delay_samples": scenario.sensor.delay_samples + 6},
    }


def alarms_of_integral_run(scenario):
    result = run_controller(RunSpec(scenario, 12, faults=IDLE), "integral", None, on_fault="hold")
    return [f"{e.kind}: {e.message}" for e in result.events if e.kind not in STARTUP_EVENTS]


# -- the derivation --------------------------------------------------------------------------------
def test_the_shipped_plant_derives_the_shipped_thresholds():
    derived = derived_limits(get_scenario("pediatric"))
    for name in ("blower_delay_samples", "blower_time_constant_s", "response_delay_samples"):
        assert derived[name] == DERIVED_DEFAULTS[name], name
    assert derived["outlet_allowance_mbar"] == DERIVED_DEFAULTS["outlet_allowance_mbar"]
    # occlusion: 7 mbar beyond the hose drop 200 ms into the inflation (pediatric: 8.47 mbar)
    assert derived["occlusion_drop_mbar"] == pytest.approx(8.47, abs=0.01)


def test_the_hose_drop_follows_the_inflation_by_hand():
    """The occlusion threshold computed by hand from the pediatric lung's exponential filling
    (an independent integration of C dp/dt = Q, Q = (IPAP - p) / (R + R_h), plus the leak)."""
    sc = get_scenario("pediatric")
    h, p, v = sc.hose, sc.patient, sc.ventilation
    # integrate the linear RC inflation with small Euler steps for 200 ms
    dt, pl = 1e-5, v.peep_mbar
    for _ in range(round(0.2 / dt)):
        pl += dt * (v.ipap_mbar - pl) / ((p.resistance + h.resistance) * p.total_compliance)
    q = (v.ipap_mbar - pl) / (p.resistance + h.resistance) + sc.leak.flow(v.ipap_mbar)
    drop = h.resistance * q + h.resistance_quadratic * q * q
    assert derived_limits(sc)["occlusion_drop_mbar"] == pytest.approx(
        OCCLUSION_MARGIN_MBAR + drop, rel=1e-3
    )


def test_derived_thresholds_follow_what_the_scenario_declares():
    sc = get_scenario("iso-3")
    base = derived_limits(sc)
    slow = derived_limits(with_overrides(sc, {"blower.time_constant_s": 0.03}))
    assert slow["blower_time_constant_s"] == 0.03
    second = derived_limits(with_overrides(sc, {"blower.second_time_constant_s": 0.01}))
    assert second["blower_time_constant_s"] == pytest.approx(0.025)
    pilot = derived_limits(with_overrides(sc, {"sensor.delay_samples": 11}))
    assert pilot["response_delay_samples"] == base["response_delay_samples"] + 6
    narrow = derived_limits(get_scenario("iso-3+narrow-hose"))
    assert narrow["occlusion_drop_mbar"] > base["occlusion_drop_mbar"] + 10
    assert narrow["outlet_allowance_mbar"] > base["outlet_allowance_mbar"]


def test_no_plant_declared_gives_the_shipped_values_and_overrides_win():
    assert SafetyLimits.for_rig(None).occlusion_drop_mbar == 8.0
    limits = SafetyLimits.for_rig(
        get_scenario("iso-3+narrow-hose"), SafetyLimits(occlusion_drop_mbar=9.5)
    )
    assert limits.occlusion_drop_mbar == 9.5
    assert limits.response_delay_samples == 12 and limits.outlet_allowance_mbar > 5.0
    # an override equal to the shipped value still wins (None, not the value, means "derive")
    limits = SafetyLimits.for_rig(
        get_scenario("iso-3+narrow-hose"), SafetyLimits(occlusion_drop_mbar=8.0)
    )
    assert limits.occlusion_drop_mbar == 8.0


def test_the_longest_loop_a_scenario_can_declare_fits_the_history():
    sc = with_overrides(
        get_scenario("pediatric"),
        {"hose.delay_samples": 100, "sensor.delay_samples": 100, "blower.dead_time_samples": 50},
    )
    limits = SafetyLimits.for_rig(sc)
    assert limits.response_delay_samples == 251 and limits.blower_delay_samples == 50
    with pytest.raises(ConfigError, match="response_delay_samples"):
        SafetyLimits(response_delay_samples=256)


def test_the_rig_files_safety_table_wins_over_the_derived_value(tmp_path):
    """Through the one call site (hil.session.run_controller) on the embedded rig: the rig
    file's [safety] values reach the monitor, the others are derived from the scenario."""
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(
        'kind = "embedded"\n[safety]\nocclusion_drop_mbar = 30.0\nblower_time_constant_s = 0.05\n',
        encoding="utf-8",
    )
    config = load_rig_config(rig_file)
    scenario = get_scenario("iso-3+narrow-hose+no-leak")
    result = run_controller(RunSpec(scenario, 1, rig=config), "integral", None, on_fault="hold")
    limits = result.monitor.limits
    assert limits.occlusion_drop_mbar == 30.0  # the rig file's
    assert limits.blower_time_constant_s == 0.05  # the rig file's, not the scenario's 15 ms
    assert limits.response_delay_samples == 12  # derived: 1 + 5 + 5 + 1
    assert limits.outlet_allowance_mbar == derived_limits(scenario)["outlet_allowance_mbar"]
    # and the direct rig without a rig file: all derived
    result = run_controller(RunSpec(scenario, 1), "integral", None, on_fault="hold")
    assert result.monitor.limits.occlusion_drop_mbar == pytest.approx(
        derived_limits(scenario)["occlusion_drop_mbar"]
    )
    assert math.isfinite(result.monitor.limits.outlet_hard_allowance_mbar)


# -- the variant matrix ----------------------------------------------------------------------------
# The default run: the scenarios where the shipped thresholds raised false alarms (occlusion on
# iso-3, the narrow and long hoses) and the paper's three, under every plant variant.
QUICK = ("pediatric", "iso-3", "iso-3+narrow-hose", "adult+narrow-hose", "baby+narrow-hose")


@pytest.mark.parametrize("name", QUICK)
def test_no_alarm_for_the_integral_controller_on_the_plant_variants(name):
    base = get_scenario(name)
    for variant, overrides in plant_variants(base).items():
        alarms = alarms_of_integral_run(with_overrides(base, overrides))
        assert alarms == [], (name, variant, alarms[:2])


def _all_names():
    names = list(scenario_names())
    return names + [f"{n}+{v}" for n in scenario_names() for v in variant_names()]


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("HIL_SAFETY_MATRIX") != "full",
    reason="the full matrix (216 scenarios x 4 plants, several minutes): HIL_SAFETY_MATRIX=full",
)
@pytest.mark.parametrize("name", _all_names())
def test_no_alarm_on_the_full_variant_matrix(name):
    base = get_scenario(name)
    for variant, overrides in plant_variants(base).items():
        alarms = alarms_of_integral_run(with_overrides(base, overrides))
        assert alarms == [], (name, variant, alarms[:2])
