"""After a fault run whose runner is then killed with SIGKILL (no close, no footer), the MCAP file
reads back with every event of the fault and the samples up to about the last second."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.recording import read_run

ROOT = Path(__file__).resolve().parents[1]

_RUNNER = """
import time
from hil.benchmarks.faults import _case, run_case
from hil.recording import McapRecorder
from hil.session import load_run_design
from virtual_bench.scenarios import get_scenario

# run_case closes its recorder: keep this one open instead, as a runner killed mid-run would.
McapRecorder.close = lambda self: None
case = _case("sensor stuck", "sensor_stuck@2.3", expect=("sensor_stuck",), recoverable=False)
fig = run_case(case, get_scenario("pediatric"), load_run_design(None), 4, record_path={path!r})
print(fig["_data"].shape[1], len(fig["_monitor"].events), flush=True)
time.sleep(60)
"""


@pytest.mark.timeout(90)
def test_fault_run_killed_after_the_safe_state_reads_back(tmp_path):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-c", _RUNNER.format(path=str(path))],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        text=True,
        cwd=ROOT,
    )
    try:
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
        n_samples, n_events = map(int, line.split())
        time.sleep(1.5)  # three flush intervals of the recorder (0.5 s)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    rec = read_run(path)
    assert rec.truncated  # no footer: it was killed
    kinds = [e.kind for e in rec.events]
    assert "sensor_stuck" in kinds and "safe_state" in kinds
    assert len(rec.events) == n_events
    got = len(rec.samples["rc"]["t"])
    assert got >= n_samples - 500  # all but at most the last second (500 samples)
