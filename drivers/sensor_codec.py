"""Pure codec for the pilot-line pressure sensor's serial frame (no I/O).

Frame, 16 bytes, every field little-endian::

    offset size field
    0      2    sync        0xA5 0x5A
    2      1    version     1
    3      2    sequence    uint16, +1 per sample, wraps 65535 -> 0
    5      4    timestamp   uint32, sensor clock in microseconds, wraps after ~71.6 min
    9      4    pressure    int32, 0.0001 mbar per bit (range +-214 748 mbar)
    13     1    status      uint8, :class:`SensorStatus` bits (0 = healthy)
    14     2    crc         CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over bytes 2..13

The CRC is :func:`binascii.crc_hqx` with initial value 0xFFFF; its check value over ASCII
``"123456789"`` is 0x29B1. At 500 samples/s a frame stream is 8000 bytes/s: a real serial line
needs at least 115200 baud (72 % busy, 1.4 ms per frame on the wire); 460800 or 921600 is better.

:class:`FrameParser` turns an arbitrary byte stream (split anywhere, with garbage between frames)
back into frames: it skips to the next sync word, checks version and CRC, and on a bad frame
drops only the first sync byte and searches again, so a sync pattern inside garbage or inside a
frame cannot make it lose the frames that follow.
"""

from __future__ import annotations

import binascii
import enum
import struct
from typing import NamedTuple

SYNC = b"\xa5\x5a"
VERSION = 1
FRAME_LENGTH = 16
PRESSURE_RESOLUTION = 1e-4  # mbar per bit
SEQUENCE_MODULO = 1 << 16
TIMESTAMP_MODULO = 1 << 32  # microseconds

_BODY = struct.Struct("<BHIiB")  # version, sequence, timestamp_us, pressure_raw, status
_CRC = struct.Struct("<H")
_PRESSURE_MIN = -(2**31) * PRESSURE_RESOLUTION
_PRESSURE_MAX = (2**31 - 1) * PRESSURE_RESOLUTION


class SensorStatus(enum.IntFlag):
    """Status bits of a sensor frame."""

    SENSOR_FAULT = 0x01  # transducer or ADC fault: the pressure is not valid
    OVER_RANGE = 0x02  # pressure outside the transducer's range (value clipped)
    STALE = 0x04  # no new conversion since the previous frame (value repeated)
    CALIBRATION_INVALID = 0x08  # the sensor lost its calibration


class Frame(NamedTuple):
    """A decoded sensor frame."""

    sequence: int
    timestamp_us: int
    pressure: float  # mbar
    status: int


def crc16_ccitt(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF, no reflection, no xorout)."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(sequence: int, timestamp_us: int, pressure: float, status: int = 0) -> bytes:
    """The 16 bytes of one frame.

    ``sequence`` and ``timestamp_us`` are taken modulo their ranges; ``pressure`` (mbar) is
    rounded to 0.0001 mbar and clipped to the int32 range (setting ``OVER_RANGE`` if clipped).
    """
    if pressure != pressure:  # NaN: no valid value
        raw, status = 0, status | SensorStatus.SENSOR_FAULT
    elif pressure <= _PRESSURE_MIN or pressure >= _PRESSURE_MAX:
        raw = -(2**31) if pressure < 0 else 2**31 - 1
        status |= SensorStatus.OVER_RANGE
    else:
        raw = round(pressure / PRESSURE_RESOLUTION)
    body = _BODY.pack(
        VERSION,
        sequence % SEQUENCE_MODULO,
        timestamp_us % TIMESTAMP_MODULO,
        raw,
        int(status) & 0xFF,
    )
    return SYNC + body + _CRC.pack(crc16_ccitt(body))


def decode_frame(data: bytes | bytearray | memoryview) -> Frame:
    """Decode exactly one frame; raises ``ValueError`` naming what is wrong."""
    if len(data) != FRAME_LENGTH:
        raise ValueError(f"a frame is {FRAME_LENGTH} bytes, got {len(data)}")
    if bytes(data[:2]) != SYNC:
        raise ValueError(f"bad sync {bytes(data[:2]).hex()} (expected a55a)")
    body = bytes(data[2:14])
    (crc,) = _CRC.unpack_from(data, 14)
    if crc16_ccitt(body) != crc:
        raise ValueError(f"CRC mismatch: frame says {crc:#06x}, computed {crc16_ccitt(body):#06x}")
    version, sequence, timestamp_us, raw, status = _BODY.unpack(body)
    if version != VERSION:
        raise ValueError(f"frame version {version} (this codec reads version {VERSION})")
    return Frame(sequence, timestamp_us, raw * PRESSURE_RESOLUTION, status)


def sequence_delta(previous: int, current: int) -> int:
    """Signed distance from ``previous`` to ``current`` sequence number, in (-32768, 32768].

    1 is the next sample, 0 a duplicate, > 1 means ``delta - 1`` samples were lost, < 0 is a
    sample older than the previous one (out of order).
    """
    delta = (current - previous) % SEQUENCE_MODULO
    return delta - SEQUENCE_MODULO if delta > SEQUENCE_MODULO // 2 else delta


class FrameParser:
    """Incremental frame parser over a byte stream (pure: hand it bytes, take frames).

    Attributes
    ----------
    garbage_bytes
        Bytes skipped that were not part of a valid frame.
    crc_errors
        Candidate frames (sync found, 16 bytes) whose CRC or version was wrong.
    resyncs
        Times the parser had to search for a sync word past bytes it could not use.
    frames
        Valid frames decoded.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.garbage_bytes = 0
        self.crc_errors = 0
        self.resyncs = 0
        self.frames = 0

    @property
    def pending_bytes(self) -> int:
        """Bytes held that do not yet make a whole frame."""
        return len(self._buffer)

    def bytes_needed(self) -> int:
        """How many more bytes could complete the frame at the head of the buffer (>= 1)."""
        return max(1, FRAME_LENGTH - len(self._buffer))

    def clear(self) -> None:
        """Drop buffered bytes (after a port flush)."""
        self._buffer.clear()

    def feed(self, data: bytes | bytearray) -> list[Frame]:
        """Add ``data`` and return the frames completed by it, in stream order."""
        buf = self._buffer
        buf += data
        frames: list[Frame] = []
        while True:
            start = buf.find(SYNC)
            if start < 0:
                # Keep a trailing first sync byte: the second may be in the next read.
                keep = 1 if buf[-1:] == SYNC[:1] else 0
                skipped = len(buf) - keep
                if skipped:
                    self.garbage_bytes += skipped
                    self.resyncs += 1
                    del buf[:skipped]
                return frames
            if start:
                self.garbage_bytes += start
                self.resyncs += 1
                del buf[:start]
            if len(buf) < FRAME_LENGTH:
                return frames
            body = bytes(buf[2:14])
            (crc,) = _CRC.unpack_from(buf, 14)
            if crc16_ccitt(body) != crc or body[0] != VERSION:
                self.crc_errors += 1
                self.garbage_bytes += 1
                del buf[:1]  # drop the false sync byte only; a real frame may start inside
                continue
            _, sequence, timestamp_us, raw, status = _BODY.unpack(body)
            frames.append(Frame(sequence, timestamp_us, raw * PRESSURE_RESOLUTION, status))
            self.frames += 1
            del buf[:FRAME_LENGTH]
