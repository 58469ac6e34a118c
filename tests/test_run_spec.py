"""The one run composition (hil.session.RunSpec, run_controller): what it refuses before
anything runs, and what it fills in from the rig and faults files."""

from __future__ import annotations

import json

import pytest

from hil.cli import main

HARDWARE = "examples/rigs/hardware-template.toml"
FAST = ["--breaths", "2", "--no-record"]


def _error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


@pytest.mark.parametrize(
    ("options", "named"),
    [
        (["--fault", "disconnect@2-3"], "--fault/--faults"),
        (["--set", "patient.compliance=0.02"], "--set"),
        (["--plant", "virtual_bench.plant:make_plant"], "--plant"),
    ],
)
def test_what_only_a_virtual_plant_can_honour_is_refused_on_hardware(capsys, options, named):
    assert main(["run", "--rig", HARDWARE, *FAST, *options]) == 2
    line = _error(capsys)
    assert named in line and "cannot apply to a hardware rig" in line


def test_ventilation_settings_apply_to_any_rig_so_they_are_not_refused():
    from hil.cli import build_parser
    from hil.commands.run import build_run_spec

    args = build_parser().parse_args(
        ["run", "--rig", HARDWARE, "--set", "ventilation.rate_per_min=15", *FAST]
    )
    spec = build_run_spec(args)
    assert spec.scenario.ventilation.rate_per_min == 15
    assert spec.rig_config().kind == "hardware"


def test_a_rig_files_unknown_scenario_is_an_error_naming_the_key(tmp_path, capsys):
    rig = tmp_path / "rig.toml"
    rig.write_text('kind = "embedded"\n[virtual]\nscenario = "nosuch"\n')
    assert main(["run", "--rig", str(rig), *FAST]) == 2
    assert f"{rig}:virtual.scenario" in _error(capsys)


def test_the_rig_files_scenario_and_seed_apply_unless_given(tmp_path, capsys):
    rig = tmp_path / "rig.toml"
    rig.write_text('kind = "embedded"\n[virtual]\nscenario = "baby"\nseed = 7\n')
    assert main(["run", "--rig", str(rig), "--controller", "integral", "--json", *FAST]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scenario"] == "baby" and out["seed"] == 7
    argv = ["run", "--rig", str(rig), "--scenario", "adult", "--seed", "3"]
    assert main([*argv, "--controller", "integral", "--json", *FAST]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scenario"] == "adult" and out["seed"] == 3


def test_a_design_of_another_sample_time_is_refused_before_anything_is_recorded(tmp_path, capsys):
    record = tmp_path / "r.mcap"
    argv = ["run", "--rig", "direct", "--set", "ts=0.001", "--breaths", "1"]
    assert main([*argv, "--record", str(record)]) == 2
    assert "Ts = 2 ms on a run at Ts = 1 ms" in _error(capsys)
    assert not list(tmp_path.iterdir())  # nothing was recorded


def test_after_a_fault_json_still_reports_what_ran_with_events_in_causal_order(capsys):
    argv = ["run", "--rig", "direct", "--breaths", "5", "--no-record", "--json"]
    assert main([*argv, "--controller", "rc", "--fault", "blower_stall@2"]) == 3
    out = json.loads(capsys.readouterr().out)
    assert out["completed"] is False and "blower_fault" in out["error"]
    faults = [e for e in out["events"]["rc"] if e["severity"] == "fault"]
    assert [e["kind"] for e in faults] == ["blower_fault", "safe_state"]  # cause, then effect
    assert faults[0]["t"] <= faults[1]["t"]
    assert "SensorStatus" not in json.dumps(out)  # readable names, no raw enums
    assert len(out["per_breath"]["rc"]) == 2  # the breaths that completed before the fault


@pytest.mark.timeout(180)
def test_a_lockstep_run_paused_for_2_s_gives_bit_identical_breaths(tmp_path):
    """Time in lockstep is the sample count: a stalled host (a busy machine; here SIGSTOP for
    2 s mid-run) changes nothing, not even the last digit, with the recording on."""
    import signal
    import subprocess
    import sys
    import time

    def run(pause: bool, name: str) -> dict:
        argv = [sys.executable, "-m", "hil.cli", "run", "--breaths", "4", "--json"]
        proc = subprocess.Popen(
            [*argv, "--record", str(tmp_path / f"{name}.mcap")],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        if pause:
            time.sleep(4.0)  # imports done, the run under way
            proc.send_signal(signal.SIGSTOP)
            time.sleep(2.0)
            proc.send_signal(signal.SIGCONT)
        out, err = proc.communicate(timeout=150)
        assert proc.returncode == 0, err
        return json.loads(out)

    quiet, paused = run(False, "quiet"), run(True, "paused")
    assert paused["per_breath"] == quiet["per_breath"]
    assert paused["events"]["rc"][-1]["kind"] == "link_stats"
