"""The RC in closed loop on linear plants: simulation against the frequency-domain prediction,
the stability check against divergence, auto cut-off, rate change and saturation."""

import numpy as np
import pytest

from rc import (
    BreathProfile,
    IntegralController,
    QFilter,
    RepetitiveController,
    auto_cutoff,
    design_q,
    design_rc,
    stability_margin,
    with_filters,
)
from rc.linear import (
    LinearPlant,
    complementary_sensitivity,
    exact_frf,
    frequency_response,
    rc_error_prediction,
)

TS = 0.002
FREQ = np.arange(0.5, 250.0, 0.5)  # the grid a 2 s multisine gives
INF = float("inf")


def plant(tau_lung, tau_blower, gain, delay=12):
    """Blower lag and lung lag in series, `delay` samples command -> measurement."""
    p1, p2 = np.exp(-TS / tau_lung), np.exp(-TS / tau_blower)
    b = np.concatenate([np.zeros(delay), [gain * (1 - p1) * (1 - p2)]])
    return b, np.convolve([1, -p1], [1, -p2])


PLANTS = {
    "adult-like": plant(0.02, 0.005, 0.8),
    "pediatric-like": plant(0.04, 0.006, 0.6),
    "baby-like": plant(0.015, 0.004, 0.9),
    "long-hose": plant(0.03, 0.005, 0.7, delay=13),  # one sample more of propagation delay
}


def frfs():
    return [
        exact_frf(*complementary_sensitivity(*bp), FREQ, TS, name) for name, bp in PLANTS.items()
    ]


@pytest.fixture(scope="module")
def design():
    return design_rc(frfs())


def simulate(controller, b, a, target):
    lin = LinearPlant(b, a)
    y_k = lin.reset()
    err = np.empty(target.size)
    u = np.empty(target.size)
    for k, r_k in enumerate(target):
        err[k] = r_k - y_k
        u[k] = controller.step(r_k, y_k)
        y_k = lin.step(u[k])
    return err, u


