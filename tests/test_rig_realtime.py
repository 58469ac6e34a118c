"""Real-time helpers: absolute deadlines that do not drift, the latency record, the OS knobs."""

from __future__ import annotations

import gc
import sys
import time

import numpy as np
import pytest

from hil.realtime import DeadlineClock, LatencyRecord, latency_summary, realtime_thread


def test_deadlines_are_absolute_and_do_not_accumulate_lateness():
    clock = DeadlineClock(0.002)
    for k in range(1, 51):
        clock.wait(k)
        if k == 10:
            time.sleep(0.006)  # a late tick (three periods): the later ones must catch up
    elapsed = (time.perf_counter_ns() - clock.start_ns) * 1e-9
    # 50 ticks of 2 ms = 0.1 s; sleep(Ts) per tick would have given >= 0.106 s plus oversleep.
    assert 0.1 <= elapsed < 0.104
    assert clock.deadline_ns(50) - clock.start_ns == 50 * 2_000_000


def test_latency_record_matches_numpy_and_counts_overruns():
    rng = np.random.default_rng(1)
    lat = rng.exponential(2e-4, 10_000)
    lat[::1000] = 3e-3  # ten overruns
    rec = LatencyRecord(lat.size, 0.002)
    for x in lat:
        rec.add(float(x))
    s = rec.summary()
    assert s["latency_p50_s"] == pytest.approx(np.median(lat))
    assert s["latency_p999_s"] == pytest.approx(np.quantile(lat, 0.999))
    assert s["latency_max_s"] == lat.max()
    assert s["overruns"] == int(np.sum(lat >= 0.002)) == 10
    assert s["overrun_fraction"] == pytest.approx(1e-3)
    with_nan = np.append(lat, np.nan)  # bridged ticks have no latency
    assert latency_summary(with_nan, 0.002)["ticks"] == lat.size


def test_realtime_settings_are_applied_and_restored_or_explained():
    interval, gc_enabled = sys.getswitchinterval(), gc.isenabled()
    with realtime_thread(priority=10, cpu=0, switch_interval_s=1e-4, pause_gc=True) as notes:
        assert sys.getswitchinterval() == pytest.approx(1e-4)
        assert not gc.isenabled()
        assert any("SCHED_FIFO" in n for n in notes)  # applied, or why not
        assert any("CPU 0" in n for n in notes)
    assert sys.getswitchinterval() == pytest.approx(interval)
    assert gc.isenabled() == gc_enabled


def test_an_impossible_cpu_is_explained_not_raised():
    with realtime_thread(cpu=4096) as notes:
        assert any("cannot pin" in n for n in notes)


def test_a_long_real_time_run_keeps_its_latency_record_bounded(monkeypatch):
    """Past EXACT_TICKS the record counts in 0.1 us bins: the same percentiles within a bin,
    the exact maximum and overruns, and no array the length of the run."""
    import hil.realtime as realtime

    monkeypatch.setattr(realtime, "EXACT_TICKS", 1000)
    rng = np.random.default_rng(2)
    lat = rng.exponential(2e-4, 20_000)
    lat[::997] = 2.5e-3
    rec = realtime.LatencyRecord(lat.size, 0.002)
    for x in lat:
        rec.add(float(x))
    assert rec.latencies.size == 1000
    s = rec.summary()
    for key, q in (("latency_p50_s", 0.5), ("latency_p99_s", 0.99), ("latency_p999_s", 0.999)):
        assert s[key] == pytest.approx(np.quantile(lat, q), abs=2 * realtime.HISTOGRAM_BIN_S)
    assert s["latency_max_s"] == lat.max() and s["ticks"] == lat.size
    assert s["overruns"] == int(np.sum(lat >= 0.002))
