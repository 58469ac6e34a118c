"""Real-time scheduling for the control loop: absolute deadlines, tick latency, overruns, and
the operating-system knobs (SCHED_FIFO priority, CPU affinity, locked memory) where allowed.

Deadlines are absolute: tick k is due at ``start + k * Ts`` on ``time.perf_counter_ns`` (a
monotonic clock), so a late tick never shifts the ones after it (``sleep(Ts)`` would accumulate
every tick's lateness). The latency of tick k is how long after its deadline its command left;
a tick is an overrun when that latency reaches a whole period (the command missed the next
sample of the plant).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import math
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

_MCL_CURRENT, _MCL_FUTURE = 1, 2


class DeadlineClock:
    """Absolute deadlines ``start + k * period`` on ``time.perf_counter_ns``.

    Parameters
    ----------
    period_s
        Tick period, s (2e-3).
    start_ns
        Time of deadline 0, ns on ``perf_counter_ns`` (default: now).
    """

    def __init__(self, period_s: float, start_ns: int | None = None):
        self.period_ns = round(period_s * 1e9)
        self.start_ns = time.perf_counter_ns() if start_ns is None else start_ns

    def deadline_ns(self, k: int) -> int:
        return self.start_ns + k * self.period_ns

    def wait(self, k: int) -> int:
        """Sleep until deadline ``k`` (at once if it has passed); return the deadline, ns.

        ``time.sleep`` is called with the time left to the absolute deadline, recomputed each
        tick; it oversleeps by some 50-100 us on Linux, which the latency record shows.
        """
        deadline = self.start_ns + k * self.period_ns
        remaining = deadline - time.perf_counter_ns()
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        return deadline


# Latencies kept exactly (a real-time run of up to 70 minutes: 16 MB); a longer run's
# percentiles come from a histogram of 0.1 us bins up to 50 ms, so memory stays bounded.
EXACT_TICKS = 1 << 21
HISTOGRAM_BIN_S = 1e-7
HISTOGRAM_MAX_S = 0.05


@dataclass
class LatencyRecord:
    """Latency of every tick, s, preallocated (no allocation in the loop), in bounded memory.

    Parameters
    ----------
    capacity
        Ticks expected. Up to :data:`EXACT_TICKS` are kept exactly and their percentiles are
        exact; beyond that every tick still counts, in a histogram of :data:`HISTOGRAM_BIN_S`
        bins (percentiles then to 0.1 us; the maximum is always exact).
    period_s
        Tick period, s; a latency >= period is an overrun.
    """

    capacity: int
    period_s: float
    latencies: np.ndarray = field(init=False)
    n: int = field(init=False, default=0)
    overruns: int = field(init=False, default=0)
    max_s: float = field(init=False, default=0.0)

    def __post_init__(self) -> None:
        self.latencies = np.zeros(min(self.capacity, EXACT_TICKS))
        self._histogram: np.ndarray | None = None

    def add(self, latency_s: float) -> None:
        n = self.n
        if n < self.latencies.size:
            self.latencies[n] = latency_s
        else:
            if self._histogram is None:  # the exact record is full: count all in bins now
                self._histogram = np.zeros(round(HISTOGRAM_MAX_S / HISTOGRAM_BIN_S) + 1, np.int64)
                np.add.at(self._histogram, self._bins(self.latencies), 1)
            i = int(latency_s / HISTOGRAM_BIN_S + 0.5)  # plain ints on the 2 ms path
            top = self._histogram.size - 1
            self._histogram[top if i > top else (i if i > 0 else 0)] += 1
        self.n = n + 1
        if latency_s > self.max_s:
            self.max_s = latency_s
        if latency_s >= self.period_s:
            self.overruns += 1

    def _bins(self, latency_s):
        top = self._histogram.size - 1
        return np.clip(np.round(np.asarray(latency_s) / HISTOGRAM_BIN_S), 0, top).astype(int)

    def summary(self) -> dict[str, float]:
        """p50, p99, p99.9 and max latency (s), overruns and their fraction of the ticks."""
        if self.n == 0:
            return {"ticks": 0, "overruns": 0, "overrun_fraction": 0.0}
        if self._histogram is None:
            lat = self.latencies[: self.n]
            p50, p99, p999 = np.percentile(lat, [50, 99, 99.9])
            peak = float(lat.max())
        else:
            cumulative = np.cumsum(self._histogram)
            p50, p99, p999 = (
                np.searchsorted(cumulative, q * self.n) * HISTOGRAM_BIN_S
                for q in (0.5, 0.99, 0.999)
            )
            peak = self.max_s
        return {
            "ticks": int(self.n),
            "latency_p50_s": float(p50),
            "latency_p99_s": float(p99),
            "latency_p999_s": float(p999),
            "latency_max_s": peak,
            "overruns": int(self.overruns),
            "overrun_fraction": self.overruns / self.n,
        }


def latency_summary(latencies: np.ndarray, period_s: float) -> dict[str, float]:
    """:meth:`LatencyRecord.summary` of an array of latencies (s)."""
    rec = LatencyRecord(len(latencies), period_s)
    for x in latencies:
        if math.isfinite(x):
            rec.add(float(x))
    return rec.summary()


@contextlib.contextmanager
def realtime_thread(
    *,
    priority: int = 0,
    cpu: int = -1,
    lock_memory: bool = False,
    switch_interval_s: float | None = None,
    pause_gc: bool = False,
) -> Iterator[list[str]]:
    """Apply real-time settings to the calling thread for the duration of the block.

    Parameters
    ----------
    priority
        SCHED_FIFO priority 1..99 for this thread (0: leave the scheduler alone).
    cpu
        Pin this thread to that CPU (-1: do not pin).
    lock_memory
        ``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page faults in the loop.
    switch_interval_s
        Python's thread switch interval while the block runs (other Python threads holding the
        GIL delay this one by up to that long; the default 5 ms is two whole ticks).
    pause_gc
        Disable Python's cyclic garbage collector for the block (a full collection can take
        milliseconds; reference counting still frees everything the loop allocates).

    Yields
    ------
    list of str
        One line per setting: what was applied, or why it was not (e.g. "SCHED_FIFO not
        permitted: needs CAP_SYS_NICE or an rtprio limit (ulimit -r) of at least 50").
        Nothing here raises: a bench that cannot get priority still runs, and says so.
    """
    notes: list[str] = []
    restore: list = []
    if switch_interval_s is not None:
        old = sys.getswitchinterval()
        sys.setswitchinterval(switch_interval_s)
        restore.append(lambda: sys.setswitchinterval(old))
        notes.append(f"python switch interval {switch_interval_s * 1e3:g} ms (was {old * 1e3:g})")
    if pause_gc and gc.isenabled():
        gc.disable()
        restore.append(gc.enable)
        notes.append("cyclic garbage collector paused")
    if priority:
        try:
            old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            restore.append(lambda: os.sched_setscheduler(0, old_policy, old_param))
            notes.append(f"SCHED_FIFO priority {priority}")
        except (PermissionError, OSError, AttributeError) as exc:
            notes.append(
                f"SCHED_FIFO priority {priority} not permitted ({exc}): needs CAP_SYS_NICE or "
                f"an rtprio limit (ulimit -r) of at least {priority}; running at normal priority"
            )
    if cpu >= 0:
        try:
            old_cpus = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {cpu})
            restore.append(lambda: os.sched_setaffinity(0, old_cpus))
            notes.append(f"pinned to CPU {cpu}")
        except (OSError, ValueError, AttributeError) as exc:
            notes.append(
                f"cannot pin to CPU {cpu} ({exc}); allowed: {sorted(os.sched_getaffinity(0))}"
            )
    if lock_memory:
        libc_name = ctypes.util.find_library("c")
        libc = ctypes.CDLL(libc_name, use_errno=True) if libc_name else None
        if libc is not None and libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            restore.append(libc.munlockall)
            notes.append("memory locked (mlockall)")
        else:
            err = ctypes.get_errno()
            notes.append(
                f"mlockall failed ({os.strerror(err) if err else 'no libc'}): needs CAP_IPC_LOCK "
                "or a memlock limit (ulimit -l) above the process size; memory not locked"
            )
    try:
        yield notes
    finally:
        for undo in reversed(restore):
            with contextlib.suppress(OSError):
                undo()
