"""Patient effort (issue 11): the Pmus profile, the onset process, the equation of motion, the
ground truth, and a sedated plant that is exactly today's."""

from __future__ import annotations

import dataclasses
import hashlib
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from drivers.errors import ConfigError
from virtual_bench.effort import (
    EFFORT_STREAM,
    EffortGenerator,
    effort_shape,
    efforts_from_truth,
)
from virtual_bench.plant import SimulatedPlant
from virtual_bench.protocol import PlantTruth
from virtual_bench.scenarios import (
    Effort,
    effort_scenario_names,
    get_scenario,
    with_overrides,
)

TS = 0.002


def drive(plant: SimulatedPlant, scenario, n: int, seed: int = 0, dither: float = 0.0):
    """Square breaths PEEP/IPAP (plus an optional random dither) for ``n`` samples: the measured
    pressures (n + 1) and the truth rows (n + 1, PlantTruth fields)."""
    rng = np.random.default_rng(1234)
    v = scenario.ventilation
    period = scenario.samples_per_breath
    ti = round(v.inspiratory_time_s / scenario.ts)
    cmd = np.where(np.arange(n) % period < ti, v.ipap_mbar, v.peep_mbar) + rng.normal(0, dither, n)
    y = np.empty(n + 1)
    truth = np.empty((n + 1, len(PlantTruth._fields)))
    y[0] = plant.reset(seed)
    truth[0] = plant.truth()
    for k in range(n):
        y[k + 1] = plant.step(float(cmd[k]))
        truth[k + 1] = plant.truth()
    return y, truth


F = {name: i for i, name in enumerate(PlantTruth._fields)}


# -- a sedated plant is today's, bit for bit ---------------------------------------------------


def trajectory_digest(scenario, seed: int, n: int = 6000) -> str:
    """SHA-256 (first 16 hex digits) of the measured pressure and the first six truth fields
    over a fixed command sequence: square breaths to IPAP + 5 with a 2 mbar random dither,
    commands below 0 and above p_max now and then."""
    plant = SimulatedPlant(scenario, seed=seed)
    rng = np.random.default_rng(1234)
    period = scenario.samples_per_breath
    v = scenario.ventilation
    ti = round(v.inspiratory_time_s / scenario.ts)
    cmd = np.where(np.arange(n) % period < ti, v.ipap_mbar + 5, v.peep_mbar) + rng.normal(0, 2, n)
    cmd[::997] = -3.0
    cmd[::1499] = 99.0
    out = np.empty((n + 1, 7))
    out[0, 0] = plant.reset(seed)
    out[0, 1:] = plant.truth()[:6]
    for k in range(n):
        out[k + 1, 0] = plant.step(float(cmd[k]))
        out[k + 1, 1:] = plant.truth()[:6]
    return hashlib.sha256(out.tobytes()).hexdigest()[:16]


TWO_COMPARTMENTS = {
    "patient.resistance_2": 30.0,
    "patient.compliance_2": 0.005,
    "patient.resistance_quadratic": 5.0,
}
# Computed with the plant of main at b718048, before patient effort existed.
GOLDEN = {
    ("adult", ()): ("e1bb2f6191c40c10", "f43d57bf08cde6ef"),
    ("pediatric", ()): ("cbe2aeadfa8768e3", "bc7c27c605c426cc"),
    ("baby", ()): ("1b88bba7c5d25e36", "a567800bcb4e5e7d"),
    ("iso-7+long-hose+linear-leak", ()): ("83dfd8e1ea955e30", "0534836c750cd489"),
    ("pediatric", tuple(TWO_COMPARTMENTS.items())): ("93aa4785d5c83129", "d52dab91807e72e0"),
}


@pytest.mark.parametrize("name, overrides", list(GOLDEN))
def test_without_effort_the_plant_is_bit_identical_to_the_one_before_effort(name, overrides):
    scenario = with_overrides(get_scenario(name), dict(overrides))
    assert not scenario.effort.enabled
    assert tuple(trajectory_digest(scenario, seed) for seed in (0, 7)) == GOLDEN[name, overrides]


