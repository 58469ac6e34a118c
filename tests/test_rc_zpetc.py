"""ZPETC: L T_fit has zero phase (frequency domain) / a symmetric impulse response (time domain)."""

import numpy as np
import pytest
import scipy.signal

from rc import ParametricModel, split_zeros, zpetc

TS = 0.002
FREQ = np.linspace(0.1, 249.9, 600)


def model_with_zeros(zeros, delay=12):
    a = np.real(np.poly([0.95, 0.85, 0.7 * np.exp(0.4j), 0.7 * np.exp(-0.4j)]))
    b = np.real(np.poly(zeros)) if len(zeros) else np.array([1.0])
    b *= np.sum(a) / np.sum(b)
    return ParametricModel(b, a, delay, TS)


CASES = {
    "all cancellable": [0.5, 0.9],
    "slow real zero near +1 is cancelled": [0.97, 0.2],
    "sampling zero near -1": [-0.95, 0.3, 0.6],
    "non-minimum phase": [1.6, 0.4, -0.9],
}


@pytest.mark.parametrize("zeros", CASES.values(), ids=CASES.keys())
def test_l_times_t_has_zero_phase_and_unit_dc_gain(zeros):
    model = model_with_zeros(zeros)
    learning = zpetc(model)
    product = learning.response(FREQ) * model.response(FREQ)
    # way 1: frequency domain -- real and non-negative (zero phase), 1 at DC
    assert np.abs(product.imag).max() < 1e-9
    assert product.real.min() > -1e-9
    dc = learning.response(np.array([0.0])) * model.response(np.array([0.0]))
    assert dc[0] == pytest.approx(1.0, abs=1e-9)
    # gain close to 1 at low frequency (up to ~5 Hz)
    low = FREQ < 5
    np.testing.assert_allclose(np.abs(product[low]), 1.0, atol=0.02)
    # L_c is causal and stable
    assert np.all(np.abs(np.roots(learning.a)) < 1.0)
    # way 2: time domain -- the impulse response of L_c T_fit is z^-P times a symmetric FIR
    # |Bu|^2 / Bu(1)^2 of half-length mu: non-zero only at P - mu .. P + mu, symmetric about P
    impulse = np.zeros(400)
    impulse[0] = 1.0
    h = scipy.signal.lfilter(learning.b, learning.a, model.simulate(impulse))
    centre, mu = learning.preview, learning.preview - model.total_delay
    np.testing.assert_allclose(
        h[centre - mu : centre + 1],
        h[centre + mu : centre - 1 : -1] if centre else h[mu::-1],
        atol=1e-9,
    )
    rest = np.delete(h, np.arange(centre - mu, centre + mu + 1))
    assert np.abs(rest).max() < 1e-9
    assert np.sum(h) == pytest.approx(1.0, abs=1e-9)


def test_all_cancellable_gives_an_exact_inverse_and_preview_p_plus_d():
    model = model_with_zeros([0.5, 0.9])
    learning = zpetc(model)
    assert learning.preview == model.delay + model.relative_degree == 12 + 2
    np.testing.assert_allclose(learning.response(FREQ) * model.response(FREQ), 1.0, atol=1e-9)


def test_uncancellable_zeros_add_their_count_to_the_preview():
    model = model_with_zeros([1.6, 0.4, -0.9])
    cancel, keep = split_zeros(model.zeros)
    np.testing.assert_allclose(np.sort(keep.real), [-0.9, 1.6])
    np.testing.assert_allclose(cancel.real, [0.4])
    assert zpetc(model).preview == 12 + 1 + 2
