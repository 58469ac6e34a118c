"""The simulated plant: delays, physics (checked against closed forms and an independent ODE
solver), saturation, determinism, and loading users' plant factories."""

from __future__ import annotations

import math
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from drivers.errors import ConfigError
from virtual_bench.plant import (
    SimulatedPlant,
    build_plant,
    load_plant_factory,
    make_plant,
)
from virtual_bench.protocol import Plant, PlantTruth
from virtual_bench.scenarios import get_scenario, scenario_names, with_overrides

QUIET = {"sensor.noise_sigma_mbar": 0.0, "sensor.quantisation_mbar": 0.0}


def quiet(name: str, **extra) -> object:
    return with_overrides(get_scenario(name), {**QUIET, **extra})


def run(plant: SimulatedPlant, commands) -> tuple[np.ndarray, list[PlantTruth]]:
    """Step through ``commands``; return measured y[1..n] and the truth of each sample."""
    ys, truths = [], []
    for u in commands:
        ys.append(plant.step(float(u)))
        truths.append(plant.truth())
    return np.array(ys), truths


def column(truths: list[PlantTruth], name: str) -> np.ndarray:
    return np.array([getattr(t, name) for t in truths])


def parabola_inverse(dp: float, r1: float, r2: float) -> float:
    """Independent inverse of dp = r1 Q + r2 Q|Q| (root finding, not the plant's closed form)."""
    if dp == 0.0:
        return 0.0
    return brentq(lambda q: r1 * q + r2 * q * abs(q) - dp, -1e3, 1e3, xtol=1e-14)


# -- protocol, delay ---------------------------------------------------------------------------


def test_simulated_plant_satisfies_the_plant_protocol():
    plant = make_plant(get_scenario("pediatric"))
    assert isinstance(plant, Plant)
    assert plant.ts == 0.002
    assert plant.truth() == PlantTruth(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    "name, delay",
    [("pediatric", 12), ("adult", 12), ("baby+no-leak", 12), ("iso-7+long-hose", 15)],
)
def test_first_sample_that_moves_after_a_command_step(name, delay):
    """Call k returns y[k+1]; a step at call 0 first shows in y[delay]."""
    scenario = quiet(name)
    assert scenario.total_delay_samples == delay
    plant = SimulatedPlant(scenario)
    y0 = plant.reset()
    assert y0 == 0.0
    ys, _ = run(plant, [10.0] * 30)
    y = np.concatenate([[y0], ys])  # y[n] is sample n
    moved = np.flatnonzero(y != 0.0)
    assert moved[0] == delay
    assert y[delay] > 0.0


def test_impulse_response_starts_after_twelve_samples_and_returns_to_zero():
    plant = SimulatedPlant(quiet("pediatric+no-leak"))
    y0 = plant.reset()
    ys, _ = run(plant, [5.0] + [0.0] * 3000)
    y = np.concatenate([[y0], ys])
    assert np.all(y[:12] == 0.0) and y[12] > 0.0
    assert abs(y[-1]) < 1e-3 * y.max()


# -- physics: steady state ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "name", ["adult", "pediatric", "baby+narrow-hose", "iso-3+large-leak", "adult+linear-leak"]
)
@pytest.mark.parametrize("command", [5.0, 20.0, 38.0])
def test_steady_state_flows_balance_and_match_the_root_of_the_node_equation(name, command):
    scenario = quiet(name)
    hose, leak = scenario.hose, scenario.leak
    tau = (scenario.patient.resistance + hose.resistance) * scenario.patient.compliance
    plant = SimulatedPlant(scenario)
    run(plant, [command] * int(40 * tau / scenario.ts))  # quadratic hose: slower than tau early on
    truth = plant.truth()

    # Independent: at rest the patient flow is zero, so hose flow = leak flow at the Y-piece.
    def balance(p):
        return parabola_inverse(
            command - p, hose.resistance, hose.resistance_quadratic
        ) - leak.flow(p)

    p_expected = brentq(balance, 0.0, command, xtol=1e-12)
    assert truth.p_out == pytest.approx(command, abs=1e-9)
    assert truth.p_aw == pytest.approx(p_expected, abs=1e-6)
    assert truth.p_lung == pytest.approx(p_expected, abs=1e-5)
    assert abs(truth.q_patient) < 1e-6
    assert truth.q_leak == pytest.approx(leak.flow(p_expected), rel=1e-6)
    assert truth.volume == pytest.approx(scenario.patient.compliance * p_expected, rel=1e-5)
    # The default orifice gives the documented 0.44 L/s at 20 mbar (0.4-0.5 L/s).
    if name == "adult" and command == 20.0:
        assert 0.40 < truth.q_leak < 0.46


