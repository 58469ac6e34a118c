"""Run-time controllers: the integral controller is exactly C(z) = g/(z-1); the RC memory equals
the transfer function R = L z^-N Q / (1 - z^-N Q); anti-windup, freeze, reset, set_period."""

from dataclasses import dataclass

import numpy as np
import pytest
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from rc import INTEGRAL_GAIN, IntegralController, RCParameterError, RepetitiveController

INF = float("inf")


@dataclass
class Filters:
    learning_b: np.ndarray
    learning_a: np.ndarray
    preview: int
    q_taps: np.ndarray


def run_open_loop(ctl, e):
    """Feed the error sequence e (target 0, measured -e); return commands and memory outputs."""
    u = np.empty(e.size)
    w = np.empty(e.size)
    for k, ek in enumerate(e):
        u[k] = ctl.step(0.0, -ek)
        w[k] = ctl.rc_output
    return u, w


def memory_by_lfilter(f: Filters, n: int, e: np.ndarray) -> np.ndarray:
    """R = L z^-N Q (1 - z^-N Q)^-1 written as ONE causal rational filter in z^-1:
    R = z^-(N - P - p_q) L_c Q_c / (1 - z^-(N - p_q) Q_c)  (no ring buffer involved)."""
    p_q = (f.q_taps.size - 1) // 2
    num = np.concatenate([np.zeros(n - f.preview - p_q), np.convolve(f.learning_b, f.q_taps)])
    den_mem = np.concatenate([[1.0], np.zeros(n - p_q - 1), -f.q_taps])
    den = np.convolve(f.learning_a, den_mem)
    return scipy.signal.lfilter(num, den, e)


def test_integral_controller_is_g_over_z_minus_1():
    e = np.random.default_rng(1).normal(size=500)
    u, w = run_open_loop(IntegralController(u_min=-INF, u_max=INF), e)
    # C(z) = g / (z - 1) = g z^-1 / (1 - z^-1): two independent realisations
    np.testing.assert_allclose(
        u, scipy.signal.lfilter([0.0, INTEGRAL_GAIN], [1.0, -1.0], e), atol=1e-12
    )
    np.testing.assert_allclose(u[1:], INTEGRAL_GAIN * np.cumsum(e)[:-1], atol=1e-12)
    assert np.all(w == 0.0)


def test_integral_anti_windup_leaves_saturation_as_soon_as_the_error_reverses():
    ctl = IntegralController(u_min=0.0, u_max=10.0)
    for _ in range(
        5000
    ):  # long positive error: a naive integrator would reach 0.01257*5000*5 = 314
        u = ctl.step(10.0, 5.0)
    assert u == 10.0 and ctl.saturated
    ctl.step(0.0, 5.0)  # error reverses (this step still uses the previous error)
    u = ctl.step(0.0, 5.0)
    assert u == pytest.approx(10.0 - INTEGRAL_GAIN * 5.0) and not ctl.saturated
    for _ in range(10000):
        u = ctl.step(0.0, 5.0)
    assert u == 0.0 and ctl.saturated  # cannot push air out


@st.composite
def memory_cases(draw):
    p_q = draw(st.integers(0, 6))
    half = np.array(draw(st.lists(st.floats(0.01, 1.0), min_size=p_q + 1, max_size=p_q + 1)))
    taps = np.concatenate([half[:0:-1], half])
    taps = taps / taps.sum() * draw(st.floats(0.3, 0.95))  # |Q| < 1: bounded memory
    preview = draw(st.integers(0, 20))
    pole = draw(st.floats(-0.8, 0.8))
    b = np.array(draw(st.lists(st.floats(-2.0, 2.0), min_size=1, max_size=4)))
    n = max(preview + p_q, p_q + 1) + draw(st.integers(0, 40))
    seed = draw(st.integers(0, 2**31 - 1))
    return Filters(b, np.array([1.0, -pole]), preview, taps), n, seed


@settings(max_examples=60, deadline=None)
@given(memory_cases())
def test_memory_output_equals_the_transfer_function_R(case):
    f, n, seed = case
    e = np.random.default_rng(seed).normal(size=6 * n + 50)
    ctl = RepetitiveController(f, n, u_min=-INF, u_max=INF)
    _, w = run_open_loop(ctl, e)
    np.testing.assert_allclose(w, memory_by_lfilter(f, n, e), rtol=1e-9, atol=1e-9)


