"""SocketCAN smoke tests on a real kernel ``vcan0``: python-can and the project's DBC on the wire.

These run only where ``vcan0`` exists: inside the virtme-ng guest that ``.ci/vcan/run-in-guest.sh``
boots (the host kernel has no SocketCAN). Everywhere else they skip, saying why.

What a user relies on here: two independent sockets on one vcan interface see each other's frames,
in order and byte-exact, but not their own; the kernel's receive filters drop what they were told
to drop; and a frame built from ``drivers/blower.dbc`` crosses the kernel and decodes back to the
values it was built from.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

can = pytest.importorskip("can")
cantools = pytest.importorskip("cantools")

CHANNEL = "vcan0"
DBC_PATH = Path(__file__).resolve().parents[2] / "drivers" / "blower.dbc"
# Under software emulation (TCG) a frame takes milliseconds, not microseconds, to come round.
RECV_TIMEOUT_S = 2.0

pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(
        not Path(f"/sys/class/net/{CHANNEL}").exists(),
        reason=f"no {CHANNEL}: run inside the guest, .ci/vcan/run-in-guest.sh",
    ),
]


@pytest.fixture
def bus_pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    a = can.Bus(interface="socketcan", channel=CHANNEL)
    try:
        b = can.Bus(interface="socketcan", channel=CHANNEL)
        try:
            yield a, b
        finally:
            b.shutdown()
    finally:
        a.shutdown()


def _drain(bus: can.BusABC) -> list[can.Message]:
    frames = []
    while (msg := bus.recv(0.05)) is not None:
        frames.append(msg)
    return frames


def crc8_sae_j1850_bitwise(data: bytes) -> int:
    """CRC-8/SAE-J1850 bit by bit (poly 0x1D, init 0xFF, xorout 0xFF): independent of the codec."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_crc_reference_check_value() -> None:
    # The catalogued check value of CRC-8/SAE-J1850 over ASCII "123456789".
    assert crc8_sae_j1850_bitwise(b"123456789") == 0x4B


def test_frames_cross_both_ways_in_order_and_not_back_to_sender(bus_pair) -> None:
    a, b = bus_pair
    n = 40
    for i in range(n):
        a.send(
            can.Message(
                arbitration_id=0x100,
                data=bytes([i, 0xA5, 0, 0, 0, 0, 0, i ^ 0xFF]),
                is_extended_id=False,
            )
        )
    got_b = [b.recv(RECV_TIMEOUT_S) for _ in range(n)]
    assert all(m is not None for m in got_b)
    assert [m.arbitration_id for m in got_b] == [0x100] * n
    assert [bytes(m.data) for m in got_b] == [
        bytes([i, 0xA5, 0, 0, 0, 0, 0, i ^ 0xFF]) for i in range(n)
    ]
    assert all(m.channel == CHANNEL and not m.is_extended_id for m in got_b)

    for i in range(n):
        b.send(can.Message(arbitration_id=0x101, data=bytes([i, 1, 2, 3]), is_extended_id=False))
    got_a = [a.recv(RECV_TIMEOUT_S) for _ in range(n)]
    assert [(m.arbitration_id, bytes(m.data)) for m in got_a] == [
        (0x101, bytes([i, 1, 2, 3])) for i in range(n)
    ]
    # Own frames are not looped back by default: each side saw only the other's frames.
    assert _drain(a) == []
    assert _drain(b) == []


def test_kernel_receive_filter_drops_other_ids(bus_pair) -> None:
    a, _ = bus_pair
    # python-can frames are extended (29-bit) unless told otherwise; the DBC's ids are standard.
    only_status = can.Bus(
        interface="socketcan",
        channel=CHANNEL,
        can_filters=[{"can_id": 0x101, "can_mask": 0x7FF, "extended": False}],
    )
    try:
        for i in range(10):
            frame_id = 0x100 if i % 2 else 0x101
            a.send(can.Message(arbitration_id=frame_id, data=bytes([i]), is_extended_id=False))
        # Same id value, 29-bit: a standard-id filter must not let it through.
        a.send(can.Message(arbitration_id=0x101, data=bytes([99]), is_extended_id=True))
        got = _drain(only_status)
    finally:
        only_status.shutdown()
    assert [(m.arbitration_id, m.is_extended_id, m.data[0]) for m in got] == [
        (0x101, False, i) for i in range(0, 10, 2)
    ]


def test_blower_dbc_frames_decode_after_crossing_the_kernel(bus_pair) -> None:
    if not DBC_PATH.exists():
        pytest.skip(f"{DBC_PATH} not in the tree")
    db = cantools.database.load_file(DBC_PATH)
    command = db.get_message_by_name("BlowerCommand")
    status = db.get_message_by_name("BlowerStatus")
    a, b = bus_pair

    sent = []
    for counter, setpoint in enumerate([0.0, 5.25, 19.9999, 35.0, 200.0]):
        values = {"PressureSetpoint": setpoint, "Mode": 1, "AliveCounter": counter, "Checksum": 0}
        raw = bytearray(command.encode(values))
        raw[7] = crc8_sae_j1850_bitwise(bytes(raw[:7]))
        a.send(can.Message(arbitration_id=command.frame_id, data=bytes(raw), is_extended_id=False))
        sent.append(values)
    for values in sent:
        msg = b.recv(RECV_TIMEOUT_S)
        assert msg is not None and msg.arbitration_id == command.frame_id == 0x100
        assert msg.data[7] == crc8_sae_j1850_bitwise(bytes(msg.data[:7]))
        decoded = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
        # 24-bit set-point at 0.0001 mbar/bit: the round trip is exact to half a bit.
        assert decoded["PressureSetpoint"] == pytest.approx(values["PressureSetpoint"], abs=5e-5)
        assert (decoded["Mode"], decoded["AliveCounter"]) == (1, values["AliveCounter"])

    reply = {"OutletPressure": 12.34, "Speed": 31000, "FaultBits": 0x20, "Mode": 0}
    raw = bytearray(status.encode({**reply, "AliveCounter": 9, "Checksum": 0}))
    raw[7] = crc8_sae_j1850_bitwise(bytes(raw[:7]))
    b.send(can.Message(arbitration_id=status.frame_id, data=bytes(raw), is_extended_id=False))
    msg = a.recv(RECV_TIMEOUT_S)
    assert msg is not None and msg.arbitration_id == 0x101
    decoded = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
    assert decoded["OutletPressure"] == pytest.approx(12.34, abs=0.005)
    assert (decoded["Speed"], decoded["FaultBits"], decoded["Mode"], decoded["AliveCounter"]) == (
        31000,
        0x20,
        0,
        9,
    )