def test_node_balance_holds_at_every_sample_of_a_transient():
    """Hose flow (from the delayed outlet pressure) = patient + leak flow, sample by sample."""
    scenario = quiet("baby", **{"patient.resistance_quadratic": 20.0})
    plant = SimulatedPlant(scenario)
    commands = [10.0] * 300 + [25.0] * 600 + [10.0] * 600
    _, truths = run(plant, commands)
    p_out = column(truths, "p_out")
    d = scenario.hose.delay_samples
    hose = scenario.hose
    worst = 0.0
    for n in range(d, len(truths)):
        t = truths[n]
        q_hose = parabola_inverse(p_out[n - d] - t.p_aw, hose.resistance, hose.resistance_quadratic)
        worst = max(worst, abs(q_hose - t.q_patient - t.q_leak))
        # the patient's own law, with its quadratic resistance
        r1, r2 = scenario.patient.resistance, scenario.patient.resistance_quadratic
        q = t.q_patient
        assert t.p_aw - t.p_lung == pytest.approx(r1 * q + r2 * q * abs(q), abs=1e-8)
    assert worst < 1e-9


# -- physics: dynamics -------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["adult", "pediatric", "baby", "iso-19", "iso-2"])
def test_lung_step_response_matches_the_analytic_rc_exponential(name):
    """Linear hose, no leak, fast blower without slew limit, command step c:
    p_lung(t) = c (1 - e^(-s/tau)) with tau = (R + Rh) C, convolved with the 1 ms blower lag;
    s counts from when the step reaches the Y-piece (dead time + hose delay).

    Tolerances: against the closed form, c * Ts / (4 tau) (the plant sees its hose input only at
    the samples, a time shift of a fraction of a sample during the 1 ms blower rise); against
    scipy's lsim of 1/(tau s + 1) on the same sampled input (linear interpolation, exact),
    c * (Ts/tau)^2 / 10 (the trapezoidal rule's own error)."""
    from scipy import signal

    scenario = quiet(
        name + "+no-leak",
        **{
            "hose.resistance_quadratic": 0.0,
            "blower.time_constant_s": 0.001,
            "blower.slew_rate_mbar_per_s": 1e6,
        },
    )
    patient, hose, ts = scenario.patient, scenario.hose, scenario.ts
    tau = (patient.resistance + hose.resistance) * patient.compliance
    tau_b = scenario.blower.time_constant_s
    c = 20.0
    plant = SimulatedPlant(scenario)
    n = int(5 * tau / ts)
    _, truths = run(plant, [c] * n)
    p_lung = np.concatenate([[0.0], column(truths, "p_lung")])  # sample 0 .. n
    t = ts * np.arange(n + 1)
    s = np.clip(t - ts * (scenario.blower.dead_time_samples + hose.delay_samples), 0.0, None)
    expected = c * (1.0 - (tau * np.exp(-s / tau) - tau_b * np.exp(-s / tau_b)) / (tau - tau_b))
    assert np.max(np.abs(p_lung - expected)) < c * ts / (4 * tau)

    p_out = np.concatenate([[0.0], column(truths, "p_out")])
    p_src = np.concatenate([np.zeros(hose.delay_samples), p_out[: -hose.delay_samples]])
    _, reference, _ = signal.lsim(([1.0], [tau, 1.0]), p_src, t)
    assert np.max(np.abs(p_lung - reference)) < c * (ts / tau) ** 2 / 10

    # ... and the tail decays with the time constant R_total * C (fit of the log's slope)
    mask = (s > 0.5 * tau) & (s < 3 * tau)
    slope = np.polyfit(s[mask], np.log(c - p_lung[mask]), 1)[0]
    assert -1.0 / slope == pytest.approx(tau, rel=2e-3)


