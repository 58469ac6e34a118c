"""Parametric fit: recovers a known 4th-order-plus-delay system; delay estimation; stable poles."""

import numpy as np
import pytest
import scipy.signal

from rc import (
    FRF,
    ParametricModel,
    RCParameterError,
    delay_scan,
    estimate_delay,
    fit_frf,
    phase_slope_delay,
)

TS = 0.002
FREQ = np.arange(0.5, 250.0, 0.5)


def true_model(delay=12):
    poles = [0.97, 0.9, 0.8 * np.exp(0.3j), 0.8 * np.exp(-0.3j)]
    a = np.real(np.poly(poles))
    b = np.real(np.poly([0.5, -0.3, 0.2]))  # 3 zeros: relative degree 1
    b *= np.sum(a) / np.sum(b)  # unit DC gain, like a complementary sensitivity
    return ParametricModel(b, a, delay, TS)


def frf_of(model, noise=0.0, seed=0):
    resp = model.response(FREQ)
    rng = np.random.default_rng(seed)
    resp = resp + noise * (rng.normal(size=FREQ.size) + 1j * rng.normal(size=FREQ.size))
    return FRF(FREQ, resp, np.full(FREQ.size, 2 * noise**2), TS, "synthetic")


def test_model_response_matches_scipy_dlti():
    m = true_model()
    _, h = scipy.signal.dfreqresp(m.to_dlti(), w=2 * np.pi * FREQ * TS)
    np.testing.assert_allclose(m.response(FREQ), h, rtol=1e-10, atol=1e-12)
    assert m.relative_degree == 1 and m.total_delay == 13
    impulse = m.simulate(np.r_[1.0, np.zeros(40)])
    assert np.all(impulse[:13] == 0) and impulse[13] == pytest.approx(m.b[0])


def test_fit_recovers_a_known_fourth_order_system_with_delay():
    truth = true_model()
    model, errors = fit_frf(frf_of(truth), order=4, delay=12, relative_degree=1, band_hz=60.0)
    # two ways: coefficients/poles, and the response over and beyond the band
    np.testing.assert_allclose(
        np.sort_complex(model.poles), np.sort_complex(truth.poles), atol=1e-6
    )
    np.testing.assert_allclose(model.b, truth.b, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(model.response(FREQ), truth.response(FREQ), atol=1e-6)
    assert set(errors) == {"0-5 Hz", "5-15 Hz", "15-30 Hz", "30-60 Hz"}
    assert max(errors.values()) < 1e-6
    assert model.delay == 12 and model.is_stable


def test_fit_with_noise_stays_close_and_reports_band_errors():
    truth = true_model()
    model, errors = fit_frf(frf_of(truth, noise=0.01, seed=3))
    band = FREQ <= 60
    deviation = np.abs(model.response(FREQ[band]) - truth.response(FREQ[band]))
    assert deviation.max() < 0.04 and np.sqrt(np.mean(deviation**2)) < 0.01  # noise 0.014/point
    assert errors["0-5 Hz"] < 0.04 and model.is_stable


def test_estimate_delay_finds_the_delay_and_phase_slope_bounds_it():
    for d in (5, 12, 20):
        assert estimate_delay(frf_of(true_model(d))) == d  # exact without noise
        frf = frf_of(true_model(d), noise=0.002, seed=d)
        assert abs(estimate_delay(frf) - d) <= 1  # +-1 sample with noise
        scan = delay_scan(frf_of(true_model(d)), candidates=range(d - 2, d + 3), band_hz=200.0)
        assert scan[d] < 1e-6 and scan[d + 1] > 1e3 * scan[d]  # a longer delay cannot fit
        # the phase slope is the pure delay plus the dynamics' group delay (analytic, scipy)
        slope = phase_slope_delay(frf, 60.0)
        w = 2 * np.pi * FREQ[FREQ <= 60] * TS
        _, gd = scipy.signal.group_delay((true_model(d).numerator_zinv(), true_model(d).a), w=w)
        assert slope > d + 1
        assert gd.min() - 0.1 < slope < gd.max() + 0.1


def test_fit_enforces_stable_poles():
    # an unstable "measurement" (pole at 1.05): the fit must still return a stable model
    a = np.real(np.poly([1.05, 0.5, 0.3, 0.2]))
    unstable = FRF(
        FREQ,
        ParametricModel(np.array([1.0, 0.1, 0.1]), a, 12, TS).response(FREQ),
        np.zeros(FREQ.size),
        TS,
    )
    model, _ = fit_frf(unstable)
    assert model.is_stable and np.abs(model.poles).max() <= 0.995 + 1e-9


def test_bad_fit_parameters_are_named():
    frf = frf_of(true_model())
    with pytest.raises(RCParameterError) as info:
        fit_frf(frf, order=4, relative_degree=5)
    assert info.value.field == "relative_degree"
    with pytest.raises(RCParameterError) as info:
        fit_frf(frf, band_hz=1.0)
    assert info.value.field == "band_hz"
    with pytest.raises(RCParameterError) as info:
        fit_frf(frf, delay=-1)
    assert info.value.field == "delay"
