"""Q filter: symmetric, the requested cut-off, response matches scipy.signal.freqz."""

import numpy as np
import pytest
import scipy.signal

from rc import QFilter, RCParameterError, design_q

TS = 0.002


@pytest.mark.parametrize(("order", "cutoff"), [(50, 23.0), (30, 40.0), (80, 10.0)])
def test_q_is_symmetric_with_the_requested_cutoff_and_matches_freqz(order, cutoff):
    q = design_q(order, cutoff, TS)
    assert q.taps.size == order + 1 and q.p_q == order // 2 and q.cutoff_hz == cutoff
    np.testing.assert_array_equal(q.taps, q.taps[::-1])
    assert q.taps.sum() == pytest.approx(1.0, abs=1e-12)
    assert q.response(np.array([cutoff]))[0] == pytest.approx(0.5, abs=0.01)  # -6 dB (firwin)
    freq = np.linspace(0, 250, 501)
    _, h = scipy.signal.freqz(q.taps, 1, worN=freq, fs=1 / TS)
    shifted = h * np.exp(2j * np.pi * freq * TS * q.p_q)  # forward shift z^p_q
    assert np.abs(shifted.imag).max() < 1e-12  # zero phase
    np.testing.assert_allclose(q.response(freq), shifted.real, atol=1e-12)
    assert np.abs(q.response(freq[freq > 2 * cutoff + 10])).max() < 0.01  # stop band


def test_identity_and_bad_parameters():
    q = QFilter.identity()
    np.testing.assert_array_equal(q.response(np.array([0.0, 100.0])), [1.0, 1.0])
    with pytest.raises(RCParameterError) as info:
        design_q(51, 23.0)
    assert info.value.field == "q_order"
    with pytest.raises(RCParameterError) as info:
        design_q(50, 250.0)
    assert info.value.field == "cutoff_hz" and "250" in info.value.accepted
    with pytest.raises(RCParameterError) as info:
        QFilter(np.array([0.2, 0.5, 0.3]))
    assert info.value.field == "q_taps"


def test_hann_window_has_a_much_lower_far_stop_band():
    freq = np.linspace(100, 250, 300)
    hamming, hann = design_q(50, 23.0), design_q(50, 23.0, window="hann")
    assert np.abs(hann.response(freq)).max() < 0.1 * np.abs(hamming.response(freq)).max()
    assert hann.response(np.array([23.0]))[0] == pytest.approx(0.5, abs=0.01)
    with pytest.raises(RCParameterError) as info:
        design_q(50, 23.0, window="no-such-window")
    assert info.value.field == "q_window"
