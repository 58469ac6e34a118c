"""CanBlower on python-can's virtual bus, against a scripted peer that plays the blower."""

from __future__ import annotations

import uuid

import can
import pytest

from drivers.blower import CanBlower
from drivers.blower_codec import BlowerCodec, Fault, Mode
from drivers.errors import BenchTimeoutError, DriverIOError, SafetyFault

pytestmark = pytest.mark.timeout(20)


@pytest.fixture
def buses():
    channel = f"test-{uuid.uuid4()}"
    host = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    yield host, peer
    host.shutdown()
    peer.shutdown()


@pytest.fixture(scope="module")
def codec():
    return BlowerCodec()


def status_msg(codec, counter, fault_bits=0, outlet=10.0, data=None):
    return can.Message(
        arbitration_id=codec.status_id,
        is_extended_id=False,
        data=data
        if data is not None
        else codec.encode_status(outlet, 20000, fault_bits, 1, counter),
    )


def test_commands_go_out_clamped_with_counter_and_checksum(buses, codec):
    host, peer = buses
    blower = CanBlower(host, max_setpoint=40.0, setpoint_gain=1.0, setpoint_offset=0.5)
    for p in (10.0, -5.0, 100.0):
        blower.send_command(p)
    got = [codec.decode_command(peer.recv(1.0).data) for _ in range(3)]
    assert [c.setpoint for c in got] == pytest.approx([10.5, 0.0, 40.0])
    assert [c.counter for c in got] == [0, 1, 2]
    assert all(c.checksum_ok and c.mode == Mode.PRESSURE for c in got)
    assert blower.stats.commands_sent == 3


def test_status_bookkeeping_counts_every_kind_of_bad_frame(buses, codec):
    host, peer = buses
    blower = CanBlower(host)
    assert blower.status() is None
    bad_crc = bytearray(codec.encode_status(10.0, 20000, 0, 1, 1))
    bad_crc[7] ^= 0xFF
    for msg in (
        status_msg(codec, 0),
        status_msg(codec, 1, data=bytes(bad_crc)),
        status_msg(codec, 3),  # 1 (bad) and 2 missing
        status_msg(codec, 3),  # repeat
        can.Message(arbitration_id=0x555, data=b"\x01"),  # unknown
        can.Message(arbitration_id=codec.status_id, is_extended_id=False, data=b"\x00\x01"),
        can.Message(is_error_frame=True),
        status_msg(codec, 4, outlet=22.5),
    ):
        peer.send(msg)
    status = blower.status()
    s = blower.stats
    assert status.outlet_pressure == pytest.approx(22.5) and status.counter == 4
    assert (s.status_frames, s.checksum_errors, s.counter_gaps, s.counter_repeats) == (4, 1, 2, 1)
    assert (s.unknown_frames, s.malformed_frames, s.error_frames) == (1, 1, 1)
    assert status.age_s < 0.5
    assert blower.check().counter == 4


def test_check_raises_on_stale_status_and_latched_faults(buses, codec):
    host, peer = buses
    blower = CanBlower(host, status_timeout_s=0.02)
    with pytest.raises(BenchTimeoutError, match="never"):
        blower.check()
    with pytest.raises(BenchTimeoutError, match="no blower status"):
        blower.wait_status(0.05)
    peer.send(status_msg(codec, 0, fault_bits=Fault.WATCHDOG | Fault.SAFE_STATE))
    assert blower.wait_status(1.0).fault_bits & Fault.WATCHDOG
    with pytest.raises(SafetyFault, match="watchdog"):
        blower.check()


def test_safe_state_latches_until_cleared(buses, codec):
    host, peer = buses
    blower = CanBlower(host)
    blower.enter_safe_state("test over")
    off = codec.decode_command(peer.recv(1.0).data)
    assert (off.mode, off.setpoint) == (Mode.OFF, 0.0)
    with pytest.raises(SafetyFault, match="test over"):
        blower.send_command(5.0)
    blower.clear_faults()
    assert codec.decode_command(peer.recv(1.0).data).mode == Mode.CLEAR_FAULTS
    blower.send_command(5.0)
    assert codec.decode_command(peer.recv(1.0).data).setpoint == pytest.approx(5.0)


def test_a_vanished_bus_is_a_driver_error(buses):
    host, _ = buses
    blower = CanBlower(host, name="virtual:test")
    host.shutdown()
    with pytest.raises(DriverIOError, match="virtual:test"):
        blower.send_command(1.0)
