"""The loop over a rig: the same controller and bookkeeping as the direct loop
(:class:`hil.loop.RunLog`, :class:`hil.loop.RunResult`), but through the drivers, so the commands
go out as CAN frames and the measurements come back as serial frames.

Tick k (Ts = 2 ms): the loop holds sample y[k] from the sensor; u[k] = controller.step(r[k], y[k])
goes to the blower; the plant's next sample is y[k + 1].

Lockstep
    The virtual rig steps its plant once per command, so tick k + 1 starts when sample k + 1
    arrives: deterministic and as fast as the transports allow. Same seed, same per-breath errors
    as the direct loop (the set-point travels in 0.0001 mbar steps).
Real time
    Tick k is due at ``start + k * Ts`` (absolute deadlines, :class:`hil.realtime.DeadlineClock`),
    with ``start`` = arrival of sample 0 + a phase margin. The latency of every tick (command sent
    minus deadline) is recorded in the ``latency_s`` channel and overruns (latency >= Ts) are
    counted. A sample not there shortly before the plant's next sample is taken is waited for
    no longer: the controller steps on the last measurement and the command goes out anyway (the
    blower's watchdog stays fed; ``sample_late`` event, ``held_ticks``), and a sample arriving
    after its tick was held is dropped (``late_samples``). A lost sample is bridged: the
    controller steps on the last measurement for the missing ticks (so its memory stays aligned
    with the breath) and the loop carries on at the tick of the sample that did arrive. Only
    silence longer than the sensor timeout is a fault.

On every exit path (normal end, exception, Ctrl-C, sensor or blower timeout, safety limit) the
blower gets its safe state, and the reason is recorded as a :class:`hil.records.RunEvent`; the
exception then propagates with the partial :class:`RunResult` as its ``run_result`` attribute.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from drivers.blower_codec import LATCHED_FAULTS, Fault
from drivers.errors import BenchError, BenchTimeoutError, SafetyFault
from drivers.sensor_codec import SEQUENCE_MODULO, SensorStatus, sequence_delta
from hil.loop import Controller, RunLog, RunResult
from hil.realtime import DeadlineClock, LatencyRecord, realtime_thread
from hil.records import RecordSink, RunEvent
from hil.rig import Rig, RigConfig, open_rig, resolve_rig
from virtual_bench.protocol import Plant

_NAN_TRUTH = (math.nan,) * 6
# A late sample is waited for until this long before the plant's next sample is taken.
HOLD_GUARD_S = 0.0002
# Shortest sample timeout in lockstep, s.
LOCKSTEP_TIMEOUT_S = 2.0
_SENSOR_FAULT = int(SensorStatus.SENSOR_FAULT)


def run_rig_loop(
    rig: Rig,
    controller: Controller,
    log: RunLog,
    n_samples: int,
    *,
    seed: int = 0,
) -> RunResult:
    """Run ``controller`` on an open ``rig`` for ``n_samples`` ticks, recording into ``log``.

    Parameters
    ----------
    rig
        From :func:`hil.rig.open_rig`; its clock (lockstep or real time) sets the loop's mode.
    controller
        A run-time controller (``rc.IntegralController`` or ``rc.RepetitiveController``), fresh
        or reset.
    log
        The run's bookkeeping (target period, sinks); see :class:`hil.loop.RunLog`.
    n_samples
        Ticks to run.
    seed
        Plant seed for a virtual rig's reset (ignored on hardware).

    Returns
    -------
    RunResult
        Samples, per-breath metrics and events. The last event, ``link_stats``, carries the
        latency summary and the frame counters of both links in its ``detail``.

    Raises
    ------
    BenchError
        ``BenchTimeoutError`` (no sample / stale blower status), ``SafetyFault`` (pressure
        limit, blower or sensor fault), ``DriverIOError`` (a bus or port vanished): after the
        safe state, with ``.run_result`` holding the run up to that point.
    """
    cfg = rig.config
    ts = log.ts
    realtime = rig.clock == "realtime"
    blower, sensor = rig.blower, rig.sensor
    # Lockstep: the virtual rig answers every command, so a long wait only means a loaded
    # machine, and a hung rig is still caught within LOCKSTEP_TIMEOUT_S.
    timeout = (
        cfg.sensor.sample_timeout_s
        if realtime
        else max(cfg.sensor.sample_timeout_s, LOCKSTEP_TIMEOUT_S)
    )
    p_min, p_max = cfg.limits.min_pressure_mbar, cfg.limits.max_pressure_mbar
    latency = LatencyRecord(n_samples, ts)
    notes: list[str] = []
    reason = "run complete"
    severity = "info"
    error: BaseException | None = None
    k = 0
    held_ticks = late_samples = 0  # real time: ticks run on a held measurement, samples too late
    start_wall = time.perf_counter()
    rt = cfg.realtime
    try:
        with realtime_thread(
            priority=rt.priority if realtime else 0,
            cpu=rt.cpu if realtime else -1,
            lock_memory=rt.lock_memory and realtime,
            switch_interval_s=rt.switch_interval_s if realtime else None,
            pause_gc=realtime,
        ) as notes:
            for note in notes:
                log.event(RunEvent(0.0, "realtime_setup", "info", note, log.controller))
            sample = _start(rig, log, seed, timeout)
            start_wall = time.perf_counter()
            clock = DeadlineClock(ts, time.perf_counter_ns() + round(rt.phase_margin_s * 1e9))
            seq0 = sample.sequence
            target = log.target_period.tolist()
            reference = log.reference_period.tolist()  # what the controller tracks
            period = len(target)
            truth_of, pump = rig.truth, rig.pump
            step, send, check, record = (
                controller.step,
                blower.send_command,
                blower.check,
                log.record,
            )
            read, poll = sensor.read_sample, sensor.poll_sample
            hold_after_ns = round((ts - rt.phase_margin_s - HOLD_GUARD_S) * 1e9)
            holding = False
            # Lockstep: the status of each command arrives before the next sample, so a stall of
            # this process (not of the blower) is what ages it; allow it the sample timeout.
            status_age = None if realtime else cfg.blower.status_timeout_s + timeout
            now_ns = time.perf_counter_ns
            last_sample_ns = now_ns()
            y = sample.pressure
            while k < n_samples:
                deadline = clock.wait(k) if realtime else 0
                held = False
                if k and not realtime:
                    sample = read(timeout)
                    y = sample.pressure
                elif k:
                    # Sample k is due before its deadline. Wait for it until the last moment a
                    # command still reaches the plant's next sample; then hold the last
                    # measurement and send anyway (the blower's watchdog stays fed).
                    hold_ns = deadline + hold_after_ns
                    while True:
                        new = poll(max(0.0, (hold_ns - now_ns()) * 1e-9))
                        if new is None:
                            held = True
                            break
                        ahead = sequence_delta((seq0 + k) % SEQUENCE_MODULO, new.sequence)
                        if ahead < 0:  # its tick was already held: too late to use
                            late_samples += 1
                            continue
                        if ahead:  # samples lost on the line: bridge their ticks
                            k = _bridge(log, controller, target, k, ahead, y, n_samples)
                            if k < n_samples:
                                deadline = clock.wait(k)  # this sample's own tick
                        sample, y = new, new.pressure
                        last_sample_ns = now_ns()
                        break
                    if k >= n_samples:
                        break
                    if held:
                        held_ticks += 1
                        if not holding:
                            log.event(
                                RunEvent(
                                    k * ts,
                                    "sample_late",
                                    "warning",
                                    f"sensor sample of tick {k} late: holding the last measurement",
                                    log.controller,
                                    detail={"tick": k},
                                )
                            )
                        if (now_ns() - last_sample_ns) * 1e-9 > timeout:
                            raise BenchTimeoutError(
                                f"no pressure sample for {timeout * 1e3:.0f} ms",
                                where=sensor.name,
                            )
                    holding = held
                if not p_min <= y <= p_max or sample.status & _SENSOR_FAULT:
                    raise SafetyFault(
                        _pressure_fault(y, sample.status, p_min, p_max), where=sensor.name
                    )
                r = target[k % period]
                u = step(reference[k % period], y)
                send(u)
                if pump is not None:
                    pump()
                lat = (now_ns() - deadline) * 1e-9 if realtime else 0.0
                if realtime:
                    latency.add(lat)
                truth = truth_of(sample.sequence) if truth_of is not None and not held else None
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
                        lat,
                        *(truth if truth is not None else _NAN_TRUTH),
                    )
                )
                check(status_age)
                k += 1
    except KeyboardInterrupt as exc:
        reason, severity, error = "interrupted (Ctrl-C)", "warning", exc
    except BenchError as exc:
        reason, severity, error = f"{type(exc).__name__}: {exc}", "fault", exc
    except Exception as exc:  # a bug must still leave the blower safe, and say so
        reason, severity, error = f"unexpected {type(exc).__name__}: {exc}", "fault", exc
    wall = time.perf_counter() - start_wall
    t_end = k * ts
    try:
        blower.enter_safe_state(reason)
        if rig.pump is not None:
            rig.pump()  # a thread-less lockstep rig handles the safe-state frame now
        log.event(RunEvent(t_end, "safe_state", severity, f"safe state: {reason}", log.controller))
    except BenchError as exc:
        log.event(
            RunEvent(
                t_end,
                "safe_state",
                "fault",
                f"safe state frame not sent ({exc}) after: {reason}; the blower's own watchdog "
                "takes it to its safe state",
                log.controller,
            )
        )
    log.event(
        RunEvent(
            t_end,
            "link_stats",
            "info",
            "frame and timing counters of the run",
            log.controller,
            detail=link_stats(
                rig,
                latency,
                notes,
                ticks=k,
                wall_s=wall,
                held_ticks=held_ticks,
                late_samples=late_samples,
            ),
        )
    )
    result = log.result(wall)
    if error is not None:
        error.run_result = result
        raise error
    return result


def _start(rig: Rig, log: RunLog, seed: int, timeout: float):
    """Bring the rig to sample 0: drain both links, reset a virtual plant (or clear latched
    faults on hardware), wait for a blower status, read the first sample."""
    blower, sensor = rig.blower, rig.sensor
    blower.poll()
    sensor.flush()
    wait = max(0.5, 10 * rig.config.blower.status_timeout_s)
    if rig.reset is not None:
        rig.reset(seed)  # also resets the virtual blower: no latched faults after it
        if rig.pump is not None:
            rig.pump()
        blower.wait_status(wait)
        # A streaming (real-time) rig may have sent a sample of its old stream between our flush
        # and the reset: skip to sequence 0 of the new stream.
        deadline = time.monotonic() + wait
        while True:
            sample = sensor.read_sample(max(timeout, wait))
            if sample.sequence == 0:
                return sample
            if time.monotonic() > deadline:
                raise BenchTimeoutError(
                    f"the rig did not restart its sensor stream after a reset (last sequence "
                    f"{sample.sequence})",
                    where=sensor.name,
                )
            sensor.restart_sequence()
    else:
        status = blower.wait_status(wait)
        if status.fault_bits & LATCHED_FAULTS:
            log.event(
                RunEvent(
                    0.0,
                    "clear_faults",
                    "warning",
                    f"blower had latched faults at start ({Fault.describe(status.fault_bits)});"
                    " acknowledged",
                    log.controller,
                )
            )
            blower.clear_faults()
            status = blower.wait_status(wait)
    return sensor.read_sample(max(timeout, wait))


def _bridge(log, controller, target, k, behind, y, n_samples) -> int:
    """Samples k .. k + behind - 1 were lost: step the controller on the last measurement so it
    stays aligned with the breath, record the ticks (latency NaN, command not sent)."""
    period, ts = len(target), log.ts
    reference = log.reference_period
    log.event(
        RunEvent(
            k * ts,
            "samples_lost",
            "warning",
            f"{behind} sensor sample(s) lost before tick {k}; held the last measurement",
            log.controller,
            detail={"tick": k, "lost": behind},
        )
    )
    for _ in range(behind):
        if k >= n_samples:
            break
        r = target[k % period]
        u = controller.step(float(reference[k % period]), y)
        log.record(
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
                math.nan,
                *_NAN_TRUTH,
            )
        )
        k += 1
    return k


def _pressure_fault(y: float, status: int, p_min: float, p_max: float) -> str:
    if status & SensorStatus.SENSOR_FAULT:
        return f"sensor reports a fault (status {status:#04x}); its pressure is not valid"
    return f"measured airway pressure {y:.2f} mbar outside the limits [{p_min:g}, {p_max:g}] mbar"


def link_stats(
    rig: Rig,
    latency: LatencyRecord,
    notes: Sequence[str],
    *,
    ticks: int,
    wall_s: float,
    held_ticks: int = 0,
    late_samples: int = 0,
) -> dict[str, Any]:
    """Counters of one run (JSON-serialisable): latency summary, both links, the virtual rig."""
    detail: dict[str, Any] = {
        "clock": rig.clock,
        "rig": rig.name,
        "ticks": ticks,
        "wall_s": wall_s,
        "held_ticks": held_ticks,
        "late_samples": late_samples,
        "sensor": rig.sensor.stats.as_dict(),
        "blower": rig.blower.stats.as_dict(),
        "realtime_notes": list(notes),
    }
    if rig.clock == "realtime":
        detail["latency"] = latency.summary()
    if rig.virtual is not None and rig.virtual.rig is not None:
        detail["virtual_rig"] = dict(vars(rig.virtual.rig.stats))
        detail["realtime_notes"] += rig.virtual.rig.notes
    detail["realtime_notes"] += rig.sensor.reader_notes
    return detail


def run_on_rig(
    rig_config: RigConfig | str | Path | None,
    controller: Controller,
    profile,
    n_breaths: int,
    sinks: Sequence[RecordSink] = (),
    *,
    controller_name: str = "rc",
    seed: int | None = None,
    plant: Plant | None = None,
    on_breath: Callable[[dict[str, float]], None] | None = None,
) -> RunResult:
    """Open a rig, run ``controller`` on it for ``n_breaths`` breaths of ``profile``, close it.

    Parameters
    ----------
    rig_config
        A :class:`hil.rig.RigConfig`, a rig file path, or ``"embedded"``/None for the default
        embedded virtual rig (pediatric scenario, lockstep).
    controller
        Run-time controller (fresh or reset).
    profile
        ``rc.profile.BreathProfile``: target, PEEP/IPAP, inspiratory samples, Ts.
    n_breaths
        Whole breaths to run.
    sinks
        Record sinks (MCAP, Rerun); they get the same blocks, breaths and events as in a direct
        run, plus the ``safe_state`` and ``link_stats`` events.
    controller_name
        ``"rc"`` or ``"integral"``: recorded with every block, breath and event.
    seed
        Plant seed of a virtual rig (default: the rig file's ``virtual.seed``).
    plant
        For an embedded rig, the plant to serve (default: the rig file's scenario and factory),
        e.g. the scenario ``hil run`` resolved with its overrides.
    on_breath
        Callback per finished breath (progress display).
    """
    config = resolve_rig(rig_config)
    n = n_breaths * profile.period_samples
    log = RunLog.for_profile(controller_name, profile, n, sinks=sinks, on_breath=on_breath)
    with open_rig(config, plant=plant) as rig:
        return run_rig_loop(
            rig, controller, log, n, seed=config.virtual.seed if seed is None else seed
        )
