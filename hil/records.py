"""What a run hands to its recorders (MCAP, Rerun), and the seam they implement.

The control thread never writes to disk or to a viewer. It fills a preallocated
:class:`SampleBlock` (a few hundred samples) and hands the full block to every sink, whose
``write_*`` methods only enqueue; a sink's own thread does the encoding and I/O. Units: time s,
pressure mbar, flow L/s, volume L.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

# One row per control tick. Ground-truth channels are NaN on hardware.
SAMPLE_CHANNELS: tuple[str, ...] = (
    "t",  # s since the start of the run (k * Ts)
    "breath",  # breath index, 0-based
    "target",  # target airway pressure, mbar
    "measured",  # measured (pilot-line) airway pressure, mbar
    "error",  # target - measured, mbar
    "command",  # blower command sent, after saturation, mbar
    "rc_output",  # repetitive-controller memory output added to the error, mbar (0 for integral)
    "saturated",  # 1.0 while the blower command is saturated
    "learning",  # 1.0 while the RC memory is learning, 0.0 while frozen or absent
    "latency_s",  # tick latency past its deadline, s (0 in lockstep / direct runs)
    "p_aw",  # true airway pressure at the patient, mbar
    "p_lung",  # lung pressure, mbar
    "q_patient",  # patient flow, L/s
    "volume",  # lung volume above rest, L
    "q_leak",  # leak flow, L/s
    "p_out",  # blower outlet pressure, mbar
    "p_mus",  # patient's inspiratory muscle pressure, mbar (0 sedated)
    "effort_onset",  # 1.0 at the sample a patient effort starts, else 0.0
)
CHANNEL_INDEX = {name: i for i, name in enumerate(SAMPLE_CHANNELS)}


@dataclass
class SampleBlock:
    """A block of consecutive samples, ``data[channel_index, i]`` for sample i.

    Attributes
    ----------
    controller
        Which controller produced the block (``"rc"`` or ``"integral"``): a run may hold both.
    data
        Array of shape ``(len(SAMPLE_CHANNELS), n)``, float64.
    """

    controller: str
    data: np.ndarray

    def channel(self, name: str) -> np.ndarray:
        return self.data[CHANNEL_INDEX[name]]


@dataclass(frozen=True)
class RunEvent:
    """Something that happened once: an alarm, a fault, a safe-state entry, a learning freeze.

    Attributes
    ----------
    t
        Run time, s.
    kind
        Short machine-readable name, e.g. ``"high_pressure"``, ``"safe_state"``, ``"freeze"``.
    severity
        ``"info"``, ``"warning"`` or ``"fault"``.
    message
        What a person needs to know, in words.
    detail
        Extra values (thresholds, measured values), JSON-serialisable.
    """

    t: float
    kind: str
    severity: str
    message: str
    controller: str = ""
    detail: dict[str, Any] = field(default_factory=dict)


class RecordSink(Protocol):
    """Receives everything a run produces. Every method must return quickly (enqueue only)."""

    def start(self, metadata: dict[str, Any], attachments: dict[str, bytes]) -> None:
        """Called once before the first sample: run configuration, design, versions (metadata)
        and whole files (design JSON, config TOML) as attachments."""

    def write_samples(self, block: SampleBlock) -> None: ...

    def write_breath(self, controller: str, metrics: dict[str, float]) -> None:
        """Per-breath metrics when a breath ends (see :mod:`hil.metrics`)."""

    def write_event(self, event: RunEvent) -> None: ...

    def close(self) -> None:
        """Drain the queue, write the summary/footer, and release the file or viewer."""


def json_safe(value: Any) -> Any:
    """``value`` as strict JSON can hold it: non-finite floats as None, numpy scalars and arrays
    as Python values, complex numbers as [re, im]; what is left as its ``str``."""
    if isinstance(value, float | np.floating):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.integer | np.bool_):
        return value.item()
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, complex | np.complexfloating):
        return [json_safe(value.real), json_safe(value.imag)]
    if value is None or isinstance(value, bool | int | str):
        return value
    return str(value)