def test_an_effort_table_of_amplitude_0_is_no_effort_at_all():
    base = get_scenario("pediatric")
    zero = with_overrides(
        base,
        {
            "effort.amplitude_mbar": 0,
            "effort.rate_per_min": 40,
            "effort.rate_cv": 0.3,
            "effort.p_double": 0.5,
        },
    )
    assert trajectory_digest(zero, 3) == trajectory_digest(base, 3)
    plant = SimulatedPlant(zero)
    _, truth = drive(plant, zero, 2000)
    assert not truth[:, F["p_mus"]].any() and not truth[:, F["effort_onset"]].any()
    assert plant.efforts() == [] and plant.missed_efforts() == []


def test_effort_changes_no_sensor_noise_sample():
    """The efforts have their own random stream: the noise the sensor adds is the same sample
    for sample with effort on and off (noise = noisy - noise-free measurement, no quantiser)."""
    quiet = {"sensor.quantisation_mbar": 0.0}
    sedated = with_overrides(get_scenario("adult"), quiet)
    breathing = with_overrides(get_scenario("adult-effort-10"), quiet)
    noises = []
    for scenario in (sedated, breathing):
        noisy, _ = drive(SimulatedPlant(scenario), scenario, 9000, seed=5)
        clean_sc = with_overrides(scenario, {"sensor.noise_sigma_mbar": 0.0})
        clean, _ = drive(SimulatedPlant(clean_sc), clean_sc, 9000, seed=5)
        noises.append(noisy - clean)
    np.testing.assert_allclose(noises[0], noises[1], rtol=0, atol=1e-12)
    assert np.std(noises[0]) == pytest.approx(0.02, rel=0.05)


# -- the Pmus profile --------------------------------------------------------------------------


def segment_up(x: float, shape: str) -> float:
    """The rise shapes, typed in from the definition in virtual_bench.scenarios.Effort."""
    if shape == "half-sine":
        return (1.0 - math.cos(math.pi * x)) / 2.0
    if shape == "exponential":
        return (1.0 - math.exp(-3.0 * x)) / (1.0 - math.exp(-3.0))
    return x


def profile_point(t: float, e: Effort) -> float:
    if t < 0.0:
        return 0.0
    if t < e.rise_s:
        return segment_up(t / e.rise_s, e.rise_shape)
    if t < e.rise_s + e.hold_s:
        return 1.0
    x = (t - e.rise_s - e.hold_s) / e.release_s
    if x < 1.0:
        return 1.0 - segment_up(x, e.release_shape)
    return 0.0


@pytest.mark.parametrize("rise_shape", ["half-sine", "exponential", "linear"])
@pytest.mark.parametrize("release_shape", ["half-sine", "exponential", "linear"])
def test_effort_shape_is_the_parametric_definition(rise_shape, release_shape):
    e = Effort(
        amplitude_mbar=1.0,
        rise_s=0.4,
        hold_s=0.15,
        release_s=0.3,
        rise_shape=rise_shape,
        release_shape=release_shape,
    )
    t = np.linspace(-0.1, 1.0, 1101)
    got = effort_shape(t, e.rise_s, e.hold_s, e.release_s, rise_shape, release_shape)
    np.testing.assert_allclose(got, [profile_point(x, e) for x in t], rtol=0, atol=1e-14)
    # landmarks: 0 at the onset, the peak through the hold, 0 from the end of the release on
    at = effort_shape(
        np.array([0.0, 0.4, 0.5, 0.85, 0.9]), 0.4, 0.15, 0.3, rise_shape, release_shape
    )
    np.testing.assert_allclose(at, [0.0, 1.0, 1.0, 0.0, 0.0], atol=1e-15)
    assert np.all(np.diff(got[(t >= 0) & (t < 0.4)]) > 0)  # rises
    assert np.all(np.diff(got[(t > 0.55) & (t < 0.85)]) < 0)  # falls
    if rise_shape == "half-sine":
        assert effort_shape(0.2, 0.4, 0.15, 0.3, rise_shape)[()] == pytest.approx(0.5, abs=1e-15)


