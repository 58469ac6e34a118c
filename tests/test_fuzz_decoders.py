"""Fuzzing the serial and CAN decoders with hypothesis: no crash (only the documented ValueError),
no hang, and what they do decode is right.

Inputs per test (``max_examples``): the pure decoders 2000 each (random bytes, and valid frames
with one bit flipped: CRC-16 and CRC-8 catch every single-bit error); the drivers over a real seam
(python-can ``virtual`` bus, ``loop://`` port) 300 each, since every example opens a bus or port.
Hypothesis's deadline (200 ms per example) and pytest-timeout catch a hang.
"""

import uuid

import can
import pytest
import serial
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.blower import CanBlower
from drivers.blower_codec import BlowerCodec
from drivers.errors import BenchTimeoutError
from drivers.sensor import SerialPressureSensor
from drivers.sensor_codec import (
    FRAME_LENGTH,
    SYNC,
    Frame,
    FrameParser,
    decode_frame,
    encode_frame,
)

pytestmark = pytest.mark.timeout(120)

PURE = settings(max_examples=2000, deadline=200, suppress_health_check=[HealthCheck.too_slow])
IO = settings(
    max_examples=300,
    deadline=1000,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
CODEC = BlowerCodec()

frames = st.builds(
    encode_frame,
    st.integers(0, 65535),
    st.integers(0, 2**32 - 1),
    st.floats(-1000, 1000, allow_nan=False),
    st.integers(0, 255),
)
garbage = st.binary(max_size=40).map(lambda b: b.replace(b"\xa5", b"\x00"))  # no sync byte


# -- serial ----------------------------------------------------------------------------------------
@PURE
@given(st.binary(max_size=40))
def test_decode_frame_on_any_bytes(data):
    try:
        frame = decode_frame(data)
    except ValueError:
        return
    assert isinstance(frame, Frame)
    assert encode_frame(*frame) == bytes(data)  # what decodes re-encodes to the same bytes


@PURE
@given(st.lists(st.binary(max_size=64), max_size=8))
def test_frame_parser_never_raises_and_returns_only_crc_valid_frames(chunks):
    parser = FrameParser()
    got = []
    for chunk in chunks:
        got += parser.feed(chunk)
    for frame in got:
        assert decode_frame(encode_frame(*frame)) == frame
    assert parser.pending_bytes < FRAME_LENGTH + 64 * 8
    assert parser.frames == len(got)


@PURE
@given(st.lists(st.tuples(garbage, frames), min_size=1, max_size=6), st.integers(1, 17))
def test_frame_parser_recovers_every_frame_after_garbage_split_anywhere(pairs, split):
    stream = b"".join(g + f for g, f in pairs)
    parser = FrameParser()
    got = []
    for i in range(0, len(stream), split):
        got += parser.feed(stream[i : i + split])
    assert got == [decode_frame(f) for _, f in pairs]
    assert parser.garbage_bytes == sum(len(g) for g, _ in pairs)


@PURE
@given(frames, st.integers(2 * 8, FRAME_LENGTH * 8 - 1))
def test_every_single_bit_error_after_the_sync_is_caught(frame, bit):
    corrupted = bytearray(frame)
    corrupted[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(ValueError):
        decode_frame(corrupted)
    assert FrameParser().feed(bytes(corrupted)) == []


@pytest.fixture
def loop_port():
    port = serial.serial_for_url("loop://", timeout=0.002)
    yield port
    port.close()


@IO
@given(st.lists(st.one_of(garbage, frames, st.binary(max_size=20)), max_size=10))
def test_serial_driver_on_any_stream_returns_samples_or_times_out(loop_port, pieces):
    loop_port.reset_input_buffer()
    sensor = SerialPressureSensor(loop_port, poll_s=0.002)
    loop_port.write(b"".join(pieces))
    n = 0
    while True:
        try:
            sample = sensor.read_sample(0.01)
        except BenchTimeoutError:
            break
        n += 1
        assert sample.pressure == sample.pressure  # a decoded frame never gives NaN
        assert n <= len(pieces) * 2
    assert sensor.stats.samples == n
    assert sensor.stats.timeouts == 1


# -- CAN -------------------------------------------------------------------------------------------
@PURE
@given(st.binary(max_size=12))
def test_decode_status_on_any_bytes(data):
    try:
        status = CODEC.decode_status(data)
    except ValueError:
        assert len(data) != CODEC.status_length
        return
    assert len(data) == CODEC.status_length
    assert status.outlet_pressure == status.outlet_pressure
    assert 0 <= status.fault_bits <= 255 and 0 <= status.counter < 16


@PURE
@given(st.binary(max_size=12))
def test_decode_command_on_any_bytes(data):
    try:
        command = CODEC.decode_command(data)
    except ValueError:
        assert len(data) != CODEC.command_length
        return
    assert command.setpoint == command.setpoint and isinstance(command.checksum_ok, bool)


@PURE
@given(
    st.one_of(st.floats(-10, 300), st.just(float("nan"))),
    st.integers(-5, 20),
    st.integers(-100, 100),
)
def test_encode_command_never_fails_and_round_trips_in_range(setpoint, mode, counter):
    data = CODEC.encode_command(setpoint, mode % 16, counter)
    cmd = CODEC.decode_command(data)
    assert cmd.checksum_ok and cmd.counter == counter % 16
    assert CODEC.setpoint_min <= cmd.setpoint <= CODEC.setpoint_max


@PURE
@given(
    st.floats(0, 600, allow_nan=False),
    st.integers(0, 60000),
    st.integers(0, 255),
    st.integers(0, 15),
    st.integers(0, 63),
)
def test_every_single_bit_error_in_a_status_frame_is_caught(outlet, speed, bits, counter, bit):
    data = bytearray(CODEC.encode_status(outlet, speed, bits, 1, counter))
    assert CODEC.decode_status(bytes(data)).checksum_ok
    data[bit // 8] ^= 1 << (bit % 8)
    assert not CODEC.decode_status(bytes(data)).checksum_ok


can_frames = st.builds(
    dict,
    arbitration_id=st.one_of(st.just(CODEC.status_id), st.integers(0, 0x7FF)),
    data=st.binary(max_size=8),
    is_remote_frame=st.booleans(),
    is_error_frame=st.booleans(),
)


@pytest.fixture(scope="module")
def bus_pair():
    channel = f"fuzz-{uuid.uuid4()}"
    host = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    yield host, peer
    host.shutdown()
    peer.shutdown()


@IO
@given(st.lists(can_frames, max_size=12))
def test_can_driver_counts_any_frames_and_never_raises(bus_pair, msgs):
    host, peer = bus_pair
    while host.recv(timeout=0) is not None:  # drain what a previous example left
        pass
    blower = CanBlower(host, codec=CODEC)
    for m in msgs:
        if m["is_remote_frame"]:
            m = {**m, "data": b""}
        peer.send(can.Message(is_extended_id=False, dlc=len(m["data"]), **m))
    received = 0
    for _ in range(3):  # the virtual bus delivers from another thread's queue
        received += blower.poll()
    s = blower.stats
    handled = (
        s.status_frames + s.checksum_errors + s.malformed_frames + s.unknown_frames + s.error_frames
    )
    assert received == s.status_frames
    assert handled <= len(msgs)
    status = blower.status()
    assert status is None or status.outlet_pressure == status.outlet_pressure


def test_sync_constant_is_what_the_garbage_strategy_avoids():
    assert SYNC[:1] == b"\xa5"