def breath_norms(err, n):
    return np.sqrt((err[: err.size // n * n].reshape(-1, n) ** 2).sum(axis=1))


def test_design_is_stable_on_every_frf(design):
    assert design.stable and design.meets_margin
    assert design.delay == 12 and design.relative_degree == 1 and design.preview >= 13
    assert design.fit_errors["0-5 Hz"] < 0.01 and design.fit_errors["15-30 Hz"] < 0.05


@pytest.mark.parametrize("name", list(PLANTS))
def test_steady_state_error_equals_the_frequency_domain_prediction(design, name):
    b, a = PLANTS[name]
    prof = BreathProfile(5.0, 20.0, 0.2, 0.3, rise_time_s=0.02)  # N = 250
    n = prof.period_samples
    periods = 80
    err, _ = simulate(
        RepetitiveController(design, n, u_min=-INF, u_max=INF), b, a, prof.target(periods * n)
    )
    # last period in steady state: DFT of the error against S_R S R at the harmonics
    e_k = np.fft.rfft(err[-n:])
    r_k = np.fft.rfft(prof.samples())
    harm = np.arange(1, n // 2) / (n * TS)
    num, den = complementary_sensitivity(b, a)
    t = frequency_response(num, den, harm, TS)
    predicted = rc_error_prediction(t, 1 - t, design.learning_filter, design.q_filter, harm, n)
    predicted = predicted * r_k[1 : n // 2]
    scale = np.abs(r_k).max()
    np.testing.assert_allclose(e_k[1 : n // 2], predicted, rtol=0, atol=1e-6 * scale)
    assert abs(e_k[0]) < 1e-6 * scale  # integral action: no DC error
    # and the error is far below the integral controller's
    err_i, _ = simulate(IntegralController(u_min=-INF, u_max=INF), b, a, prof.target(10 * n))
    assert breath_norms(err, n)[-1] < 0.1 * breath_norms(err_i, n)[-1]


def test_q_equal_one_violates_the_condition_and_the_run_diverges(design):
    no_q = with_filters(design, design.learning_filter, QFilter.identity(TS))
    assert not no_q.stable
    worst = no_q.worst
    assert worst.max_value > 1.0 and worst.at_hz > 23.0  # high-frequency model error
    b, a = PLANTS[worst.label]
    prof = BreathProfile(5.0, 20.0, 0.2, 0.3, rise_time_s=0.02)
    n = prof.period_samples
    err_q1, _ = simulate(
        RepetitiveController(no_q, n, u_min=-INF, u_max=INF), b, a, prof.target(60 * n)
    )
    err_q, _ = simulate(
        RepetitiveController(design, n, u_min=-INF, u_max=INF), b, a, prof.target(60 * n)
    )
    norms_q1, norms_q = breath_norms(err_q1, n), breath_norms(err_q, n)
    assert norms_q1[-1] > 100 * norms_q1[5]  # grows without bound
    assert norms_q[-1] < 0.1 * norms_q[0] and norms_q[-1] <= norms_q[-10] * 1.001  # converged


def test_auto_cutoff_is_the_highest_that_keeps_the_margin(design):
    learning = design.learning_filter
    cutoff = auto_cutoff(frfs(), learning, order=50, margin=0.9)
    worst = max(m.max_value for m in stability_margin(frfs(), learning, design_q(50, cutoff, TS)))
    above = max(
        m.max_value for m in stability_margin(frfs(), learning, design_q(50, cutoff + 0.05, TS))
    )
    assert worst < 0.9 <= above
    tight = auto_cutoff(frfs(), learning, order=50, margin=0.5)
    assert tight < cutoff


def test_rate_change_keeps_the_closed_loop_bounded_and_relearns(design):
    b, a = PLANTS["pediatric-like"]
    fast = BreathProfile.from_rate(30, 0.6, peep=5, ipap=25)  # N = 1000
    slow = BreathProfile.from_rate(20, 1.0, peep=5, ipap=25)  # N = 1500
    for policy in ("clear", "warp"):
        reference = RepetitiveController(design, fast.period_samples)
        err1, _ = simulate(reference, b, a, fast.target(10 * fast.period_samples))
        # the same plant and controller carry on at the new rate, from a breath boundary
        lin = LinearPlant(b, a)
        ctl2 = RepetitiveController(design, fast.period_samples)
        y_k = lin.reset()
        target = np.concatenate([fast.target(10 * 1000), slow.target(10 * 1500)])
        err = np.empty(target.size)
        u = np.empty(target.size)
        for k, r_k in enumerate(target):
            if k == 10 * 1000:
                ctl2.set_period(slow.period_samples, policy=policy)
            err[k] = r_k - y_k
            u[k] = ctl2.step(r_k, y_k)
            y_k = lin.step(u[k])
        np.testing.assert_allclose(err[:10000], err1)  # same run before the change
        after = breath_norms(err[10000:], 1500)
        integral, _ = simulate(IntegralController(), b, a, slow.target(3 * 1500))
        # bounded: no breath after the change worse than the integral controller's breath
        assert after.max() <= 1.05 * breath_norms(integral, 1500)[-1], policy
        assert after[-1] < 0.2 * after[0] or after[-1] < 0.1 * breath_norms(integral, 1500)[-1]
        assert np.all(np.isfinite(u)) and u.max() <= 60.0


def test_saturation_does_not_wind_up_the_memory(design):
    # a fall the blower cannot follow (commands below 0 saturate): the memory learns through the
    # saturation while the integrator state is inside the windup band, and replays once it leaves
    # it: it must end bounded and periodic
    b, a = plant(0.2, 0.005, 0.8)  # slow lung: cannot exhale fast enough
    prof = BreathProfile(0.0, 20.0, 0.5, 0.5, rise_time_s=0.0, fall_time_s=0.0)
    n, n_breaths = prof.period_samples, 200
    ctl = RepetitiveController(design, n)
    lin = LinearPlant(b, a)
    y_k = lin.reset()
    err = np.empty(n_breaths * n)
    w = np.empty(n_breaths * n)
    sat = np.empty(n_breaths * n, bool)
    for k, r_k in enumerate(prof.target(n_breaths * n)):
        err[k] = r_k - y_k
        u_k = ctl.step(r_k, y_k)
        w[k], sat[k] = ctl.rc_output, ctl.saturated
        y_k = lin.step(u_k)
    assert sat[-n:].any()
    peak = np.abs(w.reshape(n_breaths, n)).max(axis=1)
    # bounded: the memory settles to a periodic state instead of growing breath after breath
    assert peak[-1] <= 1.001 * peak[150]
    np.testing.assert_allclose(w[-n:], w[-2 * n : -n], rtol=1e-3, atol=1e-3 * peak[-1])
    err_i, _ = simulate(IntegralController(), b, a, prof.target(20 * n))
    assert breath_norms(err, n)[-1] < breath_norms(err_i, n)[-1]  # still better than integral
