"""The rig side of a bench session, recorded: a plant wrapper for ``hil bench serve``.

A standalone virtual rig serves its plant to another process, which records what the loop saw
(``hil run --rig``) but not the ground truth: that never crosses the wire. Wrapped in
:class:`RecordingPlant`, every sample the rig serves (blower command in, measured and true
pressures, flows and volume out) goes to the record sinks as well, one run per rig reset
(``rig-1``, ``rig-2``, ...: a ``hil run`` of both controllers resets the rig twice). Channels
the rig cannot know (target, breath, controller state) are NaN.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from hil.loop import BLOCK_SAMPLES
from hil.records import RecordSink, SampleBlock
from virtual_bench.protocol import Plant, PlantTruth

_NAN = math.nan


class RecordingPlant:
    """A :class:`virtual_bench.protocol.Plant` that hands every sample it serves to ``sinks``.

    Parameters
    ----------
    plant
        The plant the rig serves.
    sinks
        Started record sinks; they get a :class:`hil.records.SampleBlock` every
        :data:`hil.loop.BLOCK_SAMPLES` samples (enqueue only) and at :meth:`flush`.
    """

    def __init__(self, plant: Plant, sinks: Sequence[RecordSink]):
        self.inner = plant
        self.ts = plant.ts
        self.sinks = tuple(sinks)
        self.runs = 0
        self._rows: list[tuple[float, ...]] = []
        self._k = 0

    def reset(self, seed: int | None = None) -> float:
        self.flush()
        self.runs += 1
        self._k = 0
        y = self.inner.reset(seed)
        self._record(_NAN, y)
        return y

    def step(self, command: float) -> float:
        y = self.inner.step(command)
        self._record(command, y)
        return y

    def truth(self) -> PlantTruth:
        return self.inner.truth()

    def _record(self, command: float, y: float) -> None:
        # hil.records.SAMPLE_CHANNELS: t, breath, target, measured, error, command, rc_output,
        # saturated, learning, latency_s, then the ground truth
        nan = _NAN
        self._rows.append(
            (self._k * self.ts, nan, nan, y, nan, command, nan, nan, nan, nan, *self.inner.truth())
        )
        self._k += 1
        if len(self._rows) >= BLOCK_SAMPLES:
            self.flush()

    def flush(self) -> None:
        """Hand the samples not yet handed over to the sinks."""
        if self._rows and self.sinks:
            block = SampleBlock(f"rig-{self.runs}", np.array(self._rows, dtype=float).T)
            for sink in self.sinks:
                sink.write_samples(block)
        self._rows = []