@pytest.mark.parametrize("double_delay_s", [0.5, 1.2])
def test_plant_pmus_is_the_max_of_its_efforts_profiles(double_delay_s):
    """Pmus in the truth, sample by sample, is max_i a_i shape((k - n_i) Ts) over the efforts the
    plant lists (an independent evaluation of the definition), with doubles and missed slots;
    a double 0.5 s after its first overlaps it (the adult's effort lasts 1 s), 1.2 s does not."""
    scenario = with_overrides(
        get_scenario("adult-effort-10"),
        {"effort.p_double": 0.3, "effort.p_missed": 0.2, "effort.double_delay_s": double_delay_s},
    )
    plant = SimulatedPlant(scenario, seed=11)
    _, truth = drive(plant, scenario, 40_000, seed=11)
    e = scenario.effort
    efforts = plant.efforts()
    assert any(ev.double for ev in efforts) and plant.missed_efforts()
    expected = np.zeros(truth.shape[0])
    for ev in efforts:
        for k in range(ev.onset_sample, min(ev.onset_sample + 600, expected.size)):
            value = ev.amplitude_mbar * profile_point((k - ev.onset_sample) * TS, e)
            expected[k] = max(expected[k], value)
    np.testing.assert_allclose(truth[:, F["p_mus"]], expected, rtol=0, atol=1e-12)
    onsets = np.flatnonzero(truth[:, F["effort_onset"]])
    assert onsets.tolist() == [ev.onset_sample for ev in efforts]
    assert set(np.unique(truth[:, F["effort_onset"]])) == {0.0, 1.0}
    # doubles start double_delay_s after their first effort
    firsts = {ev.onset_sample for ev in efforts if not ev.double}
    for ev in efforts:
        if ev.double:
            assert ev.onset_sample - round(double_delay_s / TS) in firsts
    if double_delay_s < e.duration_s:
        return
    assert truth[onsets, F["p_mus"]].max() == 0.0  # an effort starts from 0 mbar
    # and the list comes back from the recorded channels (where efforts do not overlap)
    back = efforts_from_truth(truth[:, F["p_mus"]], truth[:, F["effort_onset"]], TS)
    assert [b.onset_sample for b in back] == [ev.onset_sample for ev in efforts]
    np.testing.assert_allclose(
        [b.amplitude_mbar for b in back], [ev.amplitude_mbar for ev in efforts], rtol=1e-12
    )


# -- the onset process -------------------------------------------------------------------------


def draw(effort: Effort, seconds: float, seed: int = 0) -> EffortGenerator:
    gen = EffortGenerator(effort, TS)
    gen.reset(seed)
    for _ in range(math.ceil(seconds / TS / 4096)):
        gen.block(4096)
    return gen


@pytest.mark.parametrize("law", ["lognormal", "gamma"])
def test_intervals_have_the_mean_and_cv_asked(law):
    """4000 intervals of mean 60/20 = 3 s and CV 0.15: the sample mean is within 4 standard
    errors (0.15 * 3 / sqrt(4000) = 7.1 ms, so 28 ms), the sample CV within 0.01 (its standard
    error is about 0.0018; rounding onsets to 2 ms adds 0.0002)."""
    effort = Effort(amplitude_mbar=5, rate_per_min=20, rate_cv=0.15, interval_distribution=law)
    gen = draw(effort, 4001 * 3.0 + 10)
    onsets = np.array([ev.onset_sample for ev in gen.efforts()])[:4001] * TS
    assert onsets[0] == effort.first_onset_s
    intervals = np.diff(onsets)
    assert intervals.size == 4000
    assert abs(intervals.mean() - 3.0) < 0.028
    assert abs(intervals.std(ddof=1) / intervals.mean() - 0.15) < 0.01
    # the instantaneous rate's CV: the same for the lognormal law, close to it for the gamma
    rate = 60.0 / intervals
    assert abs(rate.std(ddof=1) / rate.mean() - 0.15) < 0.02
    if law == "lognormal":  # and a lognormal's log is normal: skewness of ln(I) near 0
        log_i = np.log(intervals)
        assert abs(np.mean((log_i - log_i.mean()) ** 3) / log_i.std() ** 3) < 0.15
    else:  # a gamma's skewness is 2 cv = 0.30 (standard error about 0.04)
        skew = np.mean((intervals - intervals.mean()) ** 3) / intervals.std() ** 3
        assert abs(skew - 0.30) < 0.15


