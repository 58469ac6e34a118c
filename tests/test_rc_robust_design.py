"""The design procedure, robust: exact linearisation, FRF accuracy, per-experiment seeds,
continuity of the design in the data, the delay estimate on plant variants, acceptance over
seeds, and the CLI's refusals."""

import dataclasses
import json

import numpy as np
import pytest

from hil.cli import main
from hil.commands.design import DEFAULT_Q_WINDOW
from hil.identify import IdentificationSettings, experiment_seeds, identify
from rc.controllers import INTEGRAL_GAIN
from rc.design import design_rc, save_design
from rc.fit import ParametricModel, estimate_delay
from rc.frf import mean_frf
from rc.zpetc import zpetc
from virtual_bench.linearise import closed_loop_response, operating_point, plant_response
from virtual_bench.plant import SimulatedPlant
from virtual_bench.scenarios import get_scenario

PAPER = ("adult", "pediatric", "baby")


def _quiet(scenario):
    sensor = dataclasses.replace(scenario.sensor, noise_sigma_mbar=0.0, quantisation_mbar=0.0)
    return dataclasses.replace(scenario, sensor=sensor)


@pytest.mark.parametrize(("name", "level"), [("adult", 15.0), ("baby", 10.0)])
def test_linearisation_matches_the_plants_small_signal_impulse_response(name, level):
    # way 1: the model equations linearised (virtual_bench.linearise); way 2: the simulated
    # plant itself, settled at the operating point, minus the same run with a 1e-3 mbar impulse
    scenario = _quiet(get_scenario(name))
    u0 = operating_point(scenario, level)["u"]
    runs = []
    for amp in (0.0, 1e-3):
        plant = SimulatedPlant(scenario)
        for _ in range(20000):
            y = plant.step(u0)
        runs.append(np.array([plant.step(u0 + (amp if k == 0 else 0.0)) for k in range(8192)]))
    assert y == pytest.approx(level, abs=1e-9)  # the operating point is the steady state
    h = (runs[1] - runs[0]) / 1e-3
    f = np.arange(1.0, 250.0)
    zi = np.exp(-2j * np.pi * f * scenario.ts)
    numeric = np.polyval(h[::-1], zi) * zi
    exact = plant_response(scenario, level, f)
    np.testing.assert_allclose(numeric, exact, rtol=1e-4, atol=0)


@pytest.fixture(scope="module")
def paper_frfs():
    scenarios = [get_scenario(n) for n in PAPER]
    return scenarios, {s: identify(scenarios, IdentificationSettings(seed=s)) for s in (0, 1, 2)}


def test_default_experiment_meets_the_frf_accuracy_targets_within_60_bench_seconds(paper_frfs):
    scenarios, by_seed = paper_frfs
    assert 6 * IdentificationSettings().seconds <= 60.0
    points = [
        (s, lvl) for s in scenarios for lvl in (s.ventilation.peep_mbar, s.ventilation.ipap_mbar)
    ]
    for frfs in by_seed.values():
        for frf, (s, lvl) in zip(frfs, points, strict=True):
            exact = closed_loop_response(s, lvl, frf.freq_hz, INTEGRAL_GAIN)
            rel = np.abs(frf.response - exact) / np.abs(exact)
            assert rel[frf.freq_hz <= 23].max() <= 0.10, frf.label
            assert rel[frf.freq_hz <= 50].max() <= 0.25, frf.label
            # the variance estimate is the size of the error (within a factor 3 in median)
            band = frf.freq_hz <= 50
            ratio = np.median(rel[band]) / np.median(frf.relative_std[band])
            assert 1 / 3 < ratio < 3, frf.label


def test_every_experiment_has_its_own_phases_and_noise():
    labels = [f"{n}-{lvl}" for n in PAPER for lvl in ("peep", "ipap")]
    noise = {experiment_seeds(0, label)[1] for label in labels}
    assert len(noise) == 6
    assert experiment_seeds(0, "adult-peep")[1] != experiment_seeds(1, "adult-peep")[1]
    # independent of which other scenarios are identified in the same call
    alone = identify([get_scenario("baby")], IdentificationSettings(seed=3))
    together = identify([get_scenario(n) for n in PAPER], IdentificationSettings(seed=3))
    np.testing.assert_array_equal(alone[0].response, together[4].response)


def test_designs_from_different_seeds_are_accepted_with_margin_at_most_0_4(paper_frfs):
    _, by_seed = paper_frfs
    for seed, frfs in by_seed.items():
        design = design_rc(frfs, q_window=DEFAULT_Q_WINDOW)
        assert design.stable and design.worst.max_value <= 0.4, seed