def test_linear_leak_gives_the_thevenin_time_constant_and_final_pressure():
    scenario = quiet(
        "pediatric+linear-leak",
        **{
            "hose.resistance_quadratic": 0.0,
            "blower.time_constant_s": 0.001,
            "blower.slew_rate_mbar_per_s": 1e6,
        },
    )
    rh, gl = scenario.hose.resistance, scenario.leak.k
    r, cap = scenario.patient.resistance, scenario.patient.compliance
    p_inf = 20.0 * (1 / rh) / (1 / rh + gl)
    tau = (1.0 / (1 / rh + gl) + r) * cap
    plant = SimulatedPlant(scenario)
    _, truths = run(plant, [20.0] * int(6 * tau / scenario.ts))
    p_lung = column(truths, "p_lung")
    s = scenario.ts * np.arange(1, len(p_lung) + 1)
    mask = (s > 0.5 * tau) & (s < 4 * tau)
    slope = np.polyfit(s[mask], np.log(p_inf - p_lung[mask]), 1)[0]
    assert -1.0 / slope == pytest.approx(tau, rel=2e-3)
    run(plant, [20.0] * int(20 * tau / scenario.ts))
    assert plant.truth().p_lung == pytest.approx(p_inf, abs=1e-6)


def test_nonlinear_lung_matches_an_independent_ode_solver():
    """Quadratic hose and patient resistances, orifice leak: the plant's lung pressure against
    scipy's RK45 on the continuous model driven by the same (linearly interpolated) hose input."""
    scenario = quiet("pediatric", **{"patient.resistance_quadratic": 15.0})
    patient, hose, leak, ts = scenario.patient, scenario.hose, scenario.leak, scenario.ts
    plant = SimulatedPlant(scenario)
    commands = [5.0] * 150 + [35.0] * 400 + [5.0] * 250
    _, truths = run(plant, commands)
    p_out = np.concatenate([[0.0], column(truths, "p_out")])  # sample 0 .. n
    d = hose.delay_samples
    p_src = np.concatenate([np.zeros(d), p_out[:-d]])
    t_grid = ts * np.arange(len(p_src))

    def node_pressure(x, ps):
        def f(p):
            q_h = parabola_inverse(ps - p, hose.resistance, hose.resistance_quadratic)
            q_p = parabola_inverse(p - x, patient.resistance, patient.resistance_quadratic)
            return q_h - q_p - leak.flow(p)

        lo, hi = min(ps, x, 0.0) - 1e-9, max(ps, x, 0.0) + 1e-9
        return brentq(f, lo, hi, xtol=1e-13)

    def rhs(t, state):
        x = state[0]
        p = node_pressure(x, float(np.interp(t, t_grid, p_src)))
        q = parabola_inverse(p - x, patient.resistance, patient.resistance_quadratic)
        return [q / patient.compliance]

    sol = solve_ivp(rhs, (0.0, t_grid[-1]), [0.0], t_eval=t_grid, rtol=1e-9, atol=1e-9, max_step=ts)
    p_lung_ref = sol.y[0][1:]
    p_lung = column(truths, "p_lung")
    assert np.max(np.abs(p_lung - p_lung_ref)) < 5e-3  # mbar, on a 30 mbar swing
    assert plant.bisections == 0


def test_two_equal_parallel_compartments_equal_one_compartment():
    """(2R, C/2) || (2R, C/2) is electrically (R, C): the trajectories must agree."""
    one = quiet("adult")
    two = with_overrides(
        one,
        {
            "patient.resistance": 2 * one.patient.resistance,
            "patient.compliance": one.patient.compliance / 2,
            "patient.resistance_2": 2 * one.patient.resistance,
            "patient.compliance_2": one.patient.compliance / 2,
        },
    )
    commands = [15.0] * 700 + [5.0] * 700
    y1, t1 = run(SimulatedPlant(one), commands)
    y2, t2 = run(SimulatedPlant(two), commands)
    np.testing.assert_allclose(y2, y1, atol=1e-9)
    for name in ("p_aw", "p_lung", "q_patient", "volume", "q_leak"):
        np.testing.assert_allclose(column(t2, name), column(t1, name), atol=1e-9)


