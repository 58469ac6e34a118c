"""The ramp flow-trigger detector (:class:`hil.ventilation.RampDetector` in
:class:`hil.ventilation.BreathCycler`): its statistic computed two ways, its noise gain, the
delay on a constructed effort, and no trigger on noise alone over long quiet expirations.

The constructed expiration is a passive RC lung at constant pressure (q = -(V - V_rest)/(R C),
the model the breath logic fits) with the lung's (a, c) given, white noise of the flow
estimate's size (1.1 L/min per sample, the pediatric patient's, ``hil.flow_estimate``) and an
ASL 5000-style effort (raised-cosine rise) whose flow is Pmus / (R + R_hose).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.errors import ConfigError
from hil.session import profile_for
from hil.ventilation import (
    BACKUP,
    CYCLE,
    NOISE_PRIOR,
    TRIGGER,
    BreathCycler,
    RampDetector,
    VentilationMode,
)
from virtual_bench.scenarios import get_scenario

TS = 0.002
SIGMA = 1.1 / 60.0  # white noise of the flow estimate, L/s per sample
R, RC, R_HOSE = 50.0, 0.5, 1.0  # the pediatric patient, mbar s/L and s


def test_ramp_statistic_recursive_equals_direct():
    w, b = 40, 100
    detector = RampDetector(w, b)
    rng = np.random.default_rng(1)
    n = 3000
    x = rng.normal(size=n) + 3.0 + np.where(np.arange(n) > 2000, 0.01 * (np.arange(n) - 2000), 0)
    online = np.array([detector.push(float(v)) for v in x])
    r = np.arange(w, 0, -1) / w
    direct = np.full(n, np.nan)
    for k in range(w + b - 1, n):
        base = x[k - w - b + 1 : k - w + 1].mean()
        direct[k] = np.dot(r, x[k - w + 1 : k + 1][::-1] - base) / np.dot(r, r)
    assert np.all(np.isnan(online[: w + b - 1]))
    np.testing.assert_allclose(online[w + b - 1 :], direct[w + b - 1 :], rtol=0, atol=1e-9)
    # a constant offset is no effort; a ramp of slope s per sample reads s * (w - 1) ... here
    # the statistic at the end sees the ramp's level above the baseline's mean
    assert abs(np.nanmean(online[200:2000])) < 0.05


def test_ramp_noise_gain_matches_white_noise():
    detector = RampDetector(40, 100)
    rng = np.random.default_rng(2)
    out = np.array([detector.push(float(v)) for v in rng.normal(size=60000)])
    sd = float(np.nanstd(out))
    assert sd == pytest.approx(detector.gain, rel=0.05)  # 0.307 at w = 40, b = 100


def test_ramp_detector_refuses_bad_lengths():
    with pytest.raises(ConfigError, match="RampDetector"):
        RampDetector(1, 10)
    with pytest.raises(ConfigError, match="--trigger-detector"):
        VentilationMode(mode="pc-ac", trigger_detector="cusum")
    with pytest.raises(ConfigError, match="--trigger-sigmas"):
        VentilationMode(mode="pc-ac", trigger_sigmas=0.5)


def _cycler(
    detector: str = "ramp", seed: int = 0, **kw
) -> tuple[BreathCycler, np.random.Generator]:
    scenario = get_scenario("pediatric")
    mode = VentilationMode(mode="pc-ac", trigger_detector=detector, backup_rate_per_min=1, **kw)
    cycler = BreathCycler(mode, scenario, profile_for(scenario))
    rng = np.random.default_rng(seed)
    # the start-up at PEEP: no leak, white noise only (its first differences give the floor)
    for _ in range(1000):
        cycler.observe_startup(5.0, float(rng.normal(0.0, SIGMA)))
    cycler.end_startup()
    cycler.leak.k = 0.0
    cycler.lung = (-1.0 / RC, 1.0 / R)
    cycler.noise_breaths = 20  # past the first breaths' raised threshold
    return cycler, rng


def _breath(cycler, rng, onset_s: float | None, amplitude: float, expiration_s: float):
    """One breath: inspiration (no flow), then a passive expiration from -0.6 L/s with noise
    and, ``onset_s`` after the cycle, an effort of ``amplitude`` mbar (rise 0.35 s). Returns
    (the samples after the cycle at which a trigger came or None, the onset's sample)."""
    cycler.start_breath(BACKUP)
    event = None
    while event != CYCLE:
        event = cycler.update(5.0, 0.0)
    onset = None if onset_s is None else round(onset_s / TS)
    for j in range(1, round(expiration_s / TS)):
        q = -0.6 * math.exp(-j * TS / RC)
        if onset is not None and j >= onset:
            t = min((j - onset) * TS, 0.35)
            q += amplitude * 0.5 * (1.0 - math.cos(math.pi * t / 0.35)) / (R + R_HOSE)
        if cycler.update(5.0, q + float(rng.normal(0.0, SIGMA))) == TRIGGER:
            return j, onset
    return None, onset


def test_ramp_trigger_delay_on_a_constructed_effort():
    """5 and 10 mbar efforts 1.2 s after the cycle, 20 seeds: the ramp detector's median delay
    from the onset is at most 135 ms (5 mbar; measured 130) and 105 ms (10 mbar; 96), at least
    15 and 8 ms before the level rule at its former default of 2 L/min (measured 152 and 110).
    The bench's estimate adds its 12 ms lag to both. The bound of any detector at this noise
    (a matched filter that knows the onset, at 5 sigma) is 120 and 90 ms: the ramp is within
    10 ms of it."""
    from hil.benchmarks.spontaneous import onset_delay_bound

    for amplitude, bound, gain in ((5.0, 0.135, 0.015), (10.0, 0.105, 0.008)):
        floor = onset_delay_bound(amplitude, 0.35, R + R_HOSE, SIGMA, TS)
        assert floor == pytest.approx(0.120 if amplitude == 5.0 else 0.090, abs=0.002)
        ramp, level = [], []
        for seed in range(20):
            for detector, out in (("ramp", ramp), ("level", level)):
                kw = {"flow_trigger_lpm": 2.0} if detector == "level" else {}
                cycler, rng = _cycler(detector, seed, **kw)
                at, onset = _breath(cycler, rng, 1.2, amplitude, 2.5)
                assert at is not None and at > onset, (detector, amplitude, seed, at, onset)
                out.append((at - onset) * TS)
        assert floor <= np.median(ramp) <= bound, (amplitude, floor, np.median(ramp))
        assert np.median(ramp) <= np.median(level) - gain, (amplitude, ramp, level)


def test_ramp_no_trigger_on_noise_alone_over_long_expirations():
    """Ten quiet expirations of 58 s each (about 10 minutes, 290 000 samples) with the
    estimate's white noise and no effort: no trigger."""
    for seed in range(10):
        cycler, rng = _cycler("ramp", seed)
        at, _ = _breath(cycler, rng, None, 0.0, 58.0)
        assert at is None, (seed, at)


def test_ramp_no_trigger_in_the_first_breaths_on_noise():
    """The first breaths (before any quiet expiration was measured) use the raised floor: a
    quiet expiration of 20 s triggers nothing either."""
    cycler, rng = _cycler("ramp", 3)
    cycler.noise_breaths = 0
    # NOISE_PRIOR times the floor (it was 4 when the first breaths' lung fits were poor)
    assert cycler.ramp_threshold() > 0.875 * NOISE_PRIOR * cycler.sigmas * cycler.noise_floor()
    at, _ = _breath(cycler, rng, None, 0.0, 20.0)
    assert at is None
