"""The rig: configuration (TOML) and :func:`open_rig`, the ONE place that chooses real or virtual.

A rig file names the transports and devices; everything below ``hil`` is handed open buses and
ports. Three kinds:

``embedded``
    The virtual rig in this process (python-can ``virtual`` bus + a pty pair, a rig thread): the
    default rig of ``hil run``. Ground truth of every sample is available. With ``[can]
    interface = "socketcan"``, ``channel = "vcan0"`` the embedded rig talks over vcan0 instead;
    with ``[virtual] serial = "socket"`` its sensor line is TCP on 127.0.0.1 (``socket://``),
    which, unlike a pty, does not wait for a kernel worker on a loaded machine.
``standalone``
    The virtual rig in another process (``hil bench serve``), reached over the configured bus and
    serial port exactly like hardware; it also accepts SimControl resets (lockstep needs them).
``hardware``
    A real blower and sensor. Real time only.

Example (see ``examples/rigs/``)::

    kind = "hardware"
    clock = "realtime"
    [can]
    interface = "socketcan"
    channel = "can0"
    bitrate = 500000
    [serial]
    port = "/dev/ttyUSB0"
    baudrate = 921600

    [safety]                      # hil.safety.SafetyLimits: thresholds of the safety monitor
    high_pressure_abs_mbar = 60.0

Unknown keys and wrong types are :class:`~drivers.errors.ConfigError` naming key and file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.blower import CanBlower
from drivers.blower_codec import BlowerCodec, BlowerSignals
from drivers.config import check_seed, from_mapping, load_toml
from drivers.errors import BenchError, ConfigError, DriverIOError
from drivers.sensor import SerialPressureSensor
from hil.safety import SafetyLimits
from virtual_bench.protocol import Plant, PlantTruth
from virtual_bench.rig.devices import BlowerNodeParams, SensorFaults

KINDS = ("embedded", "standalone", "hardware")
CLOCKS = ("lockstep", "realtime")
EMBEDDED = "embedded"  # what ``hil run --rig embedded`` means


@dataclass(frozen=True)
class CanConfig:
    """The CAN bus. ``interface``/``channel`` as python-can names them (``socketcan``/``vcan0``,
    ``pcan``/``PCAN_USBBUS1``, ``kvaser``/``0``, ``slcan``/``/dev/ttyACM0``, ``virtual``/any);
    ``bitrate`` in bit/s (0: leave the adapter's setting; ignored by socketcan and virtual)."""

    interface: str = "virtual"
    channel: str = "vent-rc"
    bitrate: int = 500000


@dataclass(frozen=True)
class BlowerConfig:
    """The blower on the bus.

    Attributes
    ----------
    dbc
        DBC file ("" = the one shipped in ``drivers``; relative paths are relative to the rig file).
    signals
        Message and signal names in that DBC.
    max_setpoint_mbar
        Highest set-point the bench sends, mbar.
    setpoint_gain, setpoint_offset_mbar
        Calibration, controller set-point -> blower set-point: ``gain * p + offset``.
    status_timeout_s
        Oldest blower status the loop accepts, s.
    """

    dbc: str = ""
    signals: BlowerSignals = field(default_factory=BlowerSignals)
    max_setpoint_mbar: float = 60.0
    setpoint_gain: float = 1.0
    setpoint_offset_mbar: float = 0.0
    status_timeout_s: float = 0.05


@dataclass(frozen=True)
class SerialConfig:
    """The sensor's serial line: a device path or any pyserial URL (``socket://``, ``loop://``).
    Ignored by the embedded rig (it makes its own pty)."""

    port: str = ""
    baudrate: int = 921600


@dataclass(frozen=True)
class SensorConfig:
    """Sensor calibration (``pressure = gain * raw + offset_mbar``) and the longest wait for one
    sample, s."""

    gain: float = 1.0
    offset_mbar: float = 0.0
    sample_timeout_s: float = 0.1


@dataclass(frozen=True)
class VirtualConfig:
    """The virtual rig (embedded kind): what it simulates and how its devices behave.

    ``scenario`` is a scenario name or file (see ``hil scenarios``), ``plant`` an optional
    ``package.module:factory``; ``seed`` the plant noise seed; ``priority`` the SCHED_FIFO
    priority of the rig's thread on the real-time clock (0: normal scheduling); ``serial`` the
    sensor's line: ``"pty"`` (a pseudo-terminal) or ``"socket"`` (TCP on 127.0.0.1, as a sensor
    behind a serial device server; delivery does not wait for a kernel worker thread, see
    :class:`virtual_bench.rig.EmbeddedRig`); ``threaded`` runs a lockstep rig in a thread of its
    own (default false: the loop services it after each command through the same bus and line,
    with no thread hand-off; a real-time rig always has its thread).
    """

    scenario: str = "pediatric"
    plant: str = ""
    seed: int = 0
    priority: int = 0
    serial: str = "pty"
    threaded: bool = False
    blower: BlowerNodeParams = field(default_factory=BlowerNodeParams)
    sensor_faults: SensorFaults = field(default_factory=SensorFaults)


@dataclass(frozen=True)
class RealtimeConfig:
    """Real-time loop settings (see :mod:`hil.realtime`).

    Attributes
    ----------
    priority
        SCHED_FIFO priority of the control thread, 1..99 (0: do not ask).
    cpu
        CPU to pin the control thread to (-1: do not pin).
    lock_memory
        ``mlockall`` the process (needs CAP_IPC_LOCK or a large ``ulimit -l``).
    phase_margin_s
        Deadline k is ``t(sample 0 arrived) + margin + k * Ts``: time left for the sample to be
        on the line before the loop reads it.
    switch_interval_s
        Python's thread switch interval during the run (the embedded rig shares the GIL).
    """

    priority: int = 0
    cpu: int = -1
    lock_memory: bool = False
    phase_margin_s: float = 0.0005
    switch_interval_s: float = 0.0002


@dataclass(frozen=True)
class RigConfig:
    """A whole rig file. ``kind`` is one of :data:`KINDS`, ``clock`` one of :data:`CLOCKS`."""

    kind: str = EMBEDDED
    clock: str = "lockstep"
    name: str = ""
    can: CanConfig = field(default_factory=CanConfig)
    blower: BlowerConfig = field(default_factory=BlowerConfig)
    serial: SerialConfig = field(default_factory=SerialConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    virtual: VirtualConfig = field(default_factory=VirtualConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    source: str = field(default="<defaults>", init=False, compare=False)

    def __post_init__(self) -> None:
        where = self.source
        if self.kind not in KINDS:
            raise ConfigError(
                f"unknown rig kind {self.kind!r}", where=f"{where}:kind", accepted=", ".join(KINDS)
            )
        if self.clock not in CLOCKS:
            raise ConfigError(
                f"unknown clock {self.clock!r}", where=f"{where}:clock", accepted=", ".join(CLOCKS)
            )
        if self.kind == "hardware" and self.clock == "lockstep":
            raise ConfigError(
                "real hardware cannot run in lockstep",
                where=f"{where}:clock",
                accepted='"realtime" for kind = "hardware"',
            )
        if self.kind != EMBEDDED and not self.serial.port:
            raise ConfigError(
                f"a {self.kind} rig needs a serial port",
                where=f"{where}:serial.port",
                accepted="a device path or pyserial URL",
            )
        if self.virtual.serial not in ("pty", "socket"):
            raise ConfigError(
                f"unknown serial transport {self.virtual.serial!r}",
                where=f"{where}:virtual.serial",
                accepted="pty, socket",
            )
        if not 0 <= self.realtime.priority <= 99:
            raise ConfigError(
                f"{self.realtime.priority}",
                where=f"{where}:realtime.priority",
                accepted="0 (off) or 1..99",
            )
        for name in ("status_timeout_s", "max_setpoint_mbar"):
            if not getattr(self.blower, name) > 0:
                raise ConfigError(
                    f"{getattr(self.blower, name)!r} is not > 0", where=f"{where}:blower.{name}"
                )
        if not self.sensor.sample_timeout_s > 0:
            raise ConfigError(
                f"{self.sensor.sample_timeout_s!r} is not > 0",
                where=f"{where}:sensor.sample_timeout_s",
            )
        check_seed(self.virtual.seed, where=f"{where}:virtual.seed")
        if self.kind == EMBEDDED:
            from virtual_bench.scenarios import get_scenario

            try:  # the scenario it would serve: an unknown name is an error now, not at run time
                get_scenario(self.virtual.scenario)
            except ConfigError as exc:
                raise ConfigError(
                    exc.message, where=f"{where}:virtual.scenario", accepted=exc.accepted
                ) from None


def rig_config_from_mapping(data: dict[str, Any], where: str) -> RigConfig:
    """Strictly build a :class:`RigConfig` from a TOML table (``where`` names the file)."""
    try:
        config = from_mapping(RigConfig, data, where)
    except ConfigError as exc:  # checks that ran before the source was known: name the file
        if exc.where and exc.where.startswith("<defaults>"):
            exc = ConfigError(
                exc.message, where=where + exc.where[len("<defaults>") :], accepted=exc.accepted
            )
        elif not exc.where or not exc.where.startswith(where):
            exc = ConfigError(
                exc.message, where=f"{where}:{exc.where or ''}", accepted=exc.accepted
            )
        raise exc from None
    object.__setattr__(config, "source", where)
    return config


def load_rig_config(path: str | Path) -> RigConfig:
    """Read a rig file; relative DBC paths become relative to the file."""
    path = Path(path)
    config = rig_config_from_mapping(load_toml(path), str(path))
    dbc = config.blower.dbc
    if dbc and not Path(dbc).is_absolute():
        blower = dataclasses.replace(config.blower, dbc=str((path.parent / dbc).resolve()))
        config = dataclasses.replace(config, blower=blower)
        object.__setattr__(config, "source", str(path))
    return config


def resolve_rig(spec: str | Path | RigConfig | None) -> RigConfig:
    """``None`` or ``"embedded"``: the default embedded rig; a path: that rig file."""
    if isinstance(spec, RigConfig):
        return spec
    if spec is None or str(spec) == EMBEDDED:
        return RigConfig()
    return load_rig_config(spec)


class SampleClock:
    """The loop's clock in lockstep: ``now() = k * ts`` s, where the loop sets ``k`` every tick.

    A lockstep rig answers every command before its next sample, so ages measured on this clock
    (the blower status's) count samples, not the wall time a busy host spent elsewhere.
    """

    __slots__ = ("k", "ts")

    def __init__(self, ts: float = 0.002) -> None:
        self.ts = ts  # the run's Ts: the loop sets it
        self.k = 0

    def now(self) -> float:
        return self.k * self.ts


@dataclass
class Rig:
    """An open rig: what the loop drives.

    Attributes
    ----------
    config
        The rig configuration.
    blower, sensor
        The drivers (satisfy :class:`drivers.protocols.Blower` / ``PressureSensor``).
    clock
        ``"lockstep"`` or ``"realtime"`` (the rig's and hence the loop's).
    truth
        ``truth(sequence) -> PlantTruth | None``, ground truth of the sample with that sensor
        sequence number; None on hardware and standalone rigs.
    reset
        ``reset(seed)`` restarts a virtual plant with ``seed`` and makes it send sample 0; None on
        hardware.
    virtual
        The embedded :class:`virtual_bench.rig.EmbeddedRig` (stats, fault injection), or None.
    pump
        For an embedded lockstep rig without its own thread: ``pump()`` lets it handle the
        frames sent so far (the loop calls it after each command); None otherwise.
    name
        For messages, e.g. ``"embedded"`` or ``"socketcan:vcan0 + /dev/ttyUSB0"``.
    sample_clock
        Lockstep: the :class:`SampleClock` the blower driver measures status ages on (the loop
        advances it); None in real time (the wall clock).
    """

    config: RigConfig
    blower: CanBlower
    sensor: SerialPressureSensor
    clock: str
    truth: Callable[[int], PlantTruth | None] | None = None
    reset: Callable[[int], None] | None = None
    virtual: Any = None
    pump: Callable[[], int] | None = None
    name: str = ""
    safe_state_error: Exception | None = None
    sample_clock: SampleClock | None = None
    sample_status: int = 0  # status bits of the sample the loop is on (the monitor reads them)


def open_bus(can_config: CanConfig, where: str = "can"):
    """Open the python-can bus the configuration names (DriverIOError if it cannot be opened)."""
    import can

    kwargs: dict[str, Any] = {"interface": can_config.interface, "channel": can_config.channel}
    if can_config.bitrate and can_config.interface not in ("virtual", "socketcan"):
        kwargs["bitrate"] = can_config.bitrate
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ImportError, ValueError, NotImplementedError) as exc:
        raise DriverIOError(
            f"cannot open CAN bus: {exc}", where=f"{can_config.interface}:{can_config.channel}"
        ) from exc


def open_port(url: str, baudrate: int):
    """Open a serial port or pyserial URL (DriverIOError if it cannot be opened)."""
    import serial

    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=0.005)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise DriverIOError(f"cannot open serial port: {exc}", where=url) from exc


def build_virtual_plant(virtual: VirtualConfig) -> Plant:
    """The plant of an embedded rig, from its scenario and optional factory."""
    from virtual_bench.plant import build_plant, load_plant_factory, make_plant
    from virtual_bench.scenarios import get_scenario

    scenario = get_scenario(virtual.scenario)
    factory = load_plant_factory(virtual.plant) if virtual.plant else make_plant
    return build_plant(scenario, factory)


@contextlib.contextmanager
def open_rig(config: RigConfig, *, plant: Plant | None = None) -> Iterator[Rig]:
    """Open the rig ``config`` describes; on exit the blower always gets its safe state.

    Parameters
    ----------
    config
        The rig configuration (:func:`resolve_rig` makes one from ``"embedded"`` or a file).
    plant
        For an embedded rig, the plant to serve (default: built from ``config.virtual``).

    Yields
    ------
    Rig
        Drivers over the open transports. Whatever ends the ``with`` block (normal end,
        exception, Ctrl-C), the blower is sent its safe state before the transports close; if
        that frame cannot be sent, ``rig.safe_state_error`` says why (the device watchdog then
        takes over).
    """
    with contextlib.ExitStack() as stack:
        codec = BlowerCodec(config.blower.dbc or None, config.blower.signals)
        truth = reset = virtual = None
        if config.kind == EMBEDDED:
            from virtual_bench.rig import EmbeddedRig

            if plant is None:
                plant = build_virtual_plant(config.virtual)
            # python-can's virtual bus by default; [can] may name another (socketcan vcan0).
            interface = config.can.interface
            virtual = stack.enter_context(
                EmbeddedRig(
                    plant,
                    clock=config.clock,
                    seed=config.virtual.seed,
                    codec=codec,
                    blower=config.virtual.blower,
                    sensor_faults=config.virtual.sensor_faults,
                    interface=interface,
                    channel=None if interface == "virtual" else config.can.channel,
                    priority=config.virtual.priority,
                    serial=config.virtual.serial,
                    threaded=config.virtual.threaded or config.clock == "realtime",
                )
            )
            bus_config = CanConfig(interface=interface, channel=virtual.channel, bitrate=0)
            port_url = virtual.serial_path
            name = (
                "embedded"
                if interface == "virtual"
                else f"embedded on {interface}:{virtual.channel}"
            )
        else:
            bus_config, port_url = config.can, config.serial.port
            name = f"{config.can.interface}:{config.can.channel} + {port_url}"
        bus = open_bus(bus_config)
        stack.callback(bus.shutdown)
        port = open_port(port_url, config.serial.baudrate)
        stack.callback(port.close)
        sample_clock = SampleClock() if config.clock == "lockstep" else None
        blower = CanBlower(
            bus,
            codec=codec,
            max_setpoint=config.blower.max_setpoint_mbar,
            setpoint_gain=config.blower.setpoint_gain,
            setpoint_offset=config.blower.setpoint_offset_mbar,
            status_timeout_s=config.blower.status_timeout_s,
            name=f"blower on {bus_config.interface}:{bus_config.channel}",
            clock=time.monotonic if sample_clock is None else sample_clock.now,
        )
        sensor = SerialPressureSensor(
            port,
            gain=config.sensor.gain,
            offset=config.sensor.offset_mbar,
            poll_s=0.005,
            name=f"sensor on {port_url}",
        )
        if config.clock == "realtime":
            # The real-time loop must never block in the tty layer: read in a thread of its own.
            sensor.start_reader(priority=config.realtime.priority)
        if config.kind != "hardware" and codec.sim_control_id is not None:
            import can

            def reset(seed: int) -> None:
                msg = can.Message(
                    arbitration_id=codec.sim_control_id,
                    is_extended_id=False,
                    data=codec.encode_sim_reset(seed),
                )
                try:
                    bus.send(msg, timeout=0.1)
                except (can.CanError, OSError) as exc:
                    raise DriverIOError(
                        f"cannot send SimControl: {exc}", where=blower.name
                    ) from exc

        if virtual is not None:
            truth = virtual.rig.truth_for
        rig = Rig(
            config,
            blower,
            sensor,
            config.clock,
            truth=truth,
            reset=reset,
            virtual=virtual,
            name=name,
            pump=virtual.pump if virtual is not None else None,
            sample_clock=sample_clock,
        )
        try:
            yield rig
        finally:
            if blower.safe_state_reason is None:
                try:
                    blower.enter_safe_state("rig closed")
                    if rig.pump is not None:
                        rig.pump()
                except (BenchError, OSError) as exc:
                    rig.safe_state_error = exc
            blower.close()
            sensor.close()


def describe_rig(config: RigConfig) -> dict[str, Any]:
    """Rig facts for run metadata (JSON-serialisable)."""
    return {
        "kind": config.kind,
        "clock": config.clock,
        "source": config.source,
        "can": f"{config.can.interface}:{config.can.channel}"
        if config.kind != EMBEDDED
        else "virtual (embedded)",
        "serial": config.serial.port
        if config.kind != EMBEDDED
        else f"{config.virtual.serial} (embedded)",
        "scenario": config.virtual.scenario if config.kind == EMBEDDED else None,
    }
