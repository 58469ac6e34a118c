"""BreathProfile: validation, shape of one breath, periodicity (property tests)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rc import BreathProfile, RCParameterError

TS = 0.002


@st.composite
def profiles(draw):
    peep = draw(st.floats(0.0, 20.0))
    ipap = peep + draw(st.just(0.0) | st.floats(0.01, 40.0))  # flat, or a physical span
    n_i = draw(st.integers(1, 800))
    n_e = draw(st.integers(1, 1200))
    n_r = draw(st.integers(0, n_i - 1))
    n_f = draw(st.integers(0, n_e))
    return BreathProfile(peep, ipap, n_i * TS, n_e * TS, n_r * TS, n_f * TS, TS), (
        n_i,
        n_e,
        n_r,
        n_f,
    )


@settings(max_examples=150, deadline=None)
@given(profiles(), st.integers(0, 5000), st.integers(0, 3000))
def test_profile_is_periodic_bounded_and_has_the_requested_ramps(case, n_samples, start):
    prof, (n_i, n_e, n_r, n_f) = case
    one = prof.samples()
    n = n_i + n_e
    assert prof.period_samples == n and one.shape == (n,)
    # bounds
    assert np.all(one >= prof.peep - 1e-12) and np.all(one <= prof.ipap + 1e-12)
    # ramp lengths: IPAP first reached at sample n_r, PEEP again at n_i + n_f
    span = prof.ipap - prof.peep
    if span > 0:
        assert np.flatnonzero(one >= prof.ipap)[0] == n_r
        assert np.all(one[n_r:n_i] == prof.ipap)
        assert np.all(one[n_i + n_f :] == prof.peep)
        if n_r > 0:
            assert one[0] == prof.peep
            assert np.all(np.diff(one[: n_r + 1]) > 0)  # strictly rising ramp
            np.testing.assert_allclose(np.diff(one[: n_r + 1]), span / n_r, rtol=1e-9, atol=1e-12)
        if n_f > 0:
            assert np.all(np.diff(one[n_i : n_i + n_f + 1]) < 0)
    # periodic repetition with an offset: sample i is sample (start + i) mod N of the breath
    tgt = prof.target(n_samples, start_sample=start)
    assert tgt.shape == (n_samples,)
    if n_samples > n:
        np.testing.assert_array_equal(tgt[n:], tgt[:-n])
    if n_samples:
        np.testing.assert_array_equal(
            tgt[: min(n_samples, 5)], one[(start + np.arange(min(n_samples, 5))) % n]
        )


def test_paper_pediatric_profile_by_hand():
    # 20 /min, Ti 1 s: N = 1500; rise 50 ms = 25 samples, fall defaults to the rise time
    prof = BreathProfile.from_rate(20, 1.0, peep=5, ipap=35)
    assert prof.period_samples == 1500 and prof.fall_time_s == 0.05
    one = prof.samples()
    assert one[0] == 5 and one[1] == pytest.approx(5 + 30 / 25) and one[25] == 35 and one[499] == 35
    assert one[500] == 35 and one[501] == pytest.approx(35 - 30 / 25) and one[525] == 5
    assert one[-1] == 5


def test_zero_rise_time_is_a_step():
    one = BreathProfile(5, 20, 0.1, 0.1, rise_time_s=0.0).samples()
    assert one[0] == 20 and one[49] == 20 and one[50] == 5


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"peep": 10, "ipap": 5}, "ipap"),
        ({"peep": -1}, "peep"),
        ({"inspiratory_time_s": 0.0}, "inspiratory_time_s"),
        ({"expiratory_time_s": -1.0}, "expiratory_time_s"),
        ({"rise_time_s": 1.5}, "rise_time_s"),
        ({"rise_time_s": 1.0}, "rise_time_s"),
        ({"fall_time_s": 2.5}, "fall_time_s"),
        ({"ipap": float("nan")}, "ipap"),
        ({"ts": 0}, "ts"),
    ],
)
def test_impossible_profiles_name_the_field(kwargs, field):
    args = {"peep": 5, "ipap": 20, "inspiratory_time_s": 1.0, "expiratory_time_s": 2.0} | kwargs
    with pytest.raises(RCParameterError) as info:
        BreathProfile(**args)
    assert info.value.field == field
    assert field in str(info.value) and "accepted" in str(info.value)


def test_from_rate_refuses_ti_not_shorter_than_the_period():
    with pytest.raises(RCParameterError) as info:
        BreathProfile.from_rate(30, 2.0, peep=5, ipap=20)
    assert info.value.field == "inspiratory_time_s" and "2 s" in info.value.accepted
