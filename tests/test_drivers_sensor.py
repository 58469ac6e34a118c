"""SerialPressureSensor over real pyserial seams (``loop://`` and a pseudo-terminal)."""

from __future__ import annotations

import os
import time
import tty

import pytest
import serial

from drivers.errors import BenchTimeoutError, DriverIOError
from drivers.sensor import SerialPressureSensor
from drivers.sensor_codec import SensorStatus, encode_frame

pytestmark = pytest.mark.timeout(20)


@pytest.fixture
def loop_port():
    port = serial.serial_for_url("loop://", timeout=0.005)
    yield port
    port.close()


def test_reads_samples_in_order_with_calibration(loop_port):
    sensor = SerialPressureSensor(loop_port, gain=2.0, offset=-1.0)
    loop_port.write(b"".join(encode_frame(i, 2000 * i, 5.0 + i) for i in range(5)))
    samples = [sensor.read_sample(0.5) for _ in range(5)]
    assert [s.sequence for s in samples] == [0, 1, 2, 3, 4]
    assert [s.pressure for s in samples] == pytest.approx([2 * (5.0 + i) - 1.0 for i in range(5)])
    assert samples[3].device_time_s == pytest.approx(0.006)
    assert sensor.stats.samples == 5 and sensor.stats.lost == 0


def test_garbage_bad_crc_duplicates_gaps_and_out_of_order_are_counted(loop_port):
    sensor = SerialPressureSensor(loop_port)
    bad = bytearray(encode_frame(2, 4000, 2.0))
    bad[11] ^= 0x01
    stream = (
        b"\x00\xa5garbage\xa5"
        + encode_frame(1, 2000, 1.0)
        + bytes(bad)  # seq 2 corrupted
        + encode_frame(3, 6000, 3.0)
        + encode_frame(3, 6000, 3.0)  # duplicate
        + encode_frame(1, 2000, 1.0)  # out of order
        + encode_frame(4, 6000, 4.0, SensorStatus.STALE)  # stale: flagged, same timestamp
        + encode_frame(9, 18000, 9.0)  # 5, 6, 7, 8 lost
    )
    loop_port.write(stream)
    got = [sensor.read_sample(0.5).sequence for _ in range(4)]
    assert got == [1, 3, 4, 9]
    s = sensor.stats
    assert (s.crc_errors, s.duplicates, s.out_of_order) == (1, 1, 1)
    assert s.lost == 1 + 4  # seq 2 (corrupted) and 5..8
    assert s.stale == 1
    assert s.garbage_bytes == 10 + 16  # the leading junk and the corrupted frame
    with pytest.raises(BenchTimeoutError, match="no pressure sample"):
        sensor.read_sample(0.05)
    assert sensor.stats.timeouts == 1


def test_a_silent_sensor_times_out_on_time(loop_port):
    sensor = SerialPressureSensor(loop_port)
    start = time.monotonic()
    with pytest.raises(BenchTimeoutError):
        sensor.read_sample(0.1)
    assert 0.1 <= time.monotonic() - start < 0.3


def test_read_latest_skips_the_backlog(loop_port):
    sensor = SerialPressureSensor(loop_port)
    loop_port.write(b"".join(encode_frame(i, 2000 * i, float(i)) for i in range(6)))
    sample, skipped = sensor.read_latest(0.5)
    assert (sample.sequence, skipped) == (5, 5)


def test_over_a_pseudo_terminal_byte_by_byte_and_a_vanishing_port():
    master, slave = os.openpty()
    tty.setraw(slave)  # raw before anything is written: no echo, no line discipline
    port = serial.serial_for_url(os.ttyname(slave), timeout=0.005)
    try:
        sensor = SerialPressureSensor(port)
        for byte in encode_frame(7, 0, 12.5):  # a frame arriving in 16 pieces
            os.write(master, bytes([byte]))
        assert sensor.read_sample(0.5).pressure == pytest.approx(12.5)
        os.close(master)  # the other end vanishes
        master = None
        with pytest.raises(DriverIOError, match="serial port failed"):
            sensor.read_sample(0.5)
    finally:
        port.close()
        os.close(slave)
        if master is not None:
            os.close(master)


def test_flush_starts_a_fresh_stream(loop_port):
    sensor = SerialPressureSensor(loop_port)
    loop_port.write(encode_frame(100, 0, 1.0))
    assert sensor.read_sample(0.5).sequence == 100
    sensor.flush()
    loop_port.write(encode_frame(0, 0, 1.0))  # would be out of order without the flush
    assert sensor.read_sample(0.5).sequence == 0
    assert sensor.stats.out_of_order == 0


def test_reader_thread_delivers_the_same_samples_and_reports_a_vanished_port():
    master, slave = os.openpty()
    tty.setraw(slave)
    port = serial.serial_for_url(os.ttyname(slave), timeout=0.005)
    try:
        sensor = SerialPressureSensor(port)
        sensor.start_reader()
        os.write(master, b"junk" + b"".join(encode_frame(i, 2000 * i, 1.0 + i) for i in range(20)))
        got = [sensor.read_sample(1.0) for _ in range(20)]
        assert [s.sequence for s in got] == list(range(20))
        assert sensor.stats.garbage_bytes == 4
        assert sensor.poll_sample(0.02) is None  # nothing more: None, not an error
        os.close(master)
        master = None
        with pytest.raises(DriverIOError, match="serial port failed"):
            sensor.read_sample(1.0)
        sensor.close()  # joins the reader thread
        assert sensor._reader is None
    finally:
        port.close()
        os.close(slave)
        if master is not None:
            os.close(master)
