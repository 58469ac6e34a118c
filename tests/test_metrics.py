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
    assert m["breath"] == 3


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
