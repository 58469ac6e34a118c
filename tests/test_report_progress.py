"""Progress bars: drawn on a terminal, silent otherwise (pipes, CI logs, --json)."""

from __future__ import annotations

import io

from hil.progress import Progress, progress_bar


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_silent_when_the_stream_is_not_a_terminal():
    stream = io.StringIO()
    with Progress(5, "breaths", stream=stream) as bar:
        for _ in range(5):
            bar.advance(1, status="e2 1.0")
    assert not bar.enabled
    assert bar.completed == 5
    assert stream.getvalue() == ""


def test_drawn_on_a_terminal():
    stream = FakeTerminal()
    with Progress(4, "identify", stream=stream) as bar:
        bar.advance(4)
    assert bar.enabled
    text = stream.getvalue()
    assert "identify" in text and "4/4" in text


def test_quiet_wins_over_a_terminal():
    stream = FakeTerminal()
    with progress_bar(3, "run", quiet=True, stream=stream) as bar:
        bar.advance(3)
    assert stream.getvalue() == ""


def test_log_lines_still_print_when_the_bar_is_off():
    stream = io.StringIO()
    with Progress(None, "design", stream=stream) as bar:
        bar.log("cut-off 23 Hz")
    assert stream.getvalue() == "cut-off 23 Hz\n"
