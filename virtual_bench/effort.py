"""Patient effort: the ASL 5000-style parametric muscle pressure Pmus(t) of a breathing patient.

The plant (:class:`virtual_bench.plant.SimulatedPlant`) asks an :class:`EffortGenerator` for
Pmus one block of samples at a time and adds it to the lung's equation of motion
``P_aw + P_mus = R Q + V/C``. What the efforts are is scenario data
(:class:`virtual_bench.scenarios.Effort`, the ``[effort]`` table, ``--set effort.KEY=VALUE``).

Definition (Ts the sample time, s)
----------------------------------
Slots
    Slot j has the time ``T_0 = first_onset_s``, ``T_{j+1} = T_j + I_j``; the intervals ``I_j``
    are independent, lognormal (``I = m exp(s z - s^2/2)``, ``s^2 = ln(1 + cv^2)``, z standard
    normal) or gamma (shape ``1/cv^2``, scale ``m cv^2``), of mean ``m = 60 / rate_per_min`` and
    coefficient of variation ``cv = rate_cv`` (cv = 0: every interval is m).
Efforts
    Slot j is missed with probability ``p_missed`` (no effort; its time is kept, see
    :meth:`EffortGenerator.missed`); a slot in the apnoea window ``[apnoea_start_s,
    apnoea_end_s)`` has no effort either (not counted as missed). Otherwise an effort starts at
    the sample ``n_j = round(T_j / Ts)`` with peak ``a_j = amplitude_mbar exp(s_a z - s_a^2/2)``
    (``s_a^2 = ln(1 + amplitude_cv^2)``: mean ``amplitude_mbar``, CV ``amplitude_cv``), and with
    probability ``p_double`` a second ("double") effort of its own peak (same law) starts at
    ``n_j + round(double_delay_s / Ts)``.
Pmus
    ``Pmus[k] = max_i a_i shape((k - n_i) Ts)`` over the efforts i (0 where none is active),
    :func:`effort_shape` the normalised profile (rise, hold at 1, release, 0 after). Every rise
    shape starts at 0, so ``Pmus[n_i]`` is the last sample before the effort pulls, and the
    truth's ``effort_onset`` is 1.0 at ``n_i``.

Random stream (documented seam)
-------------------------------
Efforts draw from ``numpy.random.default_rng(numpy.random.SeedSequence([seed, EFFORT_STREAM]))``
where ``seed`` is the plant's noise seed; the sensor noise keeps ``default_rng(seed)``. The two
streams are independent, so turning effort on changes no noise sample. Every slot draws the same
five uniforms in the same order (interval, missed?, peak, double?, double's peak), each turned
into its law by the inverse CDF (``scipy.special.ndtri``, ``gammaincinv``), whatever the
parameters: changing ``p_missed`` or ``p_double`` keeps the other slots' times and peaks
(common random numbers between scenarios).

Ground truth for metrics
------------------------
:meth:`EffortGenerator.efforts` (and ``SimulatedPlant.efforts()``) lists every effort started so
far as :class:`EffortEvent` (onset sample, onset time, peak, double or not);
:meth:`EffortGenerator.missed` the slots without an effort. A recording holds the truth channels
``p_mus`` and ``effort_onset``; :func:`efforts_from_truth` recovers the same list from them (for a
run through a rig, or read back from MCAP).
"""

from __future__ import annotations

import bisect
import itertools
import math
from typing import NamedTuple

import numpy as np
from scipy import special

from virtual_bench.scenarios import Effort

# The effort stream's key beside the plant seed: ASCII "EFRT".
EFFORT_STREAM = 0x45465254
# The exponential segments span this many time constants (then are normalised to end exactly).
EXP_TIME_CONSTANTS = 3.0


class EffortEvent(NamedTuple):
    """One patient effort.

    Attributes
    ----------
    onset_sample
        Sample index n (since the plant's reset) at which the effort starts (Pmus[n] = 0,
        Pmus rises after it). In a direct or lockstep run this is the row of the run's samples
        (row 0 is the reset), start-up included.
    onset_s
        ``n * Ts``, s.
    amplitude_mbar
        Peak muscle pressure of this effort, mbar.
    double
        True for the second effort of a double (stacked) effort.
    """

    onset_sample: int
    onset_s: float
    amplitude_mbar: float
    double: bool


