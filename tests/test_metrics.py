"""Per-breath metrics against hand-computed values."""

import math

import numpy as np
import pytest

from hil.metrics import breath_metrics, convergence_breath

TS = 0.002


def _breath(measured, target=None, p_aw=None, volume=None, ti_samples=500):
    n = measured.size
    target = np.where(np.arange(n) < ti_samples, 35.0, 5.0) if target is None else target
    return breath_metrics(
        3,
        target,
        measured,
        measured if p_aw is None else p_aw,
        np.zeros(n) if volume is None else volume,
        peep=5.0,
        ipap=35.0,
        inspiratory_samples=ti_samples,
        ts=TS,
    )


def test_error_norm_of_a_constant_offset_is_offset_times_sqrt_n():
    n = 1500
    target = np.where(np.arange(n) < 500, 35.0, 5.0)
    m = _breath(target - 0.5, target=target)
    assert m["e2_sensor"] == pytest.approx(0.5 * math.sqrt(n), rel=1e-12)
    assert m["rms_sensor"] == pytest.approx(0.5, rel=1e-12)
    assert m["breath"] == 4 and isinstance(m["breath"], int)  # index 3 is the 4th breath


def test_patient_error_uses_the_true_airway_pressure():
    n = 1500
    target = np.where(np.arange(n) < 500, 35.0, 5.0)
    m = _breath(target.copy(), target=target, p_aw=target + 1.0)
    assert m["e2_sensor"] == 0.0
    assert m["e2_patient"] == pytest.approx(math.sqrt(n))


def test_rise_time_of_a_linear_ramp():
    # 100 ms linear ramp 5 -> 35 mbar: the 10-90 % rise takes 80 % of it, 80 ms (40 samples).
    ramp = np.clip(5.0 + 30.0 * np.arange(1500) / 50.0, 5.0, 35.0)
    ramp[500:] = 5.0
    m = _breath(ramp)
    assert m["rise_time"] == pytest.approx(0.080, abs=TS)
    # settled within 5 % (1.5 mbar) of IPAP from sample 48 on (5 + 30*48/50 = 33.8 > 33.5)
    assert m["settling_time"] == pytest.approx(48 * TS, abs=TS)
    assert m["overshoot"] == 0.0


def test_overshoot_undershoot_and_tidal_volume():
    measured = np.where(np.arange(1500) < 500, 35.0, 5.0)
    measured[100] = 38.0
    measured[900] = 3.5
    volume = np.sin(np.linspace(0, np.pi, 1500)) * 0.2
    m = _breath(measured, volume=volume)
    assert m["overshoot"] == pytest.approx(3.0)
    assert m["undershoot"] == pytest.approx(1.5)
    assert m["tidal_volume"] == pytest.approx(200.0, rel=1e-4)


def test_never_settled_is_nan():
    measured = np.full(1500, 5.0)
    m = _breath(measured)
    assert math.isnan(m["settling_time"]) and math.isnan(m["rise_time"])


def test_convergence_breath():
    e2 = np.array([100.0, 50.0, 20.0, 11.5, 10.9, 10.0, 10.0, 10.0])
    # final = 10; 11.5 > 11 so breath 4 is still outside; from breath 5 on within 10 %
    assert convergence_breath(e2) == 5
    assert convergence_breath(np.full(6, 3.0)) == 1


def test_convergence_breath_names_only_breaths_of_the_run():
    # the last breath rises above the band: the error has not settled, no breath is named
    rising = np.array([100.0, 50.0, 20.0, 11.0, 10.0, 10.0, 10.0, 14.0])
    final = rising[-3:].mean()  # 11.33; 14 > 1.1 * 11.33 = 12.47
    assert rising[-1] > 1.1 * final
    assert convergence_breath(rising) is None
    assert convergence_breath(np.array([])) is None
    assert convergence_breath(np.array([5.0, np.nan, 5.0])) == 3  # NaN is outside the band
    for n in range(1, 12):  # any run: a breath 1 .. n, or None
        for e2 in (np.linspace(10, 1, n), np.linspace(1, 10, n), np.full(n, 2.0)):
            b = convergence_breath(e2)
            assert b is None or 1 <= b <= n
            if b is not None:  # from breath b on (1-based) every error is within the band
                final = e2[-3:].mean()
                assert np.all(e2[b - 1 :] <= 1.1 * final)
                assert b == 1 or e2[b - 2] > 1.1 * final


def test_json_breath_numbers_count_from_1_like_the_table(capsys):
    import json

    from hil.cli import main

    argv = ["run", "--rig", "direct", "--breaths", "2", "--no-record", "--json"]
    assert main([*argv, "--controller", "integral"]) == 0
    per_breath = json.loads(capsys.readouterr().out)["per_breath"]["integral"]
    assert [b["breath"] for b in per_breath] == [1, 2]