def memory_by_direct_sum(f: Filters, n: int, e: np.ndarray) -> np.ndarray:
    """The defining equations, evaluated offline with plain indexing (non-causal L e known)."""
    p_q, big_p = (f.q_taps.size - 1) // 2, f.preview
    # Arrays indexed from i = -P: L is non-causal, (L e)[i] = x[i + P] is non-zero from i = -P on.
    x = scipy.signal.lfilter(f.learning_b, f.learning_a, e)
    le = np.concatenate([x, np.zeros(big_p)])  # le[j] = (L e)[j - P]
    w = np.zeros(e.size + big_p)  # w[j] = w[j - P]; w is causal (zero before 0)
    for k in range(e.size):
        idx = k - n + p_q - np.arange(f.q_taps.size) + big_p
        ok = idx >= 0
        w[k + big_p] = np.dot(f.q_taps[ok], (w + le)[idx[ok]])
    return w[big_p:]


def test_memory_output_equals_the_direct_non_causal_convolution():
    f = Filters(
        np.array([1.5, -0.7, 0.2]), np.array([1.0, -0.5]), 13, scipy.signal.firwin(51, 23, fs=500)
    )
    n = 13 + 25  # the shortest period the preview allows
    e = np.random.default_rng(3).normal(size=8 * n)
    _, w = run_open_loop(RepetitiveController(f, n, u_min=-INF, u_max=INF), e)
    np.testing.assert_allclose(w, memory_by_direct_sum(f, n, e), rtol=1e-10, atol=1e-10)


def test_period_too_short_for_the_preview_is_refused():
    f = Filters(np.array([1.0]), np.array([1.0]), 13, np.ones(51) / 51)
    with pytest.raises(RCParameterError) as info:
        RepetitiveController(f, 37)
    assert info.value.field == "period_samples" and "38" in str(info.value)
    ctl = RepetitiveController(f, 38)
    with pytest.raises(RCParameterError):
        ctl.set_period(20)
    assert ctl.period_samples == 38  # unchanged after a refused change


def sample_filters():
    return Filters(np.array([2.0, -1.0]), np.array([1.0, -0.3]), 5, np.array([0.25, 0.5, 0.25]))


def test_freeze_stops_learning_and_the_memory_only_smooths_itself_by_q():
    f, n = sample_filters(), 60
    rng = np.random.default_rng(7)
    e_before = rng.normal(size=5 * n)
    outputs = []
    for after in (rng.normal(size=4 * n), 10 * rng.normal(size=4 * n)):  # two different futures
        ctl = RepetitiveController(f, n, u_min=-INF, u_max=INF)
        _, w_before = run_open_loop(ctl, e_before)
        ctl.freeze()
        _, w = run_open_loop(ctl, after)
        assert ctl.frozen and not ctl.learning
        outputs.append(w)
    # never updated with new errors: the output does not depend on the errors after the freeze
    np.testing.assert_array_equal(outputs[0], outputs[1])
    # once the learning filter's state has decayed (pole 0.3: < 1e-13 after 30 samples), each
    # period is Q applied to the one before: w[k] = sum_j qc[j] w[k - N + p_q - j], computed
    # here with np.convolve on the recorded output, not with the controller's ring buffers
    w_all = np.concatenate([w_before, outputs[0]])
    p_q = (f.q_taps.size - 1) // 2
    smoothed = np.convolve(w_all, f.q_taps)[p_q : p_q + w_all.size]  # zero-phase Q of w
    k = np.arange(e_before.size + n + 30, w_all.size)
    np.testing.assert_allclose(w_all[k], smoothed[k - n], rtol=0, atol=1e-12)
    assert np.abs(outputs[0]).max() > 0.1  # what was learned is kept


def test_resume_learns_again_without_a_jump():
    f, n = sample_filters(), 60
    e = np.random.default_rng(8).normal(size=12 * n)
    frozen, resumed = (RepetitiveController(f, n, u_min=-INF, u_max=INF) for _ in range(2))
    for ctl in (frozen, resumed):
        run_open_loop(ctl, e[: 4 * n])
        ctl.freeze()
        run_open_loop(ctl, e[4 * n : 6 * n])
    resumed.resume()
    _, w_frozen = run_open_loop(frozen, e[6 * n :])
    _, w_after = run_open_loop(resumed, e[6 * n :])
    assert resumed.learning and not frozen.learning
    # a new error reaches w no sooner than N - P - p_q samples later: no jump at the resume...
    quiet = n - f.preview - (f.q_taps.size - 1) // 2
    np.testing.assert_array_equal(w_after[:quiet], w_frozen[:quiet])
    # ...and it learns again: the output departs from the frozen memory once new errors arrive
    assert np.abs(w_after[2 * n :] - w_frozen[2 * n :]).max() > 0.1


