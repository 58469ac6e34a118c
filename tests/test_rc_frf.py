"""Multisine and FRF estimation, against scipy.signal.freqz of known systems (open, closed loop)."""

import numpy as np
import pytest
import scipy.signal

from rc import FRF, IntegralController, RCParameterError, estimate_frf, mean_frf, multisine
from rc.linear import LinearPlant

TS = 0.002
P = 500  # 1 s period: 1 Hz resolution


def known_system():
    """A 2nd-order resonance with 12 samples of delay (lfilter form, z^-1)."""
    b, a = scipy.signal.butter(2, 40, fs=1 / TS)
    return np.concatenate([np.zeros(12), b]), a


@pytest.mark.parametrize("phases", ["random", "schroeder"])
def test_multisine_excites_exactly_its_bins_with_flat_amplitude(phases):
    ms = multisine(P, TS, f_max_hz=100.0, rms=0.5, seed=4, phases=phases)
    assert ms.signal.shape == (P,)
    np.testing.assert_array_equal(ms.excited_bins, np.arange(1, 101))
    assert np.sqrt(np.mean(ms.signal**2)) == pytest.approx(0.5, rel=1e-12)
    assert abs(ms.signal.mean()) < 1e-12
    spectrum = np.abs(np.fft.rfft(ms.signal))
    np.testing.assert_allclose(spectrum[ms.excited_bins], spectrum[1], rtol=1e-9)
    others = np.setdiff1d(np.arange(spectrum.size), ms.excited_bins)
    assert spectrum[others].max() < 1e-9 * spectrum[1]


def test_multisine_is_reproducible_by_seed_and_stays_below_nyquist():
    a = multisine(P, TS, 1000.0, 1.0, seed=1)
    np.testing.assert_array_equal(a.signal, multisine(P, TS, 1000.0, 1.0, seed=1).signal)
    assert not np.array_equal(a.signal, multisine(P, TS, 1000.0, 1.0, seed=2).signal)
    assert a.excited_bins.max() == P // 2 - 1  # Nyquist bin itself is not excited
    with pytest.raises(RCParameterError) as info:
        multisine(P, TS, 0.5, 1.0)
    assert info.value.field == "f_max_hz"


def test_estimate_of_a_known_system_equals_freqz_and_variance_shrinks_with_periods():
    b, a = known_system()
    ms = multisine(P, TS, 240.0, 1.0, seed=0)
    rng = np.random.default_rng(5)
    n_periods = 40
    r = np.tile(ms.signal, n_periods)
    y = scipy.signal.lfilter(b, a, r) + 0.05 * rng.normal(size=r.size)
    _, exact = scipy.signal.freqz(b, a, worN=ms.excited_bins / (P * TS), fs=1 / TS)

    short = estimate_frf(r[: 12 * P], y[: 12 * P], P, 2, ms.excited_bins, TS)
    full = estimate_frf(r, y, P, 2, ms.excited_bins, TS, label="lp", operating_point=5)
    np.testing.assert_allclose(full.freq_hz, np.arange(1, 241))
    assert full.label == "lp" and full.operating_point == 5.0
    # within 4 standard deviations at (nearly) every frequency, and close overall
    z = np.abs(full.response - exact) / np.sqrt(full.variance)
    assert np.mean(z < 4.0) > 0.99
    assert np.abs(full.response - exact).max() < 0.05
    # variance of the mean ~ 1/number of periods: 10 vs 38 kept periods
    ratio = np.median(short.variance) / np.median(full.variance)
    assert 2.5 < ratio < 6.0
    # the variance estimate is right: it matches the actual squared error on average
    assert np.mean(np.abs(full.response - exact) ** 2) / np.mean(full.variance) == pytest.approx(
        1.0, abs=0.3
    )


def test_closed_loop_estimate_equals_the_analytic_complementary_sensitivity():
    # plant: 12 samples command -> measurement (counting the plant step), first-order lag
    pole = np.exp(-TS / 0.02)
    b_p = np.concatenate([np.zeros(12), [0.8 * (1 - pole)]])
    a_p = np.array([1.0, -pole])
    ms = multisine(P, TS, 240.0, 0.5, seed=2)
    r = 5.0 + np.tile(ms.signal, 30)
    plant, ctl = LinearPlant(b_p, a_p), IntegralController(u_min=-1e9, u_max=1e9)
    y = np.empty_like(r)
    y_k = plant.reset()
    for k, r_k in enumerate(r):
        y[k] = y_k
        y_k = plant.step(ctl.step(r_k, y_k))
    est = estimate_frf(r, y, P, 20, ms.excited_bins, TS)
    # T = PC / (1 + PC) with C = g z^-1 / (1 - z^-1), pointwise from freqz
    f = est.freq_hz
    _, p_resp = scipy.signal.freqz(b_p, a_p, worN=f, fs=1 / TS)
    _, c_resp = scipy.signal.freqz([0, 0.01257], [1, -1], worN=f, fs=1 / TS)
    t_exact = p_resp * c_resp / (1 + p_resp * c_resp)
    np.testing.assert_allclose(est.response, t_exact, rtol=1e-6, atol=1e-8)
    # 13 samples of pure delay in T: the phase at high frequency follows -13 w (plus the lag)
    assert np.all(est.variance < 1e-20)  # noise-free and in steady state


def test_mean_frf_and_grid_mismatch():
    f = np.arange(1.0, 11.0)
    one = FRF(f, np.ones(10) * (1 + 1j), np.full(10, 0.2), TS, "a")
    two = FRF(f, np.ones(10) * (3 - 1j), np.full(10, 0.2), TS, "b")
    m = mean_frf([one, two])
    np.testing.assert_allclose(m.response, 2.0)
    np.testing.assert_allclose(m.variance, 0.1)
    with pytest.raises(RCParameterError) as info:
        mean_frf([one, FRF(f + 0.5, one.response, one.variance, TS, "c")])
    assert info.value.field == "frfs"


def test_estimate_frf_refuses_too_few_periods():
    ms = multisine(P, TS, 100.0, 1.0)
    r = np.tile(ms.signal, 3)
    with pytest.raises(RCParameterError) as info:
        estimate_frf(r, r, P, 2, ms.excited_bins, TS)
    assert info.value.field == "n_periods_transient" and "at most 1" in str(info.value)
