"""The rig side of a bench session is recorded with its ground truth (hil bench serve)."""

import numpy as np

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
