"""The direct loop: plant and controller in-process, one control step per sample, as fast as the
machine allows; and :class:`RunLog`, the bookkeeping every loop (direct, lockstep, real time)
shares: the sample record, per-breath metrics, events, and hand-off to the record sinks.

Tick k (Ts = 2 ms): the loop holds the measured pressure y[k]; the controller returns the
command u[k] = controller.step(r[k], y[k]); the plant advances, y[k+1] = plant.step(u[k]).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from drivers.errors import ConfigError
from hil.metrics import breath_metrics
from hil.records import CHANNEL_INDEX, SAMPLE_CHANNELS, RecordSink, RunEvent, SampleBlock
from virtual_bench.protocol import Plant

# Samples per block handed to the sinks: 0.5 s at 2 ms, so data reaches a recorder twice a second.
BLOCK_SAMPLES = 250
_N_CHANNELS = len(SAMPLE_CHANNELS)


class Controller(Protocol):
    """What the loop needs of a run-time controller (``rc.IntegralController`` and
    ``rc.RepetitiveController`` satisfy it)."""

    saturated: bool
    rc_output: float
    learning: bool

    def step(self, target: float, measured: float) -> float: ...


@dataclass
class RunResult:
    """Everything one controller's run produced.

    Attributes
    ----------
    controller
        ``"integral"`` or ``"rc"``.
    data
        Samples, shape ``(len(SAMPLE_CHANNELS), n_samples)``, one column per tick of ``ts`` s.
    breaths
        Per-breath metrics (see :func:`hil.metrics.breath_metrics`), one dict per full breath.
    events
        Alarms, faults and safe-state entries, in time order.
    wall_time_s
        Wall-clock duration of the loop, s.
    """

    controller: str
    ts: float
    period_samples: int
    data: np.ndarray
    breaths: list[dict[str, float]] = field(default_factory=list)
    events: list[RunEvent] = field(default_factory=list)
    wall_time_s: float = 0.0

    def channel(self, name: str) -> np.ndarray:
        return self.data[CHANNEL_INDEX[name]]

    def metric(self, name: str) -> np.ndarray:
        """One metric over the breaths, shape ``(n_breaths,)``."""
        return np.array([b[name] for b in self.breaths])

    @property
    def speed_vs_real_time(self) -> float:
        simulated = self.data.shape[1] * self.ts
        return simulated / self.wall_time_s if self.wall_time_s > 0 else math.inf


class TickMonitor(Protocol):
    """A per-tick guard around the controller (see :class:`hil.safety.SafetyMonitor`)."""

    def step(self, target: float, measured: float) -> float: ...


class RunLog:
    """Sample record, per-breath metrics and sink hand-off for one controller's run.

    Parameters
    ----------
    controller
        Controller name recorded with every block, breath and event.
    target_period
        One period of the target profile, mbar, shape ``(N,)``.
    n_samples
        Capacity of the record (the run's length in samples).
    peep, ipap, inspiratory_samples, ts
        Profile facts for the breath metrics (mbar, mbar, samples, s).
    sinks
        Record sinks; each gets a :class:`SampleBlock` every :data:`BLOCK_SAMPLES` samples.
    on_breath
        Optional callback ``(metrics_dict) -> None`` when a breath completes (progress display).
    breath_metrics
        Compute and hand over per-breath metrics (False for runs that are not breaths, e.g.
        an identification experiment).
    reference_shift
        Samples by which the reference given to the controller lags the target (0: the target
        itself). With the pilot line's delay here, the controller perfects the measured pressure
        on the delayed target, so the true airway pressure, which the sensor shows that many
        samples late, follows the target itself. Metrics always compare with the target.
    """

    def __init__(
        self,
        controller: str,
        target_period: np.ndarray,
        n_samples: int,
        *,
        peep: float,
        ipap: float,
        inspiratory_samples: int,
        ts: float,
        sinks: Sequence[RecordSink] = (),
        on_breath: Callable[[dict[str, float]], None] | None = None,
        breath_metrics: bool = True,
        reference_shift: int = 0,
    ):
        self.controller = controller
        self.breath_metrics = breath_metrics
        self.target_period = np.asarray(target_period, dtype=float)
        self.period = self.target_period.size
        if not 0 <= reference_shift < self.period:
            raise ConfigError(
                f"reference shift of {reference_shift} samples",
                where="reference_shift",
                accepted=f"0 to {self.period - 1} samples (less than one breath)",
            )
        self.reference_shift = reference_shift
        # what the controller tracks: the target, delayed by reference_shift samples
        self.reference_period = np.roll(self.target_period, reference_shift)
        self.ts = ts
        self.peep, self.ipap, self.inspiratory_samples = peep, ipap, inspiratory_samples
        self.data = np.full((_N_CHANNELS, n_samples), np.nan)
        self.n = 0
        self._block_start = 0
        self.breaths: list[dict[str, float]] = []
        self.events: list[RunEvent] = []
        self.sinks = tuple(sinks)
        self.on_breath = on_breath

    @classmethod
    def for_profile(
        cls,
        controller: str,
        profile,
        n_samples: int,
        *,
        sinks: Sequence[RecordSink] = (),
        on_breath: Callable[[dict[str, float]], None] | None = None,
        reference_shift: int = 0,
    ) -> RunLog:
        """The bookkeeping of a run of ``profile`` (an :class:`rc.profile.BreathProfile`)."""
        return cls(
            controller,
            profile.samples(),
            n_samples,
            peep=profile.peep,
            ipap=profile.ipap,
            inspiratory_samples=profile.inspiratory_samples,
            ts=profile.ts,
            sinks=sinks,
            on_breath=on_breath,
            reference_shift=reference_shift,
        )

    def record(self, row: tuple[float, ...]) -> None:
        """Store one tick's values, in :data:`SAMPLE_CHANNELS` order."""
        k = self.n
        self.data[:, k] = row
        self.n = k + 1
        if self.n - self._block_start >= BLOCK_SAMPLES:
            self.flush_block()
        if self.breath_metrics and self.n % self.period == 0:
            self._finish_breath(self.n // self.period - 1)

    def flush_block(self) -> None:
        """Hand the samples recorded since the last block to the sinks (a copy: sinks keep it)."""
        if self.n > self._block_start and self.sinks:
            block = SampleBlock(self.controller, self.data[:, self._block_start : self.n].copy())
            for sink in self.sinks:
                sink.write_samples(block)
        self._block_start = self.n

    def event(self, event: RunEvent) -> None:
        self.events.append(event)
        for sink in self.sinks:
            sink.write_event(event)

    def _finish_breath(self, breath: int) -> None:
        s = slice(breath * self.period, (breath + 1) * self.period)
        d, ci = self.data, CHANNEL_INDEX
        metrics = breath_metrics(
            breath,
            d[ci["target"], s],
            d[ci["measured"], s],
            d[ci["p_aw"], s],
            d[ci["volume"], s],
            peep=self.peep,
            ipap=self.ipap,
            inspiratory_samples=self.inspiratory_samples,
            ts=self.ts,
        )
        self.breaths.append(metrics)
        for sink in self.sinks:
            sink.write_breath(self.controller, metrics)
        if self.on_breath is not None:
            self.on_breath(metrics)

    def result(self, wall_time_s: float) -> RunResult:
        self.flush_block()
        return RunResult(
            controller=self.controller,
            ts=self.ts,
            period_samples=self.period,
            data=self.data[:, : self.n],
            breaths=self.breaths,
            events=self.events,
            wall_time_s=wall_time_s,
        )


def run_direct(
    plant: Plant,
    controller: Controller,
    log: RunLog,
    n_samples: int,
    *,
    seed: int | None = 0,
    monitor: TickMonitor | None = None,
) -> RunResult:
    """Run ``controller`` against ``plant`` in-process for ``n_samples`` ticks.

    Parameters
    ----------
    plant
        Any :class:`virtual_bench.protocol.Plant`; reset with ``seed`` first.
    controller
        A run-time controller, freshly constructed or reset.
    log
        The run's bookkeeping (its target period sets the profile, repeated).
    n_samples
        Ticks to run (``n_breaths * N`` for whole breaths).
    seed
        Plant noise seed: the same seed gives the same run, sample for sample.
    monitor
        Optional safety monitor (:class:`hil.safety.SafetyMonitor`) wrapping ``controller``:
        its ``step(target, measured)`` is called instead of ``controller.step`` once per tick and
        returns the command to send (0 in the safe state). It may raise
        :class:`drivers.errors.SafetyFault` to end the run; ``log`` then holds the run so far.
    """
    target = log.target_period.tolist()  # python floats: no numpy scalar math per tick
    reference = log.reference_period.tolist()  # what the controller tracks
    period = len(target)
    y = plant.reset(seed)
    truth = plant.truth()
    step_controller, step_plant, get_truth, record = (
        controller.step if monitor is None else monitor.step,
        plant.step,
        plant.truth,
        log.record,
    )
    ts = plant.ts
    start = time.perf_counter()
    try:
        for k in range(n_samples):
            r = target[k % period]
            u = step_controller(reference[k % period], y)
            record(
                (
                    k * ts,
                    k // period,
                    r,
                    y,
                    r - y,
                    u,
                    controller.rc_output,
                    1.0 if controller.saturated else 0.0,
                    1.0 if controller.learning else 0.0,
                    0.0,
                    *truth,
                )
            )
            y = step_plant(u)
            truth = get_truth()
    except BaseException:
        log.flush_block()  # the sinks get every sample recorded before the fault
        raise
    return log.result(time.perf_counter() - start)