def test_two_compartment_lung_matches_the_linear_network_solved_by_lsim():
    """Hose Rh to the airway, then (R1, C1) || (R2, C2), no leak, linear: the state-space model
    of that network (built here from the circuit equations) simulated by scipy's lsim on the
    same sampled hose input. Tolerance 1e-3 mbar on a 20 mbar step (trapezoidal rule)."""
    from scipy import signal

    scenario = quiet(
        "adult+no-leak",
        **{
            "hose.resistance_quadratic": 0.0,
            "patient.resistance": 4.0,
            "patient.compliance": 0.03,
            "patient.resistance_2": 15.0,
            "patient.compliance_2": 0.02,
        },
    )
    rh, ts = scenario.hose.resistance, scenario.ts
    r = np.array([4.0, 15.0])
    cap = np.array([0.03, 0.02])
    # p = (ps/Rh + sum x_i/R_i) / (1/Rh + sum 1/R_i);  C_i dx_i/dt = (p - x_i)/R_i
    g = 1.0 / rh + np.sum(1.0 / r)
    a = np.empty((2, 2))
    for i in range(2):
        for j in range(2):
            a[i, j] = (1.0 / (r[j] * g) - (1.0 if i == j else 0.0)) / (r[i] * cap[i])
    b = (1.0 / (rh * g) / (r * cap)).reshape(2, 1)
    c_out = np.array([cap])  # volume = sum C_i x_i
    plant = SimulatedPlant(scenario)
    commands = [20.0] * 600 + [5.0] * 600
    _, truths = run(plant, commands)
    p_out = np.concatenate([[0.0], column(truths, "p_out")])
    d = scenario.hose.delay_samples
    p_src = np.concatenate([np.zeros(d), p_out[:-d]])
    t = ts * np.arange(len(p_src))
    _, volume_ref, _ = signal.lsim((a, b, c_out, np.zeros((1, 1))), p_src, t)
    volume = np.concatenate([[0.0], column(truths, "volume")])
    assert np.max(np.abs(volume - volume_ref)) < 1e-3 * cap.sum()
    # the volume is the (trapezoidal) integral of the total patient flow
    q = np.concatenate([[0.0], column(truths, "q_patient")])
    assert np.allclose(np.diff(volume) / ts, 0.5 * (q[1:] + q[:-1]), atol=1e-9)


@pytest.mark.parametrize("name", [n for n in scenario_names() if n.startswith("iso-")])
def test_iso_tidal_volume_under_a_slow_square_approaches_c_times_the_pressure_swing(name):
    """No leak, square command PEEP/PIP with half periods of 10 time constants: the volume swing
    is C (PIP - PEEP) -- computed here from the raw ISO listing (mL/cmH2O * cmH2O = mL)."""
    import csv
    from importlib import resources

    rows = csv.DictReader(
        resources.files("virtual_bench.data")
        .joinpath("iso_80601_2_12_pressure_control.csv")
        .read_text()
        .splitlines()
    )
    row = next(r for r in rows if f"iso-{r['case']}" == name)
    expected_l = (
        float(row["compliance_ml_per_cmh2o"])
        * (float(row["pip_cmh2o"]) - float(row["peep_cmh2o"]))
        / 1000
    )
    scenario = quiet(name + "+no-leak")
    vent = scenario.ventilation
    tau = (scenario.patient.resistance + scenario.hose.resistance) * scenario.patient.compliance
    half = int(10 * tau / scenario.ts)
    commands = ([vent.peep_mbar] * half + [vent.ipap_mbar] * half) * 2
    _, truths = run(SimulatedPlant(scenario), commands)
    volume = column(truths, "volume")[2 * half :]  # the second period
    assert volume.max() - volume.min() == pytest.approx(expected_l, rel=2e-3)


@settings(max_examples=40, deadline=None)
@given(
    resistance=st.floats(1.0, 300.0),
    time_constant=st.floats(0.002, 3.0),
    resistance_quadratic=st.floats(0.0, 50.0),
    hose_resistance=st.floats(0.05, 10.0),
    hose_quadratic=st.floats(0.0, 20.0),
    leak_k=st.floats(0.0, 0.5),
    orifice=st.booleans(),
    levels=st.lists(st.floats(-20.0, 90.0), min_size=2, max_size=6),
)
def test_any_valid_plant_stays_between_ambient_and_p_max_with_balanced_flows(
    resistance,
    time_constant,
    resistance_quadratic,
    hose_resistance,
    hose_quadratic,
    leak_k,
    orifice,
    levels,
):
    scenario = quiet(
        "adult",
        **{
            "patient.resistance": resistance,
            "patient.compliance": min(time_constant / resistance, 0.1),
            "patient.resistance_quadratic": resistance_quadratic,
            "hose.resistance": hose_resistance,
            "hose.resistance_quadratic": hose_quadratic,
            "leak.k": leak_k if orifice else leak_k / 5,
            "leak.kind": "orifice" if orifice else "linear",
        },
    )
    hose, p_max = scenario.hose, scenario.blower.p_max_mbar
    plant = SimulatedPlant(scenario)
    commands = [level for level in levels for _ in range(150)]
    ys, truths = run(plant, commands)
    assert np.all(np.isfinite(ys))
    p_out = column(truths, "p_out")
    for name in ("p_out", "p_aw", "p_lung"):
        values = column(truths, name)
        assert values.min() >= -1e-9 and values.max() <= p_max + 1e-9, name
    d = hose.delay_samples
    for n in range(d, len(truths), 7):
        t = truths[n]
        q_hose = parabola_inverse(p_out[n - d] - t.p_aw, hose.resistance, hose.resistance_quadratic)
        assert q_hose == pytest.approx(t.q_patient + t.q_leak, abs=1e-8)


