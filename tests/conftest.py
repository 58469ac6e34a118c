"""Suite-wide guards: a test writes its recordings under a temporary directory, never into the
checkout (``runs/`` is where ``hil`` puts a recording by default, relative to the working
directory)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "runs"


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
