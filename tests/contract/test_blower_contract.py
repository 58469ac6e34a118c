"""Contract of a CAN blower (``drivers.protocols.Blower``), run against every rig in
``conftest.py``: commands reach the outlet, status flows, the safe state and the device-side
watchdog work, bad frames are counted and survive, a vanished bus is an error and not a hang."""

from __future__ import annotations

import time

import can
import pytest
from contract_rigs import WAIT_S

from drivers.blower_codec import Fault, Mode
from drivers.errors import BenchTimeoutError, DriverIOError, SafetyFault
from drivers.protocols import Blower

pytestmark = pytest.mark.timeout(60)


def drive(blower, setpoint: float, seconds: float) -> None:
    """Send ``setpoint`` every 2 ms (absolute deadlines) for ``seconds``, reading the status
    stream as the loop does."""
    start = time.monotonic()
    k = 0
    while time.monotonic() - start < seconds:
        blower.send_command(setpoint)
        blower.poll()
        k += 1
        delay = start + k * 0.002 - time.monotonic()
        if delay > 0:
            time.sleep(delay)


def wait_for(blower, predicate, seconds: float = WAIT_S, keep_sending: float | None = None):
    """Poll the status until ``predicate`` holds; with ``keep_sending`` (mbar) keep commanding
    meanwhile, so the device watchdog cannot trip however slow the machine is."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if keep_sending is not None:
            blower.send_command(keep_sending)
        status = blower.status()
        if status is not None and predicate(status):
            return status
        time.sleep(0.002)
    raise AssertionError(f"blower status never satisfied the condition; last {blower.status()}")


# Status frames the virtual rig may send between its count being read and the driver's poll, or
# have counted but not yet delivered (vcan: the kernel's softirq), at each of the two readings.
IN_FLIGHT_FRAMES = 5


def test_status_flows_and_the_setpoint_reaches_the_outlet(contract_rig):
    blower = contract_rig.blower
    assert isinstance(blower, Blower)
    assert blower.wait_status(WAIT_S).counter >= 0
    virtual = contract_rig.virtual
    sent = (lambda: virtual.rig.stats.status_sent) if virtual is not None else None
    if sent is not None:  # everything the rig had sent before this poll is read by it
        sent_0 = sent()
        blower.poll()
        received_0 = blower.stats.status_frames
    start = time.monotonic()
    drive(blower, 15.0, 0.4)
    status = wait_for(blower, lambda s: s.outlet_pressure > 10.0)
    assert status.fault_bits & Fault.SAFE_STATE == 0
    if sent is not None:
        # The rig sends one status per tick of its own clock: ~200 in 0.4 s at 500 Hz, but as
        # few as 19 under software emulation, where the rig's thread is slower than its clock.
        # What it did send must all arrive: the driver counts every frame the rig counted
        # between the two readings, less those in flight at each reading.
        sent_1 = sent()
        blower.poll()
        rig_sent = sent_1 - sent_0
        received = blower.stats.status_frames - received_0
        assert rig_sent >= 1, "the rig sent no status while commanded"
        assert received >= rig_sent - 2 * IN_FLIGHT_FRAMES, (received, rig_sent)
    else:  # hardware streams on its own clock at full rate: ~200 frames in 0.4 s at 500 Hz
        elapsed = time.monotonic() - start
        assert blower.stats.status_frames > 0.25 * elapsed / 0.002
    assert blower.stats.checksum_errors == 0


def test_safe_state_turns_the_outlet_off_and_latches_the_driver(contract_rig):
    blower = contract_rig.blower
    drive(blower, 15.0, 0.2)
    blower.enter_safe_state("contract test")
    status = wait_for(blower, lambda s: s.fault_bits & Fault.SAFE_STATE)
    assert status is not None
    wait_for(blower, lambda s: s.outlet_pressure < 5.0)
    with pytest.raises(SafetyFault, match="contract test"):
        blower.send_command(10.0)


def test_device_watchdog_trips_when_commands_stop_and_clears_on_request(contract_rig):
    blower = contract_rig.blower
    drive(blower, 10.0, 0.2)
    # no more commands: the device must fault itself (watchdog) and go safe
    status = wait_for(blower, lambda s: s.fault_bits & Fault.WATCHDOG, WAIT_S + 1.0)
    assert status.fault_bits & Fault.SAFE_STATE
    with pytest.raises(SafetyFault, match="watchdog"):
        blower.check()
    blower.clear_faults()
    wait_for(blower, lambda s: not s.fault_bits & Fault.WATCHDOG)
    drive(blower, 10.0, 0.2)
    assert blower.check().mode == Mode.PRESSURE


def test_unknown_malformed_and_error_frames_are_counted_and_survived(contract_rig):
    blower = contract_rig.blower
    injector = contract_rig.injector()
    codec = blower.codec
    blower.wait_status(WAIT_S)
    frames = [
        can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x01\x02"),
        can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\x00"),
        can.Message(arbitration_id=codec.status_id, is_extended_id=False, data=b"\x01\x02\x03"),
        can.Message(arbitration_id=codec.status_id, is_extended_id=False, data=bytes(8)),  # bad CRC
    ]
    for msg in frames:
        injector.send(msg)
    try:
        injector.send(can.Message(is_error_frame=True, arbitration_id=0x4, data=bytes(8)))
        error_frame_sent = True
    except (can.CanError, OSError):
        error_frame_sent = False  # an interface may refuse to transmit error frames
    drive(blower, 8.0, 0.2)
    s = blower.stats
    assert s.unknown_frames >= 2
    assert s.malformed_frames >= 1
    assert s.checksum_errors >= 1
    if error_frame_sent and contract_rig.can_interface == "virtual":
        assert s.error_frames >= 1
    assert blower.check().mode == Mode.PRESSURE  # still in control


def test_commands_with_bad_checksums_are_refused_by_the_device(contract_rig):
    blower = contract_rig.blower
    injector = contract_rig.injector()
    codec = blower.codec
    drive(blower, 12.0, 0.1)
    bad = bytearray(codec.encode_command(40.0, Mode.PRESSURE, 7))
    bad[7] ^= 0x5A
    injector.send(can.Message(arbitration_id=codec.command_id, is_extended_id=False, data=bad))
    wait_for(blower, lambda _: blower.fault_history & Fault.COMMAND_CHECKSUM, keep_sending=12.0)
    node = contract_rig.virtual.rig.node
    assert node.setpoint == pytest.approx(12.0, abs=1e-3)  # the forged 40 mbar was not applied
    assert node.commands_rejected >= 1


def test_a_silent_blower_is_a_timeout(contract_rig):
    contract_rig.require_virtual()
    blower = contract_rig.blower
    blower.wait_status(WAIT_S)
    contract_rig.virtual.vanish_bus()  # the device end goes away: no more status
    blower.status_timeout_s = 0.05
    time.sleep(0.1)
    with pytest.raises(BenchTimeoutError, match="stale"):
        blower.check()


def test_a_vanishing_bus_is_a_driver_error_not_a_hang(contract_rig):
    blower = contract_rig.blower
    blower.wait_status(WAIT_S)
    blower.bus.shutdown()
    with pytest.raises(DriverIOError):
        blower.send_command(5.0)