# -- actuator limits ---------------------------------------------------------------------------


def test_negative_commands_saturate_at_zero_outlet_pressure():
    plant = SimulatedPlant(quiet("adult"))
    run(plant, [20.0] * 1000)
    _, truths = run(plant, [-50.0] * 2000)
    p_out = column(truths, "p_out")
    assert p_out.min() >= 0.0  # never below ambient
    assert p_out[-1] < 1e-9
    # the lung empties only through the leak and the hose, to ambient, never below
    assert column(truths, "p_lung").min() >= -1e-12


def test_commands_above_p_max_saturate_and_the_slew_limit_binds():
    scenario = quiet("adult")
    plant = SimulatedPlant(scenario)
    _, truths = run(plant, [500.0] * 1500 + [math.inf] * 10)
    p_out = column(truths, "p_out")
    assert p_out.max() <= scenario.blower.p_max_mbar
    assert p_out[-1] == pytest.approx(scenario.blower.p_max_mbar, abs=1e-9)
    slew_step = scenario.blower.slew_rate_mbar_per_s * scenario.ts
    steps = np.diff(np.concatenate([[0.0], p_out]))
    assert steps.max() == pytest.approx(slew_step, rel=1e-12)  # 0 -> 60 mbar is slew limited


def test_a_thirty_mbar_rise_in_fifty_ms_is_not_slew_limited():
    scenario = quiet("pediatric")
    plant = SimulatedPlant(scenario)
    ramp = list(np.linspace(5.0, 35.0, 26))  # 25 samples = 50 ms
    _, truths = run(plant, [5.0] * 500 + ramp + [35.0] * 200)
    steps = np.diff(column(truths, "p_out"))
    assert steps.max() < 0.5 * scenario.blower.slew_rate_mbar_per_s * scenario.ts


def test_numpy_commands_leave_python_floats_in_the_state():
    plant = SimulatedPlant(get_scenario("adult"))
    y = plant.step(np.float64(12.0))
    assert type(y) is float
    assert all(type(v) is float for v in plant.truth())


def test_a_nan_command_is_refused():
    plant = SimulatedPlant(get_scenario("adult"))
    with pytest.raises(ValueError, match="blower command"):
        plant.step(float("nan"))


# -- sensor, noise, determinism ---------------------------------------------------------------


def test_sensor_noise_offset_and_quantisation():
    scenario = with_overrides(get_scenario("adult"), {"sensor.offset_mbar": 0.3})
    plant = SimulatedPlant(scenario, seed=7)
    ys, truths = run(plant, [10.0] * 12000)
    tail, p_aw = ys[2000:], column(truths, "p_aw")[2000:]
    q = scenario.sensor.quantisation_mbar
    assert np.allclose(tail / q, np.round(tail / q), atol=1e-6)
    # p_aw is at rest in the tail, so the lag and delay do not matter
    residual = tail - p_aw
    assert residual.mean() == pytest.approx(0.3, abs=0.002)
    # sigma 0.02 plus uniform quantisation noise q^2/12
    expected_sd = math.sqrt(scenario.sensor.noise_sigma_mbar**2 + q**2 / 12)
    assert residual.std() == pytest.approx(expected_sd, rel=0.05)


def test_same_seed_same_samples_and_reset_restarts_the_sequence():
    scenario = get_scenario("baby")
    commands = list(np.linspace(0, 30, 10000))  # crosses the 4096-sample noise blocks
    a = SimulatedPlant(scenario, seed=3)
    b = SimulatedPlant(scenario, seed=3)
    ya, _ = run(a, commands)
    yb, _ = run(b, commands)
    assert np.array_equal(ya, yb)
    assert a.reset(3) == b.reset(3)
    ya2, _ = run(a, commands)
    assert np.array_equal(ya, ya2)  # reset(seed) restarts everything
    a.reset(None)  # None reuses the construction seed
    ya3, _ = run(a, commands)
    assert np.array_equal(ya, ya3)
    a.reset(4)
    ya4, _ = run(a, commands)
    assert not np.array_equal(ya, ya4)
    assert np.max(np.abs(ya - ya4)) < 0.2  # only the noise differs


