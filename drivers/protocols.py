"""The hardware roles the loop talks to, as :class:`typing.Protocol` classes, and the values
they report.

:class:`Blower` and :class:`PressureSensor` list exactly what ``hil`` uses of a driver: the rig
loop (:mod:`hil.rig_loop`), the rig that opens and closes the drivers and starts a run
(:mod:`hil.rig`), and the safety monitor (the blower's :meth:`Blower.status`). The drivers
(:class:`drivers.blower.CanBlower`, :class:`drivers.sensor.SerialPressureSensor`) satisfy them
whatever is behind the wire, a real device or the virtual rig; the contract suites in
``tests/contract/`` run them against both, and ``tests/test_rig_shape.py`` checks that the
drivers have every member with the same signature and that a run uses no other. Units:
pressure in mbar, time in s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable


@dataclass(frozen=True, slots=True)
class BlowerStatus:
    """The latest status reported by the blower.

    Attributes
    ----------
    outlet_pressure
        Blower outlet pressure, mbar.
    speed_rpm
        Impeller speed, rpm.
    fault_bits
        Device fault flags (0 = healthy); meaning given in the DBC file.
    counter
        Alive counter of the status frame.
    age_s
        Time since this status arrived, s (monotonic clock of the host).
    """

    outlet_pressure: float
    speed_rpm: float
    fault_bits: int
    counter: int
    age_s: float


@dataclass(frozen=True, slots=True)
class PressureSample:
    """One pilot-line pressure sample.

    Attributes
    ----------
    pressure
        Measured airway pressure, mbar.
    sequence
        Sequence number from the frame (wraps, see the codec).
    device_time_s
        Sensor's own timestamp, s.
    status
        Sensor status bits (0 = healthy).
    """

    pressure: float
    sequence: int
    device_time_s: float
    status: int


@runtime_checkable
class LinkStats(Protocol):
    """Counters of one link (frames, errors), since the driver was created."""

    def as_dict(self) -> dict[str, int]:
        """The counters by name (JSON-serialisable), for the run's ``link_stats`` event."""
        ...


@runtime_checkable
class Blower(Protocol):
    """A pressure-commanded blower (the actuator).

    Attributes
    ----------
    name
        For messages (e.g. ``"blower on socketcan:can0"``).
    stats
        Counters of the link.
    safe_state_reason
        Why the blower was last sent its safe state, or None while it is armed.
    """

    name: str
    stats: LinkStats
    safe_state_reason: str | None

    def send_command(self, pressure_setpoint: float) -> None:
        """Send one pressure set-point, mbar. Non-blocking."""
        ...

    def poll(self) -> int:
        """Drain the frames received so far, without blocking; how many valid status frames
        arrived."""
        ...

    def status(self) -> BlowerStatus | None:
        """The latest status received (its age on the driver's clock), or None before the
        first one. The safety monitor's source of blower status."""
        ...

    def wait_status(self, timeout_s: float) -> BlowerStatus:
        """Block until a status arrives; ``BenchTimeoutError`` after ``timeout_s``."""
        ...

    def clear_faults(self) -> None:
        """Acknowledge the device's latched faults and re-arm the driver after a safe state."""
        ...

    def enter_safe_state(self, reason: str) -> None:
        """Command the safe state (blower off / outlet to ambient) and record why."""
        ...

    def close(self) -> None:
        """Release the bus (does not shut the bus itself down: the bus is the caller's)."""
        ...


@runtime_checkable
class PressureSensor(Protocol):
    """The pilot-line airway pressure sensor.

    Attributes
    ----------
    name
        For messages (e.g. ``"sensor on /dev/ttyUSB0"``).
    stats
        Counters of the link.
    reader_notes
        What the sensor's reader thread could and could not set up (empty without one).
    """

    name: str
    stats: LinkStats
    reader_notes: list[str]

    def read_sample(self, timeout_s: float) -> PressureSample:
        """Block until the next sample arrives; raise ``BenchTimeoutError`` after ``timeout_s``."""
        ...

    def poll_sample(self, timeout_s: float) -> PressureSample | None:
        """The next sample if one arrives within ``timeout_s``, else None (the real-time
        loop's read: it holds the last measurement instead of waiting longer)."""
        ...

    def flush(self) -> None:
        """Drop every byte and sample received so far (a run starts on fresh samples)."""
        ...

    def restart_sequence(self) -> None:
        """Forget the last sequence number (the device restarted its stream, after a reset)
        without discarding what was received."""
        ...

    def close(self) -> None:
        """Release the port (the port object is the caller's)."""
        ...