def test_no_variability_is_a_metronome():
    gen = draw(Effort(amplitude_mbar=5, rate_per_min=24, first_onset_s=0.3), 60.0)
    onsets = [ev.onset_sample for ev in gen.efforts()]
    assert onsets[:4] == [150, 1400, 2650, 3900]
    assert set(np.diff(onsets)) == {1250}
    assert {ev.amplitude_mbar for ev in gen.efforts()} == {5.0}


def test_missed_and_double_efforts_occur_at_their_probabilities():
    """5000 slots, p_missed = 0.1 and p_double = 0.15: each frequency within 4 binomial standard
    errors (0.0042 and 0.0054 of the slots; doubles counted per effort made)."""
    effort = Effort(
        amplitude_mbar=8, rate_per_min=30, rate_cv=0.1, p_missed=0.1, p_double=0.15,
        double_delay_s=0.6, rise_s=0.2, hold_s=0.0, release_s=0.2,
    )  # fmt: skip
    gen = draw(effort, 5000 * 2.0 + 1.0, seed=3)
    efforts, missed = gen.efforts(), gen.missed()
    regular = [ev for ev in efforts if not ev.double]
    doubles = [ev for ev in efforts if ev.double]
    slots = len(regular) + len(missed)
    assert 4950 < slots < 5050
    assert abs(len(missed) / slots - 0.1) < 4 * math.sqrt(0.1 * 0.9 / slots)
    assert abs(len(doubles) / len(regular) - 0.15) < 4 * math.sqrt(0.15 * 0.85 / len(regular))


def test_amplitudes_have_the_mean_and_cv_asked():
    effort = Effort(amplitude_mbar=10, rate_per_min=30, amplitude_cv=0.2, rise_s=0.3, release_s=0.3)
    peaks = np.array([ev.amplitude_mbar for ev in draw(effort, 6000.0).efforts()])
    assert peaks.size > 2900
    assert abs(peaks.mean() - 10.0) < 4 * 2.0 / math.sqrt(peaks.size)
    assert abs(peaks.std(ddof=1) / peaks.mean() - 0.2) < 0.015
    assert peaks.min() > 0


def test_the_effort_stream_is_the_documented_one_and_follows_the_seed():
    """Same seed, same efforts; another seed, others; and the stream is
    default_rng(SeedSequence([seed, EFFORT_STREAM])): five uniforms per slot."""
    effort = Effort(amplitude_mbar=5, rate_per_min=20, rate_cv=0.2, first_onset_s=0.0)
    a, b, c = draw(effort, 100.0, 4), draw(effort, 100.0, 4), draw(effort, 100.0, 5)
    assert a.efforts() == b.efforts() != c.efforts()
    u = np.random.default_rng(np.random.SeedSequence([4, EFFORT_STREAM])).random(10)
    s = math.sqrt(math.log1p(0.2**2))
    from scipy.special import ndtri

    first_interval = 3.0 * math.exp(s * ndtri(u[0]) - s * s / 2)
    assert a.efforts()[1].onset_sample == round(first_interval / TS)


def test_changing_the_missed_probability_keeps_the_other_efforts():
    """Common random numbers: the slots that are not missed keep their times and peaks."""
    base = Effort(amplitude_mbar=6, rate_per_min=20, rate_cv=0.15, amplitude_cv=0.1)
    some_missed = dataclasses.replace(base, p_missed=0.3)
    all_efforts = {ev.onset_sample: ev for ev in draw(base, 300.0).efforts()}
    fewer = draw(some_missed, 300.0)
    assert 0 < len(fewer.missed())
    for ev in fewer.efforts():
        assert all_efforts[ev.onset_sample] == ev
    assert set(fewer.missed()) <= set(all_efforts)


# -- the equation of motion --------------------------------------------------------------------