# -- factories ---------------------------------------------------------------------------------


def test_load_plant_factory_good_spec_returns_the_callable():
    factory = load_plant_factory("virtual_bench.plant:make_plant")
    assert factory.factory is make_plant and factory.spec == "virtual_bench.plant:make_plant"
    assert isinstance(build_plant(get_scenario("adult"), factory), SimulatedPlant)


@pytest.mark.parametrize(
    "spec, fragment",
    [
        ("no_such_module_xyz:factory", "does not import"),
        ("virtual_bench.plant:no_such_factory", "has no attribute"),
        ("virtual_bench.plant:NOISE_BLOCK", "not callable"),
        ("virtual_bench.plant", "cannot read plant spec"),
        (":make_plant", "cannot read plant spec"),
    ],
)
def test_load_plant_factory_bad_specs_are_config_errors_naming_the_spec(spec, fragment):
    with pytest.raises(ConfigError) as info:
        load_plant_factory(spec)
    text = str(info.value)
    assert fragment in text
    assert spec.strip(":") in text or spec in text
    assert "package.module:factory" in text  # what is accepted


def test_a_user_module_that_fails_to_import_is_a_config_error(tmp_path, monkeypatch):
    (tmp_path / "broken_user_plant.py").write_text("raise RuntimeError('boom')\n")
    (tmp_path / "user_plant_ok.py").write_text(
        textwrap.dedent(
            """
            class NotAPlant:
                pass

            def factory(scenario):
                return NotAPlant()
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ConfigError, match="boom"):
        load_plant_factory("broken_user_plant:factory")
    factory = load_plant_factory("user_plant_ok:factory")
    with pytest.raises(ConfigError, match="ts, reset, step, truth"):
        build_plant(get_scenario("adult"), factory)
    for name in ("broken_user_plant", "user_plant_ok"):
        sys.modules.pop(name, None)


def test_build_plant_refuses_another_sample_time():
    def factory(scenario):
        return SimulatedPlant(with_overrides(scenario, {"ts": 0.001}))

    with pytest.raises(ConfigError, match=r"ts = 0\.002"):
        build_plant(get_scenario("adult"), factory)


def test_a_user_factory_that_raises_is_a_config_error_naming_the_spec(tmp_path, monkeypatch):
    (tmp_path / "raising_user_plant.py").write_text(
        "def factory(scenario):\n    raise ZeroDivisionError('no plant today')\n"
        "def fussy(scenario):\n"
        "    from drivers.errors import ConfigError\n"
        "    raise ConfigError('needs a lung', where='my.lung')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    factory = load_plant_factory("raising_user_plant:factory")
    with pytest.raises(ConfigError) as info:
        build_plant(get_scenario("adult"), factory)
    assert str(info.value).startswith("--plant: plant factory 'raising_user_plant:factory' failed")
    assert "ZeroDivisionError: no plant today" in str(info.value)
    assert isinstance(info.value.__cause__, ZeroDivisionError)  # kept for a debugger
    with pytest.raises(ConfigError, match=r"my\.lung: plant factory .*fussy.*needs a lung"):
        build_plant(get_scenario("adult"), load_plant_factory("raising_user_plant:fussy"))
    sys.modules.pop("raising_user_plant", None)


def test_a_factory_that_cannot_take_the_scenario_is_refused_when_loaded_or_called():
    with pytest.raises(ConfigError, match=r"'os:getcwd' cannot be called with one argument"):
        load_plant_factory("os:getcwd")
    factory = load_plant_factory("os.path:join")  # join(scenario) binds, then fails on the type
    with pytest.raises(ConfigError, match=r"'os.path:join' failed: TypeError"):
        build_plant(get_scenario("adult"), factory)


def test_build_plant_refuses_a_plant_whose_ts_is_not_a_number():
    class Odd:
        ts = "fast"

        def reset(self, seed=None):
            return 0.0

        def step(self, command):
            return 0.0

        def truth(self):
            return None

    with pytest.raises(ConfigError, match=r"ts = 'fast'"):
        build_plant(get_scenario("adult"), lambda scenario: Odd())
