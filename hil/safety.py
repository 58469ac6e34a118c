"""Safety limits and alarms of the control loop: :class:`SafetyMonitor`.

The monitor sits between the loop and the controller. Every tick (Ts = 2 ms) the loop calls
:meth:`SafetyMonitor.step` instead of ``controller.step``: the monitor checks the new sample (and
the blower status, if it has a source for one), decides what to do, steps the controller (or not)
and returns the blower command to send. It costs about 1.5 us per tick (``hil benchmark faults``
prints the direct loop's speed with and without it); messages are only built for events.

Alarms, their thresholds (:class:`SafetyLimits` defaults) and reactions
-------------------------------------------------------------------------
``high_pressure`` (reaction: safe state)
    measured > ``p_high`` = min(IPAP + ``high_pressure_margin_mbar`` [12],
    ``high_pressure_abs_mbar`` [60]), or ``high_pressure_mbar`` if given. (12, not 10: the
    shipped RC's first learned breath overshoots IPAP by up to 10.8 mbar, on ``iso-15``.)
    Detection: the first sample above the limit, plausible or not (the sensor shows p_aw about
    6 samples = 12 ms late). Safe state: the command of that same tick is 0.
``outlet_high_pressure`` (safe state; needs a blower status)
    blower outlet pressure > ``p_high`` + ``outlet_allowance_mbar`` [5] for ``outlet_samples``
    [50 = 100 ms], or > ``p_high`` + ``outlet_hard_allowance_mbar`` [20] at once. The airway is
    fed only by the outlet, so this bounds p_aw even when the airway sensor lies; a sensor that
    reads a few mbar low on a plateau is caught sooner by the occlusion check (command far above
    the reading). The allowances let the fast filling of a large lung through, where the hose
    drop is large: on ``iso-3`` the shipped RC holds the outlet 12.7 mbar above IPAP (0.7 above
    the limit) for 25 samples every breath while p_aw stays 0.3 mbar above IPAP, and after the
    lung doubles (C = 41 mL/mbar) it drives the outlet to 58 mbar with p_aw at IPAP + 2.7.
``sensor_invalid`` (bridge with learning off, then safe state)
    a sample that is NaN, outside [``sensor_min_mbar``, ``sensor_max_mbar``] [-5, 100],
    flagged SENSOR_FAULT / OVER_RANGE / STALE by the sensor, or that steps further than physics
    allows from the last good sample: up by more than ``max_rise_step_mbar`` [6] per elapsed
    sample (the blower slews at most 5 mbar per sample and the pilot line smooths it), or down
    below ``(1 - max_fall_fraction)`` [0.6] of the last good value minus ``step_noise_mbar`` [1]
    (the 3 ms pilot-line lag passes at most 49 % of a sudden drop, e.g. a disconnection, per
    sample). A rejected sample is no measurement: the controller is stepped on a zero error
    (its memory frozen, its integrator held) and learning stops at once; more than
    ``sensor_bridge_samples`` [10 = 20 ms] rejected in a row is ``sensor_lost``: safe state.
    The rise bound widens only over samples that carried no value (NaN, flagged), so an offset
    that appears in one sample stays implausible.
``sensor_noisy`` (learning off; ``sensor_lost``, safe state, after ``noisy_max_samples`` [250])
    ``noisy_count`` [8] of the last 32 samples have a second difference
    ``|y[k] - 2 y[k-1] + y[k-2]|`` above ``max_curvature_mbar`` [3]: a pressure through a 3 ms
    pilot line is smooth (the shipped scenarios: none above 3 mbar), an abrupt physical change
    such as a disconnection gives 2 or 3 such samples, white noise of 2 mbar one in two. Ends when
    none of the last 32 is rough.
``sensor_stuck`` (safe state)
    the same value ``stuck_samples`` [20 = 40 ms] times in a row while the command, taken
    ``response_delay_samples`` [12] earlier (the loop's delay), moved by more than
    ``stuck_command_span_mbar`` [2]: a live sensor would have seen that. (A noiseless simulated
    sensor on a flat plateau does not trip it: the command does not move there.)
``disconnection`` (standby: learning off, command held at PEEP; automatic recovery)
    measured < ``disconnect_fraction`` [0.2] of the command (an open Y-piece holds a few mbar
    however hard the blower pushes: 2 mbar at 35, 3.7 at 60 in the model) and below
    ``disconnect_target_fraction`` [0.5] of the target, while the command exceeds it by more than
    ``disconnect_excess_mbar`` [3], for ``disconnect_samples`` [25 = 50 ms]. While it lasts the
    blower gets PEEP (``max(PEEP, 2 mbar)``) and the RC does not learn. Reconnection: measured
    >= ``reconnect_fraction`` [0.6] of that standby pressure for ``reconnect_samples``
    [50 = 100 ms]. Control is handed back at the same phase of the breath at which the alarm began
    (``period_samples`` given; a whole number of periods later): the controller was stepped on a
    zero error throughout, so its integrator still holds the command of that phase and its
    memory is as it was, and the hand-over is bumpless. Learning stays off while the pressure
    re-rises, until |target - measured| < ``settle_error_mbar`` [2] for ``settle_samples`` [25]
    (at most ``settle_timeout_samples`` [250]): an RC that learns the one-off re-inflation
    replays it, as a 12 mbar overshoot, a breath later. (Resetting the RC instead is worse with the
    shipped design: relearning from a settled integral loop overshoots IPAP by 19 mbar on
    ``pediatric`` in the first learned breath.)
``occlusion`` (safe state)
    command - measured > ``occlusion_drop_mbar`` [8] while measured >= ``disconnect_fraction``
    of the command, for ``occlusion_samples`` [100 = 200 ms]: the blower pushes and the airway
    does not follow (a blocked inspiratory line). A complete occlusion upstream of the pilot line
    looks like a disconnection to a pressure-only bench and is reported as one.
``blower_fault`` (safe state; needs a blower status)
    latched fault bits (watchdog, over-pressure, over-temperature); a status older than
    ``status_max_age_s`` [50 ms]; or an outlet that does not follow the command: the outlet
    more than ``blower_tracking_mbar`` [4] from what the command should give (the command
    ``blower_delay_samples`` [1] earlier through a first-order lag of ``blower_time_constant_s``
    [15 ms], the blower's documented dynamics) for ``blower_tracking_samples`` [40 = 80 ms]: a
    stall, or a blower that ignores commands (detected once the command moves away from what
    the blower holds).

Start-up: the disconnection check is armed when the measured pressure first reaches the
reconnection pressure (pressurising from ambient is not a disconnection); not pressurised within
``startup_timeout_samples`` [500 = 1 s] is a disconnection. Learning is not frozen during the
start-up: the shipped RC learns from tick 0, and starting it later from a settled integral loop
makes its first learned breath overshoot more (see the report of ``hil benchmark faults``).

Learning stops while a sample is rejected, while a disconnection is pending (its condition holds
but not yet for ``disconnect_samples``) and during the disconnection standby; it resumes on the
first good sample after. How: the memory is frozen with ``controller.freeze()`` /
``resume()`` (where the controller has them), so no error of the stop reaches it (the RC learns
from a zero error meanwhile, see :class:`rc.RepetitiveController`). The integrator keeps the
real feedback, except while the sample is rejected or a disconnection is pending or in
standby: then it is stepped on measured := target, because a rejected sample is no measurement
and an open circuit's error is not the patient's (integrating it wound the command up and
overshot the limit on reconnection: 54.9 mbar on ``pediatric``).

Stated times (Ts = 2 ms; measured figures from ``hil benchmark faults``, pediatric)
-----------------------------------------------------------------------------------
- Safe state: the command of the detecting tick is 0, for every safe-state alarm (0 ms after
  detection). The outlet then falls below 1 mbar within 50-62 ms (blower dead time and lag).
- Detection, from the moment the condition is visible in the data: high pressure, implausible
  sample, latched blower fault, hard outlet limit: the same sample; ``sensor_lost`` 11 samples
  (22 ms); ``sensor_stuck`` <= ``stuck_samples`` + ``response_delay_samples`` = 64 ms after the
  command moves; ``sensor_noisy`` within 32 samples (64 ms); ``disconnection`` 50 ms after the
  reading falls below 20 % of the command; ``occlusion`` 200 ms; stale blower status 50 ms;
  outlet not following 80 ms; outlet above the limit 100 ms.
- From the fault's start (the benchmark's targets, measured on pediatric): disconnection
  <= 100 ms (62), occlusion <= 500 ms (210; the slowest of the 24 named scenarios, adult at
  IPAP 15, 434), stuck sensor <= 150 ms (94), NaN or dead sensor 0 ms and its safe state 22 ms,
  noisy sensor <= 60 ms (46), blower stall <= 200 ms (82), deaf blower <= 200 ms (162: it shows
  once the command moves, here 100 ms after the fault).

Every alarm start and end is a :class:`hil.records.RunEvent` (kind = alarm name, ``detail``
with ``state`` = ``"start"``/``"end"``, severity ``warning`` or ``fault``, the message naming
threshold and measured value); entering the safe state adds a ``safe_state`` event
and a :class:`drivers.errors.SafetyFault` (:attr:`SafetyMonitor.fault`), which :meth:`step` raises
when ``on_fault="end"`` and otherwise keeps (``"hold"``: the command stays 0 to the end of the
run). The safe state is latched: only :meth:`rearm` leaves it. With a blower status, the monitor
then checks that the outlet falls: still above ``blower_off_mbar`` [2] ``blower_off_samples``
[150 = 300 ms] after the safe state is a ``safe_state_not_reached`` fault event (a blower that
ignores its commands; only cutting its power helps).

What the monitor cannot see, with one airway sensor and no flow sensor: a slow sensor offset
drift within the step limit (the outlet check still bounds p_aw), an occlusion downstream of the
pilot line (p_aw looks right, the patient gets no volume), a stuck sensor that still adds noise.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Literal

from drivers.blower_codec import LATCHED_FAULTS, Fault
from drivers.errors import ConfigError, SafetyFault
from drivers.protocols import BlowerStatus
from drivers.sensor_codec import SensorStatus
from hil.records import RunEvent

# Not a wire bit: the loop's mark of a tick that got no new sample (real time: held the last
# one). The monitor neither judges nor counts it; the loop's sample timeout bounds such silence.
SAMPLE_HELD = 0x100
_BAD_SENSOR_BITS = int(SensorStatus.SENSOR_FAULT | SensorStatus.OVER_RANGE | SensorStatus.STALE)
ROUGH_WINDOW = 32  # samples over which rough (large second difference) samples are counted
_HISTORY = 64  # command history ring (>= every delay used below), power of two
SAFE_STATE_ALARMS = (
    "high_pressure",
    "outlet_high_pressure",
    "sensor_lost",
    "sensor_stuck",
    "occlusion",
    "blower_fault",
)
ALARMS = (*SAFE_STATE_ALARMS, "sensor_invalid", "sensor_noisy", "disconnection")


def _describe_bits(bits: int) -> str:
    """Sensor status bits in words, e.g. ``SENSOR_FAULT|STALE (0x05)``."""
    flags = SensorStatus(bits & 0xFF)
    return f"{flags.name or 'none'} ({bits:#04x})"


@dataclass(frozen=True)
class SafetyLimits:
    """Thresholds of the safety monitor (pressures mbar, samples of Ts = 2 ms, times s).

    See the module docstring for what each one guards and how the monitor reacts. Load from a
    TOML table with ``drivers.config.from_mapping(SafetyLimits, table, where)``.
    """

    high_pressure_mbar: float | None = None
    high_pressure_margin_mbar: float = 12.0
    high_pressure_abs_mbar: float = 60.0
    outlet_allowance_mbar: float = 5.0
    outlet_samples: int = 50
    outlet_hard_allowance_mbar: float = 20.0
    sensor_min_mbar: float = -5.0
    sensor_max_mbar: float = 100.0
    max_rise_step_mbar: float = 6.0
    max_fall_fraction: float = 0.6
    step_noise_mbar: float = 1.0
    max_curvature_mbar: float = 3.0
    noisy_count: int = 8
    noisy_max_samples: int = 250
    sensor_bridge_samples: int = 10
    stuck_samples: int = 20
    stuck_command_span_mbar: float = 2.0
    response_delay_samples: int = 12
    disconnect_fraction: float = 0.2
    disconnect_target_fraction: float = 0.5
    disconnect_excess_mbar: float = 3.0
    disconnect_samples: int = 25
    standby_min_mbar: float = 2.0
    reconnect_fraction: float = 0.6
    reconnect_samples: int = 50
    settle_error_mbar: float = 2.0
    settle_samples: int = 25
    settle_timeout_samples: int = 250
    occlusion_drop_mbar: float = 8.0
    occlusion_samples: int = 100
    blower_delay_samples: int = 1
    blower_time_constant_s: float = 0.015
    blower_tracking_mbar: float = 4.0
    blower_tracking_samples: int = 40
    status_max_age_s: float = 0.05
    blower_off_mbar: float = 2.0
    blower_off_samples: int = 150
    startup_timeout_samples: int = 500

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"{value!r} is not a number", where=f"safety.{f.name}")
            if not math.isfinite(value):
                raise ConfigError(
                    f"{value!r} is not finite", where=f"safety.{f.name}", accepted="a number"
                )
            if f.name != "sensor_min_mbar" and value < 0:
                raise ConfigError(
                    f"{value!r} is negative", where=f"safety.{f.name}", accepted=">= 0"
                )
        for name in (
            "max_fall_fraction",
            "disconnect_fraction",
            "disconnect_target_fraction",
            "reconnect_fraction",
        ):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ConfigError(
                    f"{getattr(self, name)!r} is not a fraction",
                    where=f"safety.{name}",
                    accepted="0 < value < 1",
                )
        if not self.sensor_min_mbar < self.sensor_max_mbar:
            raise ConfigError(
                f"sensor range [{self.sensor_min_mbar}, {self.sensor_max_mbar}] is empty",
                where="safety.sensor_max_mbar",
                accepted="sensor_max_mbar > sensor_min_mbar",
            )
        for name in ("response_delay_samples", "blower_delay_samples"):
            if getattr(self, name) >= _HISTORY:
                raise ConfigError(
                    f"{getattr(self, name)} samples is too long",
                    where=f"safety.{name}",
                    accepted=f"< {_HISTORY}",
                )

    def high_pressure_limit(self, ipap: float) -> float:
        """The high-pressure limit for a breath with this IPAP, mbar."""
        if self.high_pressure_mbar is not None:
            return float(self.high_pressure_mbar)
        return min(ipap + self.high_pressure_margin_mbar, self.high_pressure_abs_mbar)


class SafetyMonitor:
    """Limits and alarms around one controller; call :meth:`step` once per tick.

    Parameters
    ----------
    controller
        The run-time controller (``rc.IntegralController`` or ``rc.RepetitiveController``).
        Learning is frozen with ``freeze()``/``resume()`` where it has them.
    peep, ipap
        The profile's pressures, mbar (they set the limits).
    ts
        Sample time, s (event times are ``k * ts``).
    limits
        Thresholds (defaults documented in the module).
    blower_status
        Optional callable returning the latest :class:`drivers.protocols.BlowerStatus` (or None),
        called once per tick; without it the blower checks are off.
    sensor_status
        Optional callable returning the status bits of the latest sample
        (:class:`drivers.sensor_codec.SensorStatus`), called once per tick.
    emit
        Optional callable receiving every :class:`RunEvent` (e.g. ``RunLog.event``).
    period_samples
        N of the breath, samples: the disconnection hand-over waits for the alarm's phase. None:
        hand over as soon as the reconnection is confirmed.
    on_fault
        ``"hold"`` (default): after the safe state the command stays 0 to the end of the run;
        ``"end"``: :meth:`step` raises the :class:`SafetyFault`.
    controller_name
        Recorded with the events.

    Attributes
    ----------
    events
        Every event emitted, in order.
    fault
        The :class:`SafetyFault` of the safe state, or None.
    frozen_ticks
        Ticks during which learning was frozen by the monitor.
    """

    def __init__(
        self,
        controller,
        *,
        peep: float,
        ipap: float,
        ts: float = 0.002,
        limits: SafetyLimits | None = None,
        blower_status: Callable[[], BlowerStatus | None] | None = None,
        sensor_status: Callable[[], int] | None = None,
        emit: Callable[[RunEvent], None] | None = None,
        on_fault: Literal["hold", "end"] = "hold",
        period_samples: int | None = None,
        controller_name: str = "",
    ) -> None:
        if on_fault not in ("hold", "end"):
            raise ConfigError(f"{on_fault!r}", where="on_fault", accepted="'hold' or 'end'")
        self.period_samples = period_samples
        self.controller = controller
        self.limits = lim = limits or SafetyLimits()
        self.ts = float(ts)
        self.peep, self.ipap = float(peep), float(ipap)
        self.p_high = lim.high_pressure_limit(self.ipap)
        self.p_outlet_high = self.p_high + lim.outlet_allowance_mbar
        self.p_outlet_hard = self.p_high + lim.outlet_hard_allowance_mbar
        self._blower_alpha = 1.0 - math.exp(-self.ts / lim.blower_time_constant_s)
        self.p_standby = max(self.peep, lim.standby_min_mbar)
        self.p_reconnect = lim.reconnect_fraction * self.p_standby
        self._blower_status = blower_status
        self._sensor_status = sensor_status
        self._emit = emit
        self.on_fault = on_fault
        self.controller_name = controller_name
        self._freeze = getattr(controller, "freeze", None)
        self._resume = getattr(controller, "resume", None)
        self.events: list[RunEvent] = []
        self.reset()

    # The loop records these from "the controller": the monitor passes the wrapped one's through,
    # so it can stand in for the controller in any loop (e.g. ``hil.rig_loop.run_rig_loop``).
    @property
    def saturated(self) -> bool:
        return self.controller.saturated

    @property
    def rc_output(self) -> float:
        return self.controller.rc_output

    @property
    def learning(self) -> bool:
        return self.controller.learning

    @classmethod
    def for_direct_run(
        cls,
        controller,
        profile,
        plant,
        *,
        emit: Callable[[RunEvent], None] | None = None,
        limits: SafetyLimits | None = None,
        on_fault: Literal["hold", "end"] = "hold",
        controller_name: str = "",
    ) -> SafetyMonitor:
        """A monitor for :func:`hil.loop.run_direct` on ``plant``: the profile (an
        :class:`rc.profile.BreathProfile`) gives PEEP, IPAP, Ts and N; the plant's
        ``blower_status()`` and ``sensor_status`` (a :class:`virtual_bench.faults.FaultyPlant`
        has both) are used where it has them."""
        blower = getattr(plant, "blower_status", None)
        sensor = (lambda: plant.sensor_status) if hasattr(plant, "sensor_status") else None
        return cls(
            controller,
            peep=profile.peep,
            ipap=profile.ipap,
            ts=profile.ts,
            limits=limits,
            blower_status=blower if callable(blower) else None,
            sensor_status=sensor,
            emit=emit,
            on_fault=on_fault,
            period_samples=profile.period_samples,
            controller_name=controller_name,
        )

    def hold_learning(self, reason: str | None) -> None:
        """Hold the controller's learning (``reason``, e.g. the start-up at PEEP) or release it
        (None); it stops and resumes through the same path as an alarm's learning stop."""
        self.learning_held = reason

    def set_period(self, period_samples: int) -> None:
        """The breath period changes (at a breath boundary): the controller follows it
        (``set_period``, where it has one) and the disconnection hand-over uses the new phase."""
        self.period_samples = period_samples
        set_period = getattr(self.controller, "set_period", None)
        if set_period is not None:
            set_period(period_samples)

    def reset(self) -> None:
        """Back to the start of a run: no alarm, no safe state, tick 0 (the controller is not
        touched)."""
        self.k = 0
        self.fault: SafetyFault | None = None
        self._safe_k = 0
        self._off_reported = False
        self.safe_state_reason: str | None = None
        self.active: dict[str, float] = {}  # alarm -> start time, s
        self.frozen_ticks = 0
        self._stopped = False
        self.learning_held: str | None = None  # why the loop holds learning (start-up)
        self._stop_reason = ""
        self._u_hist = [0.0] * _HISTORY
        self._u = 0.0
        self._y_good = math.nan
        self._y_good_prev = math.nan
        self._rejected = 0
        self._gap = 0
        self._rough = [False] * ROUGH_WINDOW
        self._rough_count = 0
        self._noisy = 0  # tick the noise alarm started (0: none)
        self._y_prev = math.nan
        self._same = 0
        self._same_cmd_lo = math.inf
        self._same_cmd_hi = -math.inf
        self._low = 0
        self._high_drop = 0
        self._tracking = 0
        self._outlet_high = 0
        self._outlet_model = 0.0
        self._standby = False
        self._reconnected = 0
        self._alarm_k = 0
        self._settling = False
        self._settled = 0
        self._settle_deadline = 0
        self._armed = False

    # -- events ----------------------------------------------------------------------------------
    def _event(self, kind: str, severity: str, message: str, **detail) -> None:
        event = RunEvent(self.k * self.ts, kind, severity, message, self.controller_name, detail)
        self.events.append(event)
        if self._emit is not None:
            self._emit(event)

    def _alarm_start(self, kind: str, message: str, severity: str = "", **detail) -> None:
        if kind in self.active:
            return
        severity = severity or ("fault" if kind in SAFE_STATE_ALARMS else "warning")
        self.active[kind] = self.k * self.ts
        self._event(kind, severity, message, state="start", **detail)

    def _alarm_end(self, kind: str, message: str, **detail) -> None:
        start = self.active.pop(kind, None)
        if start is None:
            return
        self._event(
            kind, "info", message, state="end", duration_s=self.k * self.ts - start, **detail
        )

    def _safe_state(self, kind: str, message: str, **detail) -> float:
        self._alarm_start(kind, message, **detail)
        self.controller.learning = False  # not stepped from now on: it learns nothing
        if self.fault is None:
            self._safe_k = self.k
            self.safe_state_reason = f"{kind}: {message}"
            self.fault = SafetyFault(f"safe state (blower off) after {kind}: {message}")
            self._event(
                "safe_state",
                "fault",
                f"safe state: blower command 0 after {kind} ({message})",
                cause=kind,
            )
        if self.on_fault == "end":
            raise self.fault
        return 0.0

    # -- the tick --------------------------------------------------------------------------------
    def step(self, target: float, measured: float) -> float:
        """Check sample ``measured`` (mbar) of this tick, step the controller, return the command.

        Returns 0.0 in the safe state (and from then on), the standby pressure during a
        disconnection, otherwise the controller's command.
        """
        lim = self.limits
        k = self.k
        y = measured
        if self.fault is not None:
            self.k = k + 1
            self.frozen_ticks += 1
            if self.on_fault == "end":
                raise self.fault
            if self._blower_status is not None and not self._off_reported:
                self._check_blower_off(k)
            return 0.0

        if not self._armed and k >= lim.startup_timeout_samples:
            self._armed = True
            self._standby = True
            self._alarm_start(
                "disconnection",
                f"measured {y:.2f} mbar never reached {self.p_reconnect:.2f} mbar in "
                f"{k * self.ts:.2f} s; standby at {self.p_standby:.2f} mbar",
                threshold=self.p_reconnect,
                measured=y,
            )

        # 1. Sensor plausibility: replace a bad sample by the last good one (bridge).
        bits = self._sensor_status() if self._sensor_status is not None else 0
        y_good = self._y_good
        bad = ""
        held = bits & SAMPLE_HELD
        if held:
            # no new sample this tick: nothing to judge (the loop times out silence), but the
            # next one may have moved further
            self._gap += 1
        elif y != y:
            bad = "NaN sample"
        elif not lim.sensor_min_mbar <= y <= lim.sensor_max_mbar:
            bad = (
                f"sample {y:.2f} mbar outside the sensor range "
                f"[{lim.sensor_min_mbar:g}, {lim.sensor_max_mbar:g}] mbar"
            )
        elif bits & _BAD_SENSOR_BITS:
            bad = f"sensor status {_describe_bits(bits)}"
        elif y > self.p_high:
            # 2. High pressure, on any in-range sample (plausible or not: a spike this high is
            # not worth the risk of being real): cut at the first sample above the limit.
            self.k = k + 1
            return self._safe_state(
                "high_pressure",
                f"measured {y:.2f} mbar > limit {self.p_high:.2f} mbar",
                threshold=self.p_high,
                measured=y,
            )
        elif y_good == y_good:
            n = self._gap + 1  # samples since y_good that carried no value (NaN, flagged)
            if y - y_good > lim.max_rise_step_mbar * n:
                bad = (
                    f"rise {y - y_good:.2f} mbar in {n} sample(s) > "
                    f"{lim.max_rise_step_mbar * n:.2f} mbar physics allows"
                )
            elif y < y_good * (1.0 - lim.max_fall_fraction) ** n - lim.step_noise_mbar:
                bad = (
                    f"fall from {y_good:.2f} to {y:.2f} mbar in {n} sample(s), faster than the "
                    f"pilot line allows (to >= {y_good * (1.0 - lim.max_fall_fraction) ** n:.2f}"
                    f" - {lim.step_noise_mbar:g} mbar)"
                )
        if bad:
            if (
                y != y
                or bits & _BAD_SENSOR_BITS
                or not (lim.sensor_min_mbar <= y <= lim.sensor_max_mbar)
            ):
                self._gap += 1
            self._rejected += 1
            self._alarm_start(
                "sensor_invalid", f"{bad}; bridged with the last good sample", measured=y
            )
            if self._rejected > lim.sensor_bridge_samples:
                self.k = k + 1
                return self._safe_state(
                    "sensor_lost",
                    f"{self._rejected} implausible samples in a row (> "
                    f"{lim.sensor_bridge_samples}); last: {bad}",
                    measured=y,
                )
            y = y_good if y_good == y_good else target
        elif not held:
            self._gap = 0
            if self._rejected:
                self._rejected = 0
                self._alarm_end("sensor_invalid", f"sensor plausible again ({y:.2f} mbar)")
            # Roughness: a pressure through the pilot line is smooth; count the samples of the
            # last ROUGH_WINDOW whose second difference is large (an abrupt but physical change,
            # e.g. a disconnection, gives 2 or 3 of them; a noisy sensor gives one in two).
            prev2 = self._y_good_prev
            rough = prev2 == prev2 and abs(y - 2.0 * y_good + prev2) > lim.max_curvature_mbar
            slot = k % ROUGH_WINDOW
            self._rough_count += rough - self._rough[slot]
            self._rough[slot] = rough
            if self._rough_count >= lim.noisy_count:
                if not self._noisy:
                    self._noisy = k
                    self._alarm_start(
                        "sensor_noisy",
                        f"{self._rough_count} of the last {ROUGH_WINDOW} samples with a second "
                        f"difference > {lim.max_curvature_mbar:g} mbar (>= {lim.noisy_count})",
                        measured=y,
                    )
                elif k - self._noisy > lim.noisy_max_samples:
                    self.k = k + 1
                    return self._safe_state(
                        "sensor_lost",
                        f"sensor noisy for more than {lim.noisy_max_samples * self.ts:.2f} s",
                        measured=y,
                    )
            elif self._noisy and self._rough_count == 0:
                self._noisy = 0
                self._alarm_end("sensor_noisy", f"sensor smooth again ({y:.2f} mbar)")
            self._y_good_prev = y_good
            self._y_good = y

        u_hist = self._u_hist
        u_prev = self._u
        if not bad and not held:
            # 3. Stuck sensor: identical samples while the (delayed) command moved.
            if y == self._y_prev:
                self._same += 1
                c = u_hist[(k - lim.response_delay_samples) % _HISTORY]
                if c < self._same_cmd_lo:
                    self._same_cmd_lo = c
                if c > self._same_cmd_hi:
                    self._same_cmd_hi = c
                span = self._same_cmd_hi - self._same_cmd_lo
                if self._same + 1 >= lim.stuck_samples and span > lim.stuck_command_span_mbar:
                    self.k = k + 1
                    return self._safe_state(
                        "sensor_stuck",
                        f"{self._same + 1} identical samples ({y:.2f} mbar) while the command "
                        f"moved {span:.2f} mbar (> {lim.stuck_command_span_mbar:g})",
                        measured=y,
                        command_span=span,
                    )
            else:
                self._same = 0
                self._same_cmd_lo = math.inf
                self._same_cmd_hi = -math.inf
            self._y_prev = y
            # 4. Disconnection / occlusion from measured vs command (armed once pressurised).
            excess = u_prev - y
            if not self._armed:
                if y >= self.p_reconnect:
                    self._armed = True
                    self._event(
                        "armed",
                        "info",
                        f"pressurised (measured {y:.2f} mbar): disconnection check armed",
                    )
            elif (
                y < lim.disconnect_fraction * u_prev
                and y < lim.disconnect_target_fraction * target
                and excess > lim.disconnect_excess_mbar
            ):
                self._low += 1
                if self._low >= lim.disconnect_samples and not self._standby:
                    self._standby = True
                    self._settling = False
                    self._reconnected = 0
                    self._alarm_k = k
                    self._alarm_start(
                        "disconnection",
                        f"measured {y:.2f} mbar < {lim.disconnect_fraction:g} x command "
                        f"{u_prev:.2f} mbar, for {self._low} samples; standby at "
                        f"{self.p_standby:.2f} mbar",
                        threshold=lim.disconnect_fraction * u_prev,
                        measured=y,
                    )
            else:
                self._low = 0
            if excess > lim.occlusion_drop_mbar and y >= lim.disconnect_fraction * u_prev:
                self._high_drop += 1
                if self._high_drop >= lim.occlusion_samples:
                    self.k = k + 1
                    return self._safe_state(
                        "occlusion",
                        f"command {u_prev:.2f} mbar exceeds measured {y:.2f} mbar by more than "
                        f"{lim.occlusion_drop_mbar:g} mbar for {self._high_drop} samples",
                        threshold=lim.occlusion_drop_mbar,
                        measured=y,
                    )
            else:
                self._high_drop = 0

        # 5. Blower status.
        if self._blower_status is not None:
            status = self._blower_status()
            if status is not None:
                outlet = status.outlet_pressure
                if status.fault_bits & LATCHED_FAULTS:
                    self.k = k + 1
                    return self._safe_state(
                        "blower_fault",
                        f"blower reports {Fault.describe(status.fault_bits)}",
                        fault_bits=status.fault_bits,
                    )
                if status.age_s > lim.status_max_age_s:
                    self.k = k + 1
                    return self._safe_state(
                        "blower_fault",
                        f"blower status {status.age_s * 1e3:.1f} ms old (> "
                        f"{lim.status_max_age_s * 1e3:.0f} ms)",
                        age_s=status.age_s,
                    )
                if outlet > self.p_outlet_high:
                    self._outlet_high += 1
                    if self._outlet_high >= lim.outlet_samples or outlet > self.p_outlet_hard:
                        self.k = k + 1
                        return self._safe_state(
                            "outlet_high_pressure",
                            f"blower outlet {outlet:.2f} mbar > {self.p_outlet_high:.2f} mbar "
                            f"for {self._outlet_high} samples (hard limit "
                            f"{self.p_outlet_hard:.2f} mbar)",
                            threshold=self.p_outlet_high,
                            measured=outlet,
                        )
                else:
                    self._outlet_high = 0
                # The outlet the command should give: the blower's dead time and lag.
                c = u_hist[(k - lim.blower_delay_samples) % _HISTORY]
                expected = self._outlet_model
                expected += self._blower_alpha * (c - expected)
                self._outlet_model = expected
                if abs(outlet - expected) > lim.blower_tracking_mbar:
                    self._tracking += 1
                    if self._tracking >= lim.blower_tracking_samples:
                        self.k = k + 1
                        return self._safe_state(
                            "blower_fault",
                            f"outlet {outlet:.2f} mbar does not follow the command: expected "
                            f"{expected:.2f} mbar (> {lim.blower_tracking_mbar:g} mbar apart for "
                            f"{self._tracking} samples)",
                            measured=outlet,
                            expected=expected,
                        )
                else:
                    self._tracking = 0

        # 6. The controller. While a sample is bad, a disconnection is pending or in standby,
        # its memory is frozen; a bad sample or a disconnection also keep the integrator off.
        if self._settling:
            if not bad and abs(target - y) < lim.settle_error_mbar:
                self._settled += 1
            else:
                self._settled = 0
            if self._settled >= lim.settle_samples or k >= self._settle_deadline:
                self._settling = False
                self._event(
                    "settled",
                    "info",
                    f"after the reconnection: |error| < {lim.settle_error_mbar:g} mbar for "
                    f"{self._settled} samples"
                    if self._settled >= lim.settle_samples
                    else f"after the reconnection: not settled in {lim.settle_timeout_samples} "
                    "samples; learning anyway",
                )
        stop = (
            bool(bad)
            or self._standby
            or self._low > 0
            or self._noisy > 0
            or self._settling
            or self.learning_held is not None
        )
        if stop != self._stopped:
            self._stopped = stop
            if stop:
                reason = (
                    bad
                    or self.learning_held
                    or (
                        "disconnection"
                        if self._standby
                        else "settling after a reconnection"
                        if self._settling
                        else "noisy sensor"
                        if self._noisy
                        else "pressure far below command"
                    )
                )
                self._stop_reason = reason
                self._event("learning_stopped", "info", f"learning stopped: {reason}")
            else:
                self._event(
                    "learning_resumed", "info", f"learning resumed after: {self._stop_reason}"
                )
            action = self._freeze if stop else self._resume
            if action is not None:
                action()
        controller = self.controller
        if stop:
            if self.learning_held is None:  # frozen by an alarm, not held by the loop
                self.frozen_ticks += 1
            # no measurement, or (pending) disconnection standby: keep the integrator off too
            open_circuit = bad or self._standby or self._low > 0
            u = controller.step(target, target if open_circuit else y)
            controller.learning = False
        else:
            u = controller.step(target, y)
        if self._standby:
            if not bad and y >= self.p_reconnect:
                self._reconnected += 1
            else:
                self._reconnected = 0
            n = self.period_samples
            in_phase = n is None or (k - self._alarm_k) % n == 0
            if self._reconnected >= lim.reconnect_samples and in_phase:
                self._standby = False
                self._low = 0
                self._settling = True
                self._settled = 0
                self._settle_deadline = k + lim.settle_timeout_samples
                self._alarm_end(
                    "disconnection",
                    f"reconnected: measured {y:.2f} mbar >= {self.p_reconnect:.2f} mbar for "
                    f"{self._reconnected} samples; back to closed-loop control at the breath "
                    "phase of the alarm (memory and integrator as they were)",
                    measured=y,
                )
            else:
                u = self.p_standby
        u_hist[k % _HISTORY] = u
        self._u = u
        self.k = k + 1
        return u

    def _check_blower_off(self, k: int) -> None:
        """In the safe state: the outlet must fall; if it stays above ``blower_off_mbar`` for
        ``blower_off_samples`` after the safe state, the blower does not obey (say so, once)."""
        lim = self.limits
        status = self._blower_status()
        if status is None:
            return
        if status.outlet_pressure <= lim.blower_off_mbar:
            self._off_reported = True  # reached: nothing to say
            return
        if k - self._safe_k >= lim.blower_off_samples:
            self._off_reported = True
            self._event(
                "safe_state_not_reached",
                "fault",
                f"blower outlet still {status.outlet_pressure:.2f} mbar "
                f"{(k - self._safe_k) * self.ts * 1e3:.0f} ms after the safe state (> "
                f"{lim.blower_off_mbar:g} mbar): it does not obey; cut its power",
                measured=status.outlet_pressure,
            )

    def rearm(self) -> None:
        """Leave the safe state (an operator acknowledged it): the controller is reset and the
        alarms start afresh from the next tick."""
        k = self.k
        self.reset()
        self.k = k
        self.controller.reset()
        self._event("rearm", "info", "safe state acknowledged; controller reset")