def test_memory_stops_learning_once_the_integrator_leaves_the_windup_band():
    f, n = sample_filters(), 60
    e = np.full(40 * n, 3.0)  # a constant positive error the command can never remove
    ctl = RepetitiveController(f, n, u_min=0.0, u_max=1.0, windup_band=5.0)
    u, w = run_open_loop(ctl, e)
    assert np.all(u[200:] == 1.0) and ctl.saturated
    # inside the band (state up to u_max + 5) the memory learns; beyond it, it replays:
    assert not ctl.learning
    # w stays bounded and periodic instead of growing by ~3 per period (a wound-up memory)
    np.testing.assert_allclose(w[-n:], w[-2 * n : -n], atol=1e-12)
    np.testing.assert_allclose(np.abs(w[-10 * n :]).max(), np.abs(w[-20 * n : -10 * n]).max())
    free = RepetitiveController(f, n, u_min=-INF, u_max=INF)
    _, w_free = run_open_loop(free, e)
    assert np.abs(w_free).max() > 5 * np.abs(w).max()  # without limits the memory winds up


def test_inside_the_windup_band_saturation_leaves_the_memory_linear():
    # While the integrator state stays inside the band, the memory output is exactly that of
    # an unlimited controller: saturation only clamps what is sent.
    f, n = sample_filters(), 60
    e = 0.5 * np.cos(2 * np.pi * np.arange(8 * n) / n)
    limited = RepetitiveController(f, n, u_min=0.0, u_max=0.05, windup_band=1e3)
    free = RepetitiveController(f, n, u_min=-INF, u_max=INF)
    u_l, w_l = run_open_loop(limited, e)
    u_f, w_f = run_open_loop(free, e)
    assert np.any(u_f < 0.0) and np.any(u_f > 0.05)  # the free command leaves the limits
    np.testing.assert_allclose(w_l, w_f, rtol=0, atol=1e-12)
    np.testing.assert_allclose(u_l, np.clip(u_f, 0.0, 0.05), rtol=0, atol=1e-12)


def test_reset_gives_the_same_run_twice():
    f, n = sample_filters(), 60
    e = np.random.default_rng(9).normal(size=5 * n)
    ctl = RepetitiveController(f, n)
    first = run_open_loop(ctl, e)
    ctl.reset()
    second = run_open_loop(ctl, e)
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])


@pytest.mark.parametrize("policy", ["clear", "warp"])
def test_set_period_keeps_the_command_continuous(policy):
    f, n = sample_filters(), 60
    e = np.sin(2 * np.pi * np.arange(10 * n) / n)
    ctl = RepetitiveController(f, n, u_min=-INF, u_max=INF)
    u1, _ = run_open_loop(ctl, e)
    ctl.set_period(90, policy=policy)
    assert ctl.period_samples == 90
    u2, w2 = run_open_loop(ctl, np.sin(2 * np.pi * np.arange(10 * 90) / 90))
    step_before = np.abs(np.diff(u1)).max()
    assert abs(u2[0] - u1[-1]) <= 2 * step_before  # no jump in the command
    if policy == "clear":
        assert w2[0] == 0.0
    else:
        assert abs(w2[0]) > 0  # the memory was carried over


def test_set_period_warp_stretches_a_learned_period():
    f = Filters(np.array([1.0]), np.array([1.0]), 0, np.array([1.0]))  # L = Q = 1: s = last period
    n = 50
    ctl = RepetitiveController(f, n, u_min=-INF, u_max=INF)
    run_open_loop(ctl, np.sin(2 * np.pi * np.arange(n) / n))  # one period learned
    ctl.set_period(100, policy="warp")
    ctl.freeze()
    _, w = run_open_loop(ctl, np.zeros(100))
    np.testing.assert_allclose(w, np.sin(2 * np.pi * np.arange(100) / 100), atol=2e-3)


def test_default_gain_is_the_designs():
    f = sample_filters()
    assert RepetitiveController(f, 60).gain == INTEGRAL_GAIN  # no integral_gain attribute
    f.integral_gain = 0.02
    assert RepetitiveController(f, 60).gain == 0.02
    assert RepetitiveController(f, 60, gain=0.01).gain == 0.01


def test_steps_do_not_accumulate_memory():
    import tracemalloc

    ctl = RepetitiveController(sample_filters(), 600)
    for _ in range(2000):
        ctl.step(5.0, 4.0)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for _ in range(20000):
        ctl.step(5.0, 4.0)
    after, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert after - before < 2048 and peak - before < 4096  # buffers preallocated