def _segment(x: np.ndarray, shape: str) -> np.ndarray:
    """Rise from 0 to 1 over x in [0, 1] in the given shape."""
    if shape == "half-sine":
        return 0.5 * (1.0 - np.cos(np.pi * x))
    if shape == "exponential":
        k = EXP_TIME_CONSTANTS
        return -np.expm1(-k * x) / -math.expm1(-k)
    if shape == "linear":
        return x
    raise ValueError(f"unknown effort shape {shape!r}")


def effort_shape(
    t: np.ndarray | float,
    rise_s: float,
    hold_s: float,
    release_s: float,
    rise_shape: str = "half-sine",
    release_shape: str = "exponential",
) -> np.ndarray:
    """Normalised muscle-pressure profile of one effort (peak 1) at times since its onset.

    Parameters
    ----------
    t
        Time since the effort's onset, s (any shape; negative times give 0).
    rise_s, hold_s, release_s
        Segment durations, s (rise and release > 0).
    rise_shape, release_shape
        ``"half-sine"``: ``(1 - cos(pi x))/2`` up and ``(1 + cos(pi x))/2`` down;
        ``"exponential"``: ``(1 - exp(-3x)) / (1 - exp(-3))`` up and
        ``(exp(-3x) - exp(-3)) / (1 - exp(-3))`` down; ``"linear"``: ``x`` and ``1 - x``; with
        x the fraction of the segment elapsed.

    Returns
    -------
    numpy.ndarray
        Values in [0, 1], same shape as ``t``.
    """
    t = np.asarray(t, dtype=float)
    out = np.zeros_like(t)
    rising = (t >= 0.0) & (t < rise_s)
    out[rising] = _segment(t[rising] / rise_s, rise_shape)
    release_start = rise_s + hold_s
    out[(t >= rise_s) & (t < release_start)] = 1.0
    falling = (t >= release_start) & (t < release_start + release_s)
    out[falling] = 1.0 - _segment((t[falling] - release_start) / release_s, release_shape)
    return out