def test_the_design_is_continuous_in_the_data(paper_frfs):
    # a relative FRF perturbation of 1e-3 moves L (in the Q band) and the margin by as little
    _, by_seed = paper_frfs
    frfs = by_seed[0]
    rng = np.random.default_rng(1)
    base = design_rc(frfs, q_window=DEFAULT_Q_WINDOW)
    f = np.linspace(0.5, 23.0, 50)
    for eps in (1e-3, 1e-4):
        moved = [
            dataclasses.replace(
                x, response=x.response * (1 + eps * rng.standard_normal(x.response.size))
            )
            for x in frfs
        ]
        other = design_rc(moved, q_window=DEFAULT_Q_WINDOW)
        dl = np.abs(other.learning_filter.response(f) / base.learning_filter.response(f) - 1)
        assert dl.max() < 20 * eps
        assert abs(other.worst.max_value - base.worst.max_value) < 20 * eps


def test_zpetc_has_no_cliff_where_a_slow_zero_crosses_the_old_radius():
    # a slow real zero moved across 0.995 (where the hard split flipped): L T changes smoothly
    a = np.real(np.poly([0.995, 0.95, 0.6]))
    f = np.linspace(0.5, 240.0, 400)

    def tl(c, rule):
        b = np.real(np.poly([c, -1.3]))
        b *= np.sum(a) / np.sum(b)
        model = ParametricModel(b, a, 12)
        return np.abs(model.response(f) * zpetc(model, rule=rule).response(f))

    blend = [tl(c, "blend") for c in (0.9949, 0.9951)]
    split = [tl(c, "split") for c in (0.9949, 0.9951)]
    assert np.abs(blend[1] - blend[0]).max() < 1e-2
    assert np.abs(split[1] - split[0]).max() > 1e2  # the cliff the blend removes


@pytest.mark.parametrize("extra", [0, 1, 3, 6, 8])
def test_delay_estimate_is_exact_with_extra_pilot_line_delay(extra):
    scenarios = []
    for n in PAPER:
        s = get_scenario(n)
        sensor = dataclasses.replace(s.sensor, delay_samples=s.sensor.delay_samples + extra)
        scenarios.append(dataclasses.replace(s, sensor=sensor))
    mean = mean_frf(identify(scenarios, IdentificationSettings(seed=extra)))
    assert estimate_delay(mean, integral_gain=INTEGRAL_GAIN) == 12 + extra


@pytest.mark.parametrize("variant", ["long-hose", "slow-blower", "noise-x4"])
def test_delay_estimate_is_exact_on_the_benchmark_variants(variant):
    from hil.benchmarks.design import variant_scenario

    scenarios = [variant_scenario(get_scenario(n), variant) for n in PAPER]
    mean = mean_frf(identify(scenarios, IdentificationSettings(seed=5)))
    expected = scenarios[0].total_delay_samples
    assert estimate_delay(mean, integral_gain=INTEGRAL_GAIN) == expected


def test_out_into_a_missing_directory_is_refused_before_the_work(tmp_path, capsys):
    for cmd in ("identify", "design"):
        argv = [cmd, "--no-record", "--out", str(tmp_path / "nope" / "x.json")]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "--out" in err and "nope" in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1


def test_binary_and_edited_design_files_are_one_line_errors(tmp_path, capsys, paper_frfs):
    binary = tmp_path / "bin.json"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    assert main(["run", "--design", str(binary), "--breaths", "1", "--no-record"]) == 2
    err = capsys.readouterr().err
    assert "bin.json" in err and "UTF-8" in err and len(err.strip().splitlines()) == 1
    design = design_rc(paper_frfs[1][0], q_window=DEFAULT_Q_WINDOW)
    path = save_design(design, tmp_path / "d.json")
    doc = json.loads(path.read_text())
    doc["design"]["cutoff_hz"] = 30.0
    path.write_text(json.dumps(doc))
    assert main(["run", "--design", str(path), "--breaths", "1", "--no-record"]) == 2
    err = capsys.readouterr().err
    assert "checksum" in err and "sha256:" not in err


def test_a_refused_fixed_delay_names_the_estimate(tmp_path, capsys):
    from hil.identify import save_frfs

    # a fixed delay longer than the plant's cannot be fitted (a shorter one the numerator absorbs)
    frfs = identify([get_scenario("pediatric")], IdentificationSettings(seed=2))
    path = save_frfs(frfs, tmp_path / "f.json", IdentificationSettings(seed=2))
    out = tmp_path / "d.json"
    assert main(["design", "--frfs", str(path), "--delay", "20", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "12 samples" in err and "--delay estimate" in err and not out.exists()
    assert main(["design", "--frfs", str(path), "--delay", "estimate", "--out", str(out)]) == 0