@pytest.mark.parametrize("name", ["adult-effort-10", "baby-effort-5"])
def test_equation_of_motion_holds_on_the_truth(name):
    """P_aw + P_mus = R Q + R2 Q|Q| + V/C at every sample (the node is solved to 1e-9 mbar), and
    V is the trapezoidal integral of Q (the plant's integration rule, exactly)."""
    scenario = with_overrides(get_scenario(name), {"patient.resistance_quadratic": 4.0})
    plant = SimulatedPlant(scenario, seed=2)
    _, truth = drive(plant, scenario, 12_000, seed=2, dither=1.0)
    p = scenario.patient
    q = truth[:, F["q_patient"]]
    residual = (
        truth[:, F["p_aw"]]
        + truth[:, F["p_mus"]]
        - p.resistance * q
        - p.resistance_quadratic * q * np.abs(q)
        - truth[:, F["volume"]] / p.compliance
    )
    assert np.abs(residual).max() < 1e-8
    assert truth[:, F["p_mus"]].max() > 0.5 * scenario.effort.amplitude_mbar
    trapezoid = np.concatenate([[0.0], np.cumsum(0.5 * TS * (q[1:] + q[:-1]))])
    np.testing.assert_allclose(truth[:, F["volume"]], trapezoid, rtol=0, atol=1e-12)
    # p_lung is the alveolar pressure: P_aw - p_lung is the resistive drop
    np.testing.assert_allclose(
        truth[:, F["p_aw"]] - truth[:, F["p_lung"]],
        p.resistance * q + p.resistance_quadratic * q * np.abs(q),
        rtol=0,
        atol=1e-8,
    )


@pytest.mark.parametrize(
    "name, overrides",
    [
        ("adult-effort-10", {}),
        ("baby-effort-10", {}),
        ("pediatric-effort-10", {"patient.resistance_2": 30.0, "patient.compliance_2": 0.005}),
    ],
)
def test_lung_volume_matches_an_independent_ode_solution(name, overrides):
    """The lung driven by the truth's P_aw + P_mus (linear between samples), integrated by
    scipy's RK45 to 1e-10: its volume equals the plant's within 1e-4 of the tidal volume (the
    trapezoidal rule's error is about (Ts/tau)^2/12, 1.5e-5 at the baby's tau = 0.15 s). Without
    Pmus in the drive, the volumes differ by far more: the check sees the effort."""
    scenario = with_overrides(get_scenario(name), overrides)
    plant = SimulatedPlant(scenario, seed=1)
    n = 6000
    _, truth = drive(plant, scenario, n, seed=1)
    t = np.arange(n + 1) * TS
    pat = scenario.patient
    comps = [(pat.resistance, pat.compliance)]
    if pat.compliance_2 is not None:
        comps.append((pat.resistance_2, pat.compliance_2))

    def volume(pressure):
        def f(tt, x):
            d = np.interp(tt, t, pressure)
            return [(d - xi) / (r * c) for xi, (r, c) in zip(x, comps, strict=True)]

        sol = solve_ivp(f, (0, t[-1]), [0.0] * len(comps), t_eval=t, rtol=1e-10, atol=1e-12,
                        max_step=TS)  # fmt: skip
        return sum(c * sol.y[i] for i, (_, c) in enumerate(comps))

    v = truth[:, F["volume"]]
    tidal = v.max() - v.min()
    with_effort = volume(truth[:, F["p_aw"]] + truth[:, F["p_mus"]])
    assert np.abs(with_effort - v).max() < 1e-4 * tidal
    without = volume(truth[:, F["p_aw"]])
    assert np.abs(without - v).max() > 0.05 * tidal


# -- scenarios and truth -------------------------------------------------------------------------


def test_the_effort_scenarios_are_the_paper_patients_breathing():
    names = effort_scenario_names()
    assert names == tuple(
        f"{p}-effort-{a}" for p in ("adult", "pediatric", "baby") for a in (5, 10)
    )
    for name in names:
        scenario = get_scenario(name)
        patient, _, amplitude = name.partition("-effort-")
        paper = get_scenario(patient)
        assert scenario.name == name
        assert dataclasses.replace(scenario, name=patient, effort=Effort()) == paper
        e = scenario.effort
        assert e.amplitude_mbar == float(amplitude)
        assert e.rate_cv == 0.15
        # a spontaneous rate above the set (backup) rate, with room for the effort in a breath
        assert (
            paper.ventilation.rate_per_min < e.rate_per_min <= 1.3 * paper.ventilation.rate_per_min
        )
        assert e.duration_s < 0.5 * 60.0 / e.rate_per_min
    assert get_scenario("baby-effort-10+no-leak").leak.k == 0.0


