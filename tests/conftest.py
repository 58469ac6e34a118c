"""Suite-wide guards: a test writes its recordings under a temporary directory, never into the
checkout (``runs/`` is where ``hil`` puts a recording by default, relative to the working
directory), and leaves no process of its own running."""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "runs"
# How long a test's child processes may take to end after the test, s.
LEFTOVER_GRACE_S = 5.0


def _recordings() -> set[Path]:
    return {p for p in RUNS.glob("*") if p.suffix in (".mcap", ".rrd")} if RUNS.is_dir() else set()


@pytest.fixture(autouse=True)
def no_recording_in_the_checkout(request) -> Iterator[None]:
    """Fail the test that leaves a new recording in ``<checkout>/runs``: pass ``--record`` under
    ``tmp_path``, ``--no-record``, or run the command with ``cwd=tmp_path``."""
    before = _recordings()
    yield
    new = sorted(_recordings() - before)
    if new:  # not deleted: they might be a concurrent run's of a person in the checkout
        pytest.fail(
            f"{request.node.nodeid} left {len(new)} recording(s) in {RUNS}: "
            + ", ".join(p.name for p in new),
            pytrace=False,
        )


def _descendants() -> dict[int, str]:
    """Live descendants of this process (pid -> command line), from /proc; zombies (exited, not
    yet reaped) and multiprocessing's resource tracker (one per session, by design) left out."""
    children: dict[int, list[int]] = {}
    commands: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
        except OSError:
            continue
        state, ppid = stat.rsplit(")", 1)[1].split()[:2]
        if state == "Z":
            continue
        children.setdefault(int(ppid), []).append(int(entry.name))
        commands[int(entry.name)] = cmdline
    found: dict[int, str] = {}
    todo = [os.getpid()]
    while todo:
        for pid in children.get(todo.pop(), []):
            if "resource_tracker" not in commands[pid]:
                found[pid] = commands[pid]
            todo.append(pid)
    return found


@pytest.fixture(autouse=True)
def no_process_left_behind(request) -> Iterator[None]:
    """Fail the test that leaves a process of its own running (a viewer, a served rig, a logger
    process), after giving it a few seconds to end; then end it, by its pid."""
    if not Path("/proc/self/stat").exists():
        yield
        return
    before = set(_descendants())
    yield
    deadline = time.monotonic() + LEFTOVER_GRACE_S
    while (left := {p: c for p, c in _descendants().items() if p not in before}) and (
        time.monotonic() < deadline
    ):
        time.sleep(0.1)
    if left:
        for pid in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)  # this test's own leftover, by pid
        pytest.fail(
            f"{request.node.nodeid} left {len(left)} process(es) running: "
            + "; ".join(f"{pid} {cmd[:80]}" for pid, cmd in left.items()),
            pytrace=False,
        )