class EffortGenerator:
    """Pmus and effort onsets of a scenario's :class:`~virtual_bench.scenarios.Effort`, sample
    by sample in blocks (see the module docstring for the definition).

    Parameters
    ----------
    effort
        The effort parameters.
    ts
        Sample time, s.

    Notes
    -----
    :meth:`block` must be called for consecutive blocks from the reset on; the efforts of a
    slot are drawn when the block that holds the slot's onset is computed.
    """

    def __init__(self, effort: Effort, ts: float) -> None:
        self.effort = effort
        self.ts = float(ts)
        self._mean = 60.0 / effort.rate_per_min
        cv = effort.rate_cv
        self._s_int = math.sqrt(math.log1p(cv * cv))
        self._gamma_shape = 1.0 / (cv * cv) if cv > 0.0 else math.inf
        acv = effort.amplitude_cv
        self._s_amp = math.sqrt(math.log1p(acv * acv))
        self._length = math.ceil(effort.duration_s / self.ts) + 1  # samples an effort spans
        self._double_delay = round(effort.double_delay_s / self.ts)
        self.reset(0)

    def reset(self, seed: int) -> None:
        """Restart from sample 0 with the effort stream of plant seed ``seed``."""
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), EFFORT_STREAM]))
        self._next_slot_s = self.effort.first_onset_s
        self._k0 = 0
        self._events: list[EffortEvent] = []  # in onset order
        self._onsets: list[int] = []  # their onset samples, for bisect
        self._missed: list[int] = []
        self._pending: list[EffortEvent] = []  # drawn, not yet over

    # -- drawing -------------------------------------------------------------------------------
    def _peak(self, u: float) -> float:
        s = self._s_amp
        if s == 0.0:
            return self.effort.amplitude_mbar
        z = float(special.ndtri(u))
        return self.effort.amplitude_mbar * math.exp(s * z - 0.5 * s * s)

    def _draw_slot(self) -> None:
        e = self.effort
        # Always five uniforms per slot, in this order (see the module docstring), each turned
        # into its law by the inverse CDF, so every parameter set reads the same stream.
        u_interval, u_missed, u_peak, u_double, u_double_peak = self._rng.random(5).tolist()
        if e.rate_cv == 0.0:
            interval = self._mean
        elif e.interval_distribution == "gamma":
            k = self._gamma_shape
            interval = float(special.gammaincinv(k, u_interval)) * self._mean / k
        else:
            s = self._s_int
            interval = self._mean * math.exp(s * float(special.ndtri(u_interval)) - 0.5 * s * s)
        n = round(self._next_slot_s / self.ts)
        t = self._next_slot_s
        self._next_slot_s += interval
        if e.apnoea_start_s is not None and e.apnoea_start_s <= t:
            if e.apnoea_end_s is None or t < e.apnoea_end_s:
                return  # apnoea: no effort, and not a missed one either
        if u_missed < e.p_missed:
            self._missed.append(n)
            return
        first = EffortEvent(n, n * self.ts, self._peak(u_peak), False)
        self._add(first)
        if u_double < e.p_double:
            m = n + self._double_delay
            second = EffortEvent(m, m * self.ts, self._peak(u_double_peak), True)
            self._add(second)

    def _add(self, event: EffortEvent) -> None:
        # a double may start after the next slot's effort: keep the list in onset order
        i = bisect.bisect_right(self._onsets, event.onset_sample)
        self._onsets.insert(i, event.onset_sample)
        self._events.insert(i, event)
        self._pending.append(event)

    # -- the samples -----------------------------------------------------------------------------
    def block(self, n: int) -> tuple[list[float], list[float]]:
        """Pmus (mbar) and the onset indicator (1.0 at an effort's onset sample, else 0.0) of the
        next ``n`` samples, as Python float lists."""
        k0 = self._k0
        k1 = k0 + n
        while round(self._next_slot_s / self.ts) < k1:
            self._draw_slot()
        e = self.effort
        pmus = np.zeros(n)
        onset = np.zeros(n)
        keep = []
        for ev in self._pending:
            start = ev.onset_sample
            if start >= k1:
                keep.append(ev)
                continue
            if start >= k0:
                onset[start - k0] = 1.0
            lo, hi = max(start, k0), min(start + self._length, k1)
            if lo < hi:
                t = (np.arange(lo, hi) - start) * self.ts
                p = ev.amplitude_mbar * effort_shape(
                    t, e.rise_s, e.hold_s, e.release_s, e.rise_shape, e.release_shape
                )
                np.maximum(pmus[lo - k0 : hi - k0], p, out=pmus[lo - k0 : hi - k0])
            if start + self._length > k1:
                keep.append(ev)
        self._pending = keep
        self._k0 = k1
        return pmus.tolist(), onset.tolist()

    def efforts(self, upto_sample: int | None = None) -> list[EffortEvent]:
        """The efforts drawn so far in onset order, those starting at or before ``upto_sample``
        (all drawn, which may run a block ahead, when None)."""
        if upto_sample is None:
            return list(self._events)
        return self._events[: bisect.bisect_right(self._onsets, upto_sample)]

    def missed(self, upto_sample: int | None = None) -> list[int]:
        """Samples of the slots that had no effort (missed breaths), in order."""
        return [n for n in self._missed if upto_sample is None or n <= upto_sample]


def efforts_from_truth(p_mus: np.ndarray, effort_onset: np.ndarray, ts: float) -> list[EffortEvent]:
    """The efforts of a recorded run, from its truth channels ``p_mus`` and ``effort_onset``.

    The peak of an effort is the largest Pmus from its onset to the next onset (exact when
    efforts do not overlap, as with the shipped scenarios); ``double`` is not recoverable from
    the channels and is False. Samples count from the first row given.

    Parameters
    ----------
    p_mus, effort_onset
        The truth channels, one value per sample (NaN where the model does not know: no
        efforts are returned for those samples).
    ts
        Sample time, s.
    """
    p_mus = np.asarray(p_mus, dtype=float)
    onsets = np.flatnonzero(np.asarray(effort_onset, dtype=float) > 0.5)
    bounds = [*onsets.tolist(), p_mus.size]
    out = []
    for n, end in itertools.pairwise(bounds):
        out.append(EffortEvent(int(n), n * ts, float(np.nanmax(p_mus[n:end])), False))
    return out
