"""Validation at the edge: every bad input is one line on stderr naming the thing and what is
accepted, exit 2, before any work starts (nothing recorded); termination signals take the Ctrl-C
path; ``hil --help`` loads no numerics.

Runs use ``--rig direct --breaths 2 --no-record`` (about a second each) where a run is needed.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivers.config import SEED_MAX, check_seed, load_toml
from drivers.errors import ConfigError, Interrupted
from hil import cli
from hil.cli import COMMANDS, build_parser, main, strip_rst

ROOT = Path(__file__).resolve().parents[1]
HIL = [sys.executable, "-m", "hil.cli"]
FAST = ["--rig", "direct", "--breaths", "2", "--no-record"]


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def _env(**extra) -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT), **extra)


# ---- help: fast, complete, no RST ---------------------------------------------------------------


def _lazy_actions(parser):
    for action in parser._actions:
        if isinstance(action, cli.LazySubParsersAction):
            yield action


@pytest.mark.parametrize("command", [None, "benchmark"])
def test_every_listing_shows_the_help_each_module_registers(command):
    parser = build_parser()
    if command is not None:
        (top,) = _lazy_actions(parser)
        top.load(command)
        parser = top.choices[command]
    (sub,) = _lazy_actions(parser)
    listed = {a.dest: a.help for a in sub._choices_actions}
    sub.load_all()
    registered = {a.dest: a.help for a in sub._choices_actions}
    assert listed == registered and len(listed) >= 4
    if command is None:
        assert listed == {name: help_text for name, _, help_text in COMMANDS}


@pytest.mark.parametrize(
    "argv", [["--help"], ["run", "--help"], ["bench", "serve", "--help"], ["benchmark", "--help"]]
)
def test_help_imports_no_numerics(argv):
    code = (
        "import sys; from hil.cli import main\n"
        "try:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
        "heavy = [m for m in ('numpy', 'scipy', 'cantools', 'can', 'rc', 'rich') "
        "if m in sys.modules]\n"
        "print(heavy, file=sys.stderr)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, *argv], capture_output=True, text=True, env=_env(), cwd=ROOT
    )
    assert proc.stderr.strip().splitlines()[-1] == "[]", proc.stderr
    assert "usage: hil" in proc.stdout


def _all_parsers(parser, prefix=()):
    yield prefix, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from _all_parsers(child, (*prefix, name))


def test_no_help_text_shows_rst_markup():
    seen = 0
    for prefix, parser in _all_parsers(build_parser(full=True)):
        text = parser.format_help()
        assert "``" not in text, prefix
        assert ":class:`" not in text and ":func:`" not in text and ":mod:`" not in text, prefix
        seen += 1
    assert seen >= 13  # hil, 8 commands, bench serve, 4 benchmarks


def test_strip_rst():
    assert strip_rst("``hil run`` with :class:`hil.safety.SafetyMonitor`") == (
        "hil run with hil.safety.SafetyMonitor"
    )
    assert strip_rst(":func:`~virtual_bench.faults.rate_segments`") == "rate_segments"
    assert strip_rst(":ref:`the loop <loop>`") == "the loop"
    assert (
        strip_rst("e.g. inside the guest::\n\n    hil run")
        == "e.g. inside the guest:\n\n    hil run"
    )
    assert strip_rst("a `hil scenarios` b") == "a `hil scenarios` b"  # single back-quotes stay


def test_argparse_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", "--breaths", "many"])
    assert exc.value.code == 2
    line = _one_error_line(capsys)
    assert line.startswith("hil run: error: argument --breaths") and "hil run --help" in line


# ---- --plant ------------------------------------------------------------------------------------


@pytest.fixture
def plant_module(tmp_path, monkeypatch):
    (tmp_path / "odd_plants.py").write_text(
        "from virtual_bench.plant import make_plant\n"
        "def raises(scenario):\n    raise RuntimeError('boom')\n"
        "def returns_none(scenario):\n    return None\n"
        "def good(scenario):\n    return make_plant(scenario)\n"
    )
    (tmp_path / "broken_plants.py").write_text("import nosuch_module_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


@pytest.mark.parametrize(
    ("spec", "says"),
    [
        ("os:getcwd", "cannot be called with one argument"),
        ("odd_plants:raises", "failed: RuntimeError: boom"),
        ("odd_plants:returns_none", "returned a NoneType"),
        ("broken_plants:good", "does not import"),
        ("odd_plants:nosuch", "has no attribute"),
        ("os", "cannot read plant spec"),
    ],
)
def test_a_bad_plant_factory_is_one_line_before_anything_is_recorded(
    plant_module, tmp_path, capsys, spec, says
):
    record = tmp_path / "never.mcap"
    argv = ["run", "--rig", "direct", "--breaths", "2", "--record", str(record), "--plant", spec]
    assert main(argv) == 2
    line = _one_error_line(capsys)
    assert line.startswith("hil run: error: --plant") and says in line and "accepted:" in line
    assert not record.exists()


def test_identify_checks_its_plant_before_recording(plant_module, tmp_path, capsys):
    record = tmp_path / "never.mcap"
    assert main(["identify", "--record", str(record), "--plant", "odd_plants:raises"]) == 2
    assert "boom" in _one_error_line(capsys)
    assert not record.exists()


def test_a_good_plant_factory_runs(plant_module, capsys):
    assert main(["run", *FAST, "--json", "--plant", "odd_plants:good"]) == 0


# ---- TOML files ---------------------------------------------------------------------------------


@pytest.fixture
def bad_tomls(tmp_path):
    not_utf8 = tmp_path / "latin1.toml"
    not_utf8.write_bytes('name = "Müller"\n'.encode("latin-1"))
    directory = tmp_path / "folder.toml"
    directory.mkdir()
    return {"not UTF-8": not_utf8, "is a directory": directory}


@pytest.mark.parametrize("what", ["not UTF-8", "is a directory"])
def test_load_toml_refuses_with_the_file_named(bad_tomls, what):
    with pytest.raises(ConfigError) as exc:
        load_toml(bad_tomls[what])
    assert what in str(exc.value) and str(bad_tomls[what]) in str(exc.value)
    assert exc.value.accepted == "a readable UTF-8 TOML file"


@pytest.mark.parametrize("what", ["not UTF-8", "is a directory"])
@pytest.mark.parametrize("option", ["--scenario", "--rig", "--faults"])
def test_a_bad_toml_file_is_one_line(bad_tomls, capsys, what, option):
    argv = ["run", *FAST]
    if option == "--rig":
        argv = ["run", "--breaths", "2", "--no-record"]
    assert main([*argv, option, str(bad_tomls[what])]) == 2
    line = _one_error_line(capsys)
    assert what in line and str(bad_tomls[what]) in line


# ---- seeds --------------------------------------------------------------------------------------


def test_the_seed_range_is_the_simcontrol_frames():
    import cantools

    db = cantools.database.load_file(str(ROOT / "drivers" / "blower.dbc"))
    seed = db.get_message_by_name("SimControl").get_signal_by_name("Seed")
    assert (seed.minimum, seed.maximum) == (0, SEED_MAX)
    assert check_seed(SEED_MAX) == SEED_MAX
    for bad in (-1, SEED_MAX + 1, True, 1.0):
        with pytest.raises(ConfigError):
            check_seed(bad)


@pytest.mark.parametrize(
    "argv",
    [
        ["run", *FAST],
        ["run", "--breaths", "2", "--no-record"],  # the embedded rig
        ["identify", "--no-record"],
        ["bench", "serve", "--can", "virtual:x", "--no-record"],
        ["benchmark", "tracking"],
        ["benchmark", "faults"],
        ["benchmark", "loop"],
    ],
)
@pytest.mark.parametrize("seed", ["-1", str(2**32), "x"])
def test_one_seed_range_for_every_command(capsys, argv, seed):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--seed", seed])
    assert exc.value.code == 2
    line = _one_error_line(capsys)
    assert "--seed" in line and f"0 to {SEED_MAX}" in line


@pytest.mark.timeout(60)
def test_the_largest_seed_runs_on_the_direct_and_the_embedded_rig(capsys):
    for rig in ("direct", "embedded"):
        argv = ["run", "--rig", rig, "--breaths", "1", "--controller", "integral", "--no-record"]
        assert main([*argv, "--json", "--seed", str(SEED_MAX)]) == 0


# ---- leak kind ----------------------------------------------------------------------------------


def test_switching_the_leak_kind_keeps_the_leak_not_the_coefficient(capsys):
    import json

    assert main(["run", *FAST, "--json", "--set", "leak.kind=linear"]) == 0
    summary = json.loads(capsys.readouterr().out)
    faults = [e for events in summary["events"].values() for e in events if e["severity"] != "info"]
    assert faults == []
    # the orifice coefficient read as a linear one is a 2 L/s leak (at 20 mbar): the run honours
    # it, and the safety monitor expects the hose drop of that declared leak (the fixed 8 mbar
    # occlusion threshold took it for an occlusion; hil.safety.derived_limits)
    from hil.safety import derived_limits
    from virtual_bench.scenarios import get_scenario, with_overrides

    argv = ["run", *FAST, "--set", "leak.kind=linear", "--set", "leak.k=0.1"]
    assert main(argv) == 0
    big = with_overrides(get_scenario("pediatric"), {"leak.kind": "linear", "leak.k": 0.1})
    assert derived_limits(big)["occlusion_drop_mbar"] > 15.0


# ---- faults -------------------------------------------------------------------------------------


def _faults_file(tmp_path, **keys) -> Path:
    head = "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in keys.items())
    path = tmp_path / "faults.toml"
    fault = 'kind = "sensor_offset"\nstart_breath = 1.0\noffset_mbar = -0.3\n'
    path.write_text(f"{head}\n[[fault]]\n{fault}")
    return path


@pytest.mark.parametrize(
    ("keys", "key", "given", "option"),
    [
        ({"scenario": "adult"}, "scenario", ["--scenario", "pediatric"], "--scenario adult"),
        ({"breaths": 5}, "breaths", ["--breaths", "3"], "--breaths 5"),
    ],
)
def test_a_faults_files_scenario_and_breaths_apply_unless_an_option_disagrees(
    tmp_path, capsys, keys, key, given, option
):
    path = _faults_file(tmp_path, **keys)
    # not given on the command line: the file's value is the run's
    argv = ["run", "--rig", "direct", "--no-record", "--json", "--faults", str(path)]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scenario" if key == "scenario" else "breaths"] == keys[key]
    # given, and different: refused, naming the key and the option that would agree
    assert main([*argv, *given]) == 2
    line = _one_error_line(capsys)
    assert f"{path}:{key}" in line and option in line


def test_a_faults_file_that_agrees_with_the_run_runs(tmp_path, capsys):
    path = _faults_file(tmp_path, scenario="pediatric", breaths=2)
    assert main(["run", *FAST, "--json", "--faults", str(path)]) == 0


def test_a_fault_that_cannot_apply_is_refused_before_the_run(tmp_path, plant_module, capsys):
    record = tmp_path / "never.mcap"
    argv = ["run", "--rig", "direct", "--breaths", "2", "--record", str(record)]
    assert main([*argv, "--fault", "sensor_offset@2-1"]) == 2  # ends before it starts
    assert "not after its start" in _one_error_line(capsys)
    argv += ["--plant", "odd_plants:returns_none", "--fault", "disconnect@1"]
    assert main(argv) == 2
    assert "--plant" in _one_error_line(capsys)
    assert not record.exists()


def test_a_rate_change_is_parsed_and_refused_only_where_no_loop_applies_it():
    from hil.commands._options import resolve_fault_factory
    from virtual_bench.plant import make_plant

    args = argparse.Namespace(
        fault_options=["rate@1,rate_per_min=30"],
        faults=None,
        scenario="pediatric",
        overrides=[],
        breaths=2,
    )
    with pytest.raises(ConfigError, match="rate change needs a loop"):
        resolve_fault_factory(args, make_plant)
    factory = resolve_fault_factory(args, make_plant, rate_changes=True)
    assert factory is not make_plant
    args.breaths = 1  # the change would never happen
    with pytest.raises(ConfigError, match="never happens"):
        resolve_fault_factory(args, make_plant, rate_changes=True)


# ---- bench serve --------------------------------------------------------------------------------


def test_bench_serve_refuses_a_serial_path_in_a_missing_directory(tmp_path, capsys):
    missing = tmp_path / "nonexist" / "dir" / "s"
    record = tmp_path / "bench.mcap"
    argv = ["bench", "serve", "--can", "virtual:x", "--serial", str(missing)]
    assert main([*argv, "--record", str(record), "--duration", "1"]) == 2
    line = _one_error_line(capsys)
    assert line.startswith("hil bench serve: error: --serial")
    assert "does not exist" in line and "accepted:" in line
    assert not record.exists()


def test_bench_serve_refuses_to_replace_a_file(tmp_path, capsys):
    taken = tmp_path / "taken"
    taken.write_text("mine")
    argv = ["bench", "serve", "--can", "virtual:x", "--serial", str(taken), "--no-record"]
    assert main(argv) == 2
    assert "not a symlink" in _one_error_line(capsys)
    assert taken.read_text() == "mine"


# ---- Ctrl-C and termination signals -------------------------------------------------------------


def test_ctrl_c_while_loading_a_command_is_one_line(monkeypatch, capsys):
    def interrupted(name):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli.importlib, "import_module", interrupted)
    assert main(["run", "--help"]) == 130
    assert _one_error_line(capsys) == "hil: interrupted"


def test_main_restores_the_signal_handlers(capsys):
    before = {sig: signal.getsignal(sig) for sig in cli.TERMINATION_SIGNALS}
    assert main(["scenarios", "--json"]) == 0
    assert {sig: signal.getsignal(sig) for sig in cli.TERMINATION_SIGNALS} == before


def test_interrupted_exit_codes():
    assert Interrupted(signal.SIGTERM).exit_code == 143
    assert Interrupted(signal.SIGHUP).exit_code == 129
    assert isinstance(Interrupted(signal.SIGTERM), KeyboardInterrupt)
    assert str(Interrupted(signal.SIGTERM)) == "interrupted by SIGTERM"


def _maps_numpy(pid: int) -> bool:
    try:
        return "numpy" in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


@pytest.mark.timeout(60)
@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc")
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_during_start_up_is_one_line(sig, code):
    # the signal lands while the run's modules load (numpy mapped: main is running, not done);
    # a long run, so that a loaded machine that delays this loop cannot let it finish first
    argv = [*HIL, "run", "--rig", "direct", "--breaths", "2000", "--no-record"]
    proc = subprocess.Popen(
        argv, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=_env()
    )
    deadline = time.monotonic() + 30
    while not _maps_numpy(proc.pid) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.002)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == code, err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("hil")
    assert "interrupted" in err


def _run_and_signal(tmp_path, rig: str, sig: int):
    """``hil run`` on ``rig``, signalled once samples are on disk; returns (proc, stderr, run)."""
    from hil.recording import read_run

    path = tmp_path / f"{rig}.mcap"
    proc = subprocess.Popen(
        [
            *HIL,
            "run",
            "--rig",
            rig,
            "--breaths",
            "500",
            "--controller",
            "rc",
            "--record",
            str(path),
        ],
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=_env(),
        cwd=tmp_path,
    )
    try:
        # the metadata and the design come first (about 0.7 MB); then samples, in chunks
        deadline = time.monotonic() + 40
        header = None
        partial = path.with_name(f"{path.stem}.partial{path.suffix}")  # until it is complete
        while time.monotonic() < deadline and proc.poll() is None:
            size = partial.stat().st_size if partial.exists() else 0
            if header is None and size > 0:
                time.sleep(0.3)
                header = partial.stat().st_size
            elif header is not None and size > header + 100_000:  # samples are on disk
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=40)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc, err, read_run(path)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("rig", ["direct", "embedded"])
@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_terminated_run_exits_128_plus_signum_with_a_complete_recording(tmp_path, rig, sig, code):
    proc, err, run = _run_and_signal(tmp_path, rig, sig)
    assert proc.returncode == code, err
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("recording to")]
    name = signal.Signals(sig).name
    assert lines[-1] == f"hil run: interrupted ({name})", err
    assert "Traceback" not in err
    assert not run.truncated  # the footer was written
    assert len(run.samples["rc"]["t"]) > 0


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    "rig",
    [
        "direct",
        "embedded",
    ],
)
def test_sigterm_takes_the_ctrl_c_path_safe_state_and_event(tmp_path, rig):
    proc, err, run = _run_and_signal(tmp_path, rig, signal.SIGTERM)
    assert proc.returncode == 143, err
    kinds = [e.kind for e in run.events]
    assert "safe_state" in kinds or "interrupted" in kinds, run.events
