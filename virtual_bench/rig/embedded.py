"""The embedded rig: the virtual rig in this process, on python-can's ``virtual`` bus (or any
other python-can interface, e.g. socketcan ``vcan0``) and a pseudo-terminal pair: the default rig
of ``hil run``.
"""

from __future__ import annotations

import os
import uuid

import can

from drivers.blower_codec import BlowerCodec
from drivers.errors import DriverIOError
from virtual_bench.protocol import Plant
from virtual_bench.rig.devices import BlowerNodeParams, SensorFaults
from virtual_bench.rig.rig import Clock, VirtualRig, open_pty_pair


class EmbeddedRig:
    """Context manager: a running :class:`VirtualRig` on a private virtual CAN channel and a pty.

    The host opens its ends with ``can.Bus(interface="virtual", channel=rig.channel)`` and
    ``serial.serial_for_url(rig.serial_path)``, exactly as it would open hardware.

    Parameters are those of :class:`VirtualRig`, plus the rig's bus: ``interface`` (python-can
    name, default ``"virtual"``) and ``channel`` (for ``virtual`` a fresh unique name by default,
    so that rigs in one process never hear each other).
    """

    def __init__(
        self,
        plant: Plant,
        *,
        clock: Clock = "lockstep",
        seed: int = 0,
        codec: BlowerCodec | None = None,
        blower: BlowerNodeParams | None = None,
        sensor_faults: SensorFaults | None = None,
        interface: str = "virtual",
        channel: str | None = None,
        priority: int = 0,
    ) -> None:
        if channel is None:
            if interface != "virtual":
                raise ValueError(f"interface {interface!r} needs a channel")
            channel = f"vent-rc-{uuid.uuid4().hex[:12]}"
        self.interface = interface
        self.channel = channel
        self._kwargs = dict(
            clock=clock,
            seed=seed,
            codec=codec,
            blower=blower,
            sensor_faults=sensor_faults,
            priority=priority,
        )
        self.plant = plant
        self.rig: VirtualRig | None = None
        self.serial_path = ""
        self._bus: can.BusABC | None = None
        self._master = self._slave = -1

    def __enter__(self) -> EmbeddedRig:
        try:
            self._bus = can.Bus(interface=self.interface, channel=self.channel)
        except (can.CanError, OSError, ImportError, ValueError) as exc:
            raise DriverIOError(
                f"cannot open the rig's CAN bus: {exc}", where=f"{self.interface}:{self.channel}"
            ) from exc
        self._master, self._slave, self.serial_path = open_pty_pair()
        try:
            self.rig = VirtualRig(self.plant, self._bus, self._master, **self._kwargs).start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the rig thread, then release the bus and both pty ends."""
        if self.rig is not None:
            self.rig.stop()
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
        self.vanish_sensor()
        if self._slave >= 0:
            os.close(self._slave)
            self._slave = -1

    def inject_serial(self, data: bytes) -> None:
        """Put raw bytes on the sensor line (between the rig's frames): garbage, forged frames."""
        if self._master >= 0:
            os.write(self._master, data)

    def vanish_sensor(self) -> None:
        """Close the sensor's end of the line (stops the rig first): the host's port fails, as
        when a USB-serial adapter is unplugged."""
        if self._master >= 0:
            if self.rig is not None:
                self.rig.stop()
            os.close(self._master)
            self._master = -1
            if self._slave >= 0:
                os.close(self._slave)
                self._slave = -1

    def vanish_bus(self) -> None:
        """Shut the rig's end of the CAN bus down: the blower falls silent."""
        if self.rig is not None:
            self.rig.stop()
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
