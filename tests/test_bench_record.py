"""The rig side of a bench session is recorded with its ground truth (hil bench serve)."""

import numpy as np
import pytest

from hil.bench_record import RecordingPlant
from hil.recording import McapRecorder, read_run
from virtual_bench.plant import SimulatedPlant
from virtual_bench.scenarios import get_scenario


def test_every_served_sample_is_recorded_with_the_truth_one_run_per_reset(tmp_path):
    plant = SimulatedPlant(get_scenario("pediatric"))
    reference = SimulatedPlant(get_scenario("pediatric"))
    recorder = McapRecorder(tmp_path / "bench.mcap", block_when_full=True)
    recorder.start({"command": "test"}, {})
    served = RecordingPlant(plant, [recorder])
    commands = np.concatenate([np.full(300, 20.0), np.full(337, 8.0)])
    expected = {}
    for run in (1, 2):
        ys, p_aw = [served.reset(0)], [served.truth().p_aw]
        y_ref = reference.reset(0)
        assert ys[0] == y_ref
        for u in commands.tolist():
            ys.append(served.step(u))
            p_aw.append(served.truth().p_aw)
            assert ys[-1] == reference.step(u)  # the wrapper changes nothing the rig serves
        expected[f"rig-{run}"] = (np.array(ys), np.array(p_aw))
    served.flush()
    recorder.close()
    recording = read_run(tmp_path / "bench.mcap")
    assert sorted(recording.controllers) == ["rig-1", "rig-2"]
    for name, (ys, p_aw) in expected.items():
        samples = recording.samples[name]
        assert samples["t"].size == commands.size + 1  # the reset's sample and every step
        np.testing.assert_allclose(samples["measured"], ys, rtol=1e-6)
        np.testing.assert_allclose(samples["p_aw"], p_aw, rtol=1e-6)
        np.testing.assert_allclose(samples["command"][1:], commands, rtol=1e-6)


def invalid_messages(path) -> tuple[int, int, list[str]]:
    """Validate every message of an MCAP file against the JSON Schema of its channel, read with
    the mcap library's non-seeking reader: ``(invalid, total, first few errors)``."""
    import json

    from jsonschema import Draft202012Validator
    from mcap.stream_reader import StreamReader

    validators, channels, bad, total, errors = {}, {}, 0, 0, []
    with open(path, "rb") as fh:
        for schema, channel, message in _stream_messages(StreamReader(fh)):
            if schema.id not in validators:
                Draft202012Validator.check_schema(json.loads(schema.data))
                validators[schema.id] = Draft202012Validator(json.loads(schema.data))
            channels[channel.id] = channel.topic
            total += 1
            found = list(validators[schema.id].iter_errors(json.loads(message.data)))
            if found:
                bad += 1
                if len(errors) < 3:
                    errors.append(f"{channel.topic}: {found[0].message}")
    return bad, total, errors


def _stream_messages(reader):
    from mcap.records import Channel, Message, Schema

    schemas, channels = {}, {}
    for record in reader.records:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels[record.channel_id]
            yield schemas[channel.schema_id], channel, record


def test_bench_serve_messages_validate_against_their_schemas(tmp_path):
    """The rig knows no target, breath or controller state: those values are null, and the
    schemas say a value may be null (36,018 of 48,020 messages failed before)."""
    pytest.importorskip("jsonschema")
    path = tmp_path / "bench.mcap"
    recorder = McapRecorder(path, block_when_full=True)
    recorder.start({"command": "test"}, {})
    served = RecordingPlant(SimulatedPlant(get_scenario("pediatric")), [recorder])
    served.reset(0)
    for u in np.concatenate([np.full(400, 20.0), np.full(400, 6.0)]).tolist():
        served.step(u)
    served.flush()
    recorder.close()
    bad, total, errors = invalid_messages(path)
    assert total >= 4 * 801  # pressure, blower, timing, truth per sample
    assert bad == 0, errors
    # The nulls are still nulls: read back as NaN, the known values as recorded.
    samples = read_run(path).samples["rig-1"]
    assert np.isnan(samples["target"]).all() and np.isnan(samples["breath"]).all()
    assert np.isfinite(samples["measured"]).all() and np.isfinite(samples["p_aw"]).all()


def test_hil_run_messages_validate_against_their_schemas(tmp_path):
    """A whole run (both controllers, breaths with undefined metrics, events) validates too."""
    pytest.importorskip("jsonschema")
    from hil.cli import main

    path = tmp_path / "run.mcap"
    assert main(["run", "--rig", "direct", "--breaths", "2", "--record", str(path), "--json"]) == 0
    bad, total, errors = invalid_messages(path)
    assert total > 4 * 2 * 500 and bad == 0, errors
