"""The direct loop and its bookkeeping, on a first-order plant with a known closed-loop response."""

import numpy as np
import pytest

from hil.loop import BLOCK_SAMPLES, RunLog, run_direct
from hil.records import CHANNEL_INDEX, SAMPLE_CHANNELS
from virtual_bench.protocol import PlantTruth


class FirstOrderPlant:
    """y[k+1] = a*y[k] + (1-a)*u[k]: unit DC gain, no noise."""

    ts = 0.002

    def __init__(self, a=0.9):
        self.a = a

    def reset(self, seed=None):
        self.y = 0.0
        return self.y

    def step(self, u):
        self.y = self.a * self.y + (1 - self.a) * u
        return self.y

    def truth(self):
        nan = float("nan")
        return PlantTruth(self.y, nan, nan, 0.0, nan, nan)


class Integral:
    saturated = False
    rc_output = 0.0
    learning = False

    def __init__(self, gain=0.01257):
        self.gain, self.u, self.e = gain, 0.0, 0.0

    def step(self, r, y):
        self.u += self.gain * self.e
        self.e = r - y
        return self.u


class Sink:
    def __init__(self):
        self.blocks, self.breaths, self.events = [], [], []

    def write_samples(self, block):
        self.blocks.append(block)

    def write_breath(self, controller, metrics):
        self.breaths.append((controller, metrics))

    def write_event(self, event):
        self.events.append(event)


def _run(n_breaths=4, period=600):
    target = np.where(np.arange(period) < 200, 15.0, 5.0)
    sink = Sink()
    log = RunLog(
        "integral",
        target,
        n_breaths * period,
        peep=5.0,
        ipap=15.0,
        inspiratory_samples=200,
        ts=0.002,
        sinks=[sink],
    )
    result = run_direct(FirstOrderPlant(), Integral(), log, n_breaths * period)
    return result, sink, target


def test_loop_matches_the_difference_equations_computed_by_scipy():
    from scipy import signal

    result, _, target = _run()
    r = np.tile(target, 4)
    # closed loop r -> y of P(z) = 0.1/(z - 0.9) with C(z) = g/(z - 1)
    g = 0.01257
    num = np.polymul([0.1], [g])
    den = np.polyadd(np.polymul([1, -0.9], [1, -1]), num)
    _, y = signal.dlsim((num, den, 0.002), r)
    np.testing.assert_allclose(result.channel("measured"), y[:, 0], atol=1e-9)


def test_every_sample_reaches_the_sinks_in_blocks_and_every_breath_is_reported():
    result, sink, _ = _run()
    assert sum(b.data.shape[1] for b in sink.blocks) == result.data.shape[1] == 2400
    assert all(b.data.shape == (len(SAMPLE_CHANNELS), BLOCK_SAMPLES) for b in sink.blocks[:-1])
    np.testing.assert_array_equal(np.hstack([b.data for b in sink.blocks]), result.data)
    assert [m["breath"] for _, m in sink.breaths] == [1, 2, 3, 4]  # counted from 1, as the table
    assert result.metric("e2_sensor")[-1] < result.metric("e2_sensor")[0]
    t = result.data[CHANNEL_INDEX["t"]]
    assert t[1] - t[0] == pytest.approx(0.002)
