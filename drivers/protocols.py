"""The hardware roles the loop talks to, as :class:`typing.Protocol` classes.

A real and a virtual implementation satisfy the same protocol; the contract test suites in
``tests/`` run against both. Units: pressure in mbar, time in s.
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
class Blower(Protocol):
    """A pressure-commanded blower (the actuator)."""

    def send_command(self, pressure_setpoint: float) -> None:
        """Send one pressure set-point, mbar. Non-blocking."""

    def enter_safe_state(self, reason: str) -> None:
        """Command the safe state (blower off / outlet to ambient) and record why."""

    def status(self) -> BlowerStatus | None:
        """The latest status received, or None before the first one."""

    def close(self) -> None:
        """Release the bus (does not shut the bus itself down: the bus is the caller's)."""


@runtime_checkable
class PressureSensor(Protocol):
    """The pilot-line airway pressure sensor."""

    def read_sample(self, timeout_s: float) -> PressureSample:
        """Block until the next sample arrives; raise ``BenchTimeoutError`` after ``timeout_s``."""

    def close(self) -> None:
        """Release the port (the port object is the caller's)."""