def test_efforts_appear_in_a_run_record(tmp_path):
    """p_mus and effort_onset reach the MCAP truth and read back."""
    from hil.cli import main as hil_main
    from hil.recording import read_run

    path = tmp_path / "run.mcap"
    code = hil_main(
        ["run", "--scenario", "baby-effort-10", "--rig", "direct", "--controller", "integral",
         "--breaths", "4", "--record", str(path)]
    )  # fmt: skip
    assert code in (0, 3)
    rec = read_run(path)
    samples = rec.samples["integral"]
    assert samples["p_mus"].max() > 5.0
    onsets = np.flatnonzero(samples["effort_onset"] == 1.0)
    assert len(onsets) >= 3
    assert np.all(samples["p_mus"][onsets] == 0.0)


def test_physical_faults_keep_the_patients_efforts():
    """A disconnection and a patient change swap the plant's parameters, not its efforts: Pmus is
    the same sample for sample as without the faults, and the lung still obeys its equation."""
    from virtual_bench.faults import FaultSchedule, FaultyPlant, parse_fault_option

    scenario = get_scenario("pediatric-effort-10")
    options = ("disconnect@2s-4s", "patient@6s-9s,resistance=25,compliance=0.02")
    schedule = FaultSchedule(fault=tuple(parse_fault_option(o) for o in options))
    plant = FaultyPlant(SimulatedPlant(scenario), schedule, scenario.ventilation.period_s)
    _, truth = drive(plant, scenario, 6000, seed=4)
    _, healthy = drive(SimulatedPlant(scenario), scenario, 6000, seed=4)
    np.testing.assert_array_equal(truth[:, F["p_mus"]], healthy[:, F["p_mus"]])
    np.testing.assert_array_equal(truth[:, F["effort_onset"]], healthy[:, F["effort_onset"]])
    assert plant.efforts() == [e for e in plant.inner.efforts()] and plant.efforts()
    assert not np.array_equal(truth[:, F["p_aw"]], healthy[:, F["p_aw"]])
    k = slice(round(6.5 / TS), round(8.5 / TS))  # inside the patient change
    q = truth[k, F["q_patient"]]
    residual = truth[k, F["p_aw"]] + truth[k, F["p_mus"]] - 25 * q - truth[k, F["volume"]] / 0.02
    assert np.abs(residual).max() < 1e-8


def test_an_apnoea_stops_the_efforts_and_they_come_back_as_they_were():
    base = Effort(amplitude_mbar=6, rate_per_min=20, rate_cv=0.15, p_missed=0.1)
    apnoea = dataclasses.replace(base, apnoea_start_s=30.0, apnoea_end_s=60.0)
    forever = dataclasses.replace(base, apnoea_start_s=30.0)
    all_onsets = [ev.onset_sample for ev in draw(base, 120.0).efforts()]
    with_apnoea = draw(apnoea, 120.0)
    onsets = [ev.onset_sample for ev in with_apnoea.efforts()]
    assert onsets == [n for n in all_onsets if not 30.0 <= n * TS < 60.0]
    assert len(onsets) < len(all_onsets) - 5
    assert set(with_apnoea.missed()) <= set(draw(base, 120.0).missed())
    assert max(ev.onset_sample for ev in draw(forever, 120.0).efforts()) * TS < 30.0
    with pytest.raises(ConfigError, match=r"effort\.apnoea_end_s"):
        dataclasses.replace(base, apnoea_start_s=30.0, apnoea_end_s=20.0)
    with pytest.raises(ConfigError, match=r"effort\.apnoea_end_s"):
        dataclasses.replace(base, apnoea_end_s=20.0)
    # and from the command line's --set, none included
    s = with_overrides(get_scenario("adult-effort-5"), {"effort.apnoea_start_s": "40"})
    assert s.effort.apnoea_start_s == 40.0 and s.effort.apnoea_end_s is None
    assert with_overrides(s, {"effort.apnoea_start_s": "none"}).effort.apnoea_start_s is None


def test_no_efforts_come_from_channels_that_know_nothing():
    nan = np.full(1000, np.nan)
    assert efforts_from_truth(nan, nan, TS) == []
    assert efforts_from_truth(np.zeros(1000), np.zeros(1000), TS) == []
