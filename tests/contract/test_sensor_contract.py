"""Contract of a pilot-line pressure sensor (``drivers.protocols.PressureSensor``), run against
every rig in ``conftest.py``: what the loop relies on from any sensor, real or virtual."""

from __future__ import annotations

import itertools
import time

import pytest
from contract_rigs import WAIT_S, open_contract_rig, rig_config

from drivers.errors import BenchTimeoutError, DriverIOError
from drivers.protocols import PressureSensor
from drivers.sensor_codec import encode_frame
from virtual_bench.rig.devices import SensorFaults

pytestmark = pytest.mark.timeout(60)


def test_samples_arrive_in_sequence_with_advancing_time(contract_rig):
    sensor = contract_rig.sensor
    assert isinstance(sensor, PressureSensor)
    sensor.flush()
    samples = [sensor.read_sample(WAIT_S) for _ in range(200)]
    seqs = [s.sequence for s in samples]
    assert all((b - a) % 65536 >= 1 for a, b in itertools.pairwise(seqs))
    times = [s.device_time_s for s in samples]
    assert all(b > a for a, b in itertools.pairwise(times))
    # 500 Hz on the sensor's own clock: 199 intervals of 2 ms (plus any lost samples)
    assert times[-1] - times[0] == pytest.approx(0.002 * ((seqs[-1] - seqs[0]) % 65536), rel=1e-3)
    assert all(-20.0 < s.pressure < 100.0 for s in samples)
    assert sensor.stats.crc_errors == 0


def test_garbage_and_bad_crcs_are_counted_and_the_stream_resynchronises(contract_rig):
    contract_rig.require_virtual()
    sensor = contract_rig.sensor
    sensor.flush()
    sensor.read_sample(WAIT_S)
    bad = bytearray(encode_frame(40000, 0, 5.0))
    bad[9] ^= 0x10
    for _ in range(5):
        contract_rig.virtual.inject_serial(b"\xa5\x5a\x01junk\x00\xff" + bytes(bad))
        sensor.read_sample(WAIT_S)
    samples = [sensor.read_sample(WAIT_S) for _ in range(50)]
    assert sensor.stats.crc_errors >= 5
    assert sensor.stats.garbage_bytes >= 5 * (9 + 16)
    assert sensor.stats.resyncs >= 5
    seqs = [s.sequence for s in samples]
    assert all((b - a) % 65536 == 1 for a, b in itertools.pairwise(seqs))


def test_forged_old_frames_are_dropped_as_out_of_order(contract_rig):
    contract_rig.require_virtual()
    sensor = contract_rig.sensor
    sensor.flush()
    first = sensor.read_sample(WAIT_S)
    old = encode_frame(first.sequence, round(first.device_time_s * 1e6), first.pressure)
    contract_rig.virtual.inject_serial(old + old)  # a duplicate of an old one, twice
    later = [sensor.read_sample(WAIT_S) for _ in range(20)]
    assert sensor.stats.out_of_order + sensor.stats.duplicates >= 2
    assert all((s.sequence - first.sequence) % 65536 >= 1 for s in later)


def test_misbehaving_sensor_duplicates_reorders_drops_counted(rig_kind):
    faults = SensorFaults(
        duplicate_rate=0.05,
        reorder_rate=0.05,
        drop_rate=0.02,
        crc_error_rate=0.02,
        garbage_rate=0.05,
        seed=11,
    )
    if rig_kind == "hardware":
        pytest.skip("needs the virtual rig (scripted sensor faults)")
    for rig in open_contract_rig(rig_kind, rig_config(rig_kind, faults)):
        sensor = rig.sensor
        sensor.flush()
        seqs = [sensor.read_sample(WAIT_S).sequence for _ in range(600)]
        s = sensor.stats
        assert s.duplicates > 0 and s.out_of_order > 0 and s.lost > 0 and s.crc_errors > 0
        assert all((b - a) % 65536 >= 1 for a, b in itertools.pairwise(seqs))


def test_a_sensor_that_stops_times_out_and_does_not_hang(rig_kind):
    if rig_kind == "hardware":
        pytest.skip("needs the virtual rig (a sensor told to stop)")
    for rig in open_contract_rig(
        rig_kind, rig_config(rig_kind, SensorFaults(stop_after_samples=300))
    ):
        sensor = rig.sensor
        start = time.monotonic()
        with pytest.raises(BenchTimeoutError, match="no pressure sample"):
            while time.monotonic() - start < 10.0:
                sensor.read_sample(0.2)
        assert sensor.stats.timeouts == 1


def test_a_vanishing_port_is_a_driver_error_not_a_hang(contract_rig):
    contract_rig.require_virtual()
    sensor = contract_rig.sensor
    sensor.read_sample(WAIT_S)
    contract_rig.virtual.vanish_sensor()
    start = time.monotonic()
    with pytest.raises(DriverIOError):
        while time.monotonic() - start < 5.0:
            sensor.read_sample(0.2)
