"""Progress bars for long work (runs, identification, design, benchmarks), on rich.

Quiet when standard output is not a terminal (CI logs, pipes, ``--json``): nothing is drawn and
the calls cost next to nothing, so callers need no ``if``.
"""

from __future__ import annotations

import sys
from typing import TextIO


class Progress:
    """One progress bar; a context manager.

    Parameters
    ----------
    total
        Units of work (breaths, frequencies, cases); None for an open-ended spinner.
    description
        What is being done, shown left of the bar.
    enabled
        Force on or off; default: on only if ``stream`` is a terminal.
    stream
        Where to draw (default ``sys.stdout``).

    Examples
    --------
    >>> with Progress(20, "rc on pediatric") as bar:  # doctest: +SKIP
    ...     for breath in range(20):
    ...         bar.advance(1, status=f"e2 {e2:.2f} mbar")
    """

    def __init__(
        self,
        total: float | None,
        description: str,
        *,
        enabled: bool | None = None,
        stream: TextIO | None = None,
    ):
        self.stream = stream if stream is not None else sys.stdout
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = enabled
        self.total = total
        self.description = description
        self.completed = 0.0
        self._progress = None
        self._task = None

    def __enter__(self) -> Progress:
        if self.enabled:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                SpinnerColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RichProgress

            self._progress = RichProgress(
                SpinnerColumn(),
                TextColumn("[progress.description]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                TextColumn("{task.fields[status]}"),
                console=Console(file=self.stream),
                transient=False,
            )
            self._progress.start()
            self._task = self._progress.add_task(self.description, total=self.total, status="")
        return self

    def advance(self, amount: float = 1.0, *, status: str | None = None) -> None:
        """Mark ``amount`` more units done; ``status`` is a short text shown right of the bar."""
        self.completed += amount
        if self._progress is not None:
            fields = {} if status is None else {"status": status}
            self._progress.update(self._task, advance=amount, **fields)

    def log(self, text: str) -> None:
        """Print a line above the bar (or plainly, when the bar is off)."""
        if self._progress is not None:
            self._progress.console.print(text)
        else:
            print(text, file=self.stream)

    def __exit__(self, *exc) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None


def progress(total: float | None, description: str, **options) -> Progress:
    """Shorthand for :class:`Progress` (``with progress(n, "identify") as bar: ...``)."""
    return Progress(total, description, **options)


def progress_bar(
    total: float | None,
    description: str,
    *,
    quiet: bool = False,
    stream: TextIO | None = None,
) -> Progress:
    """A :class:`Progress` that ``quiet=True`` (``--json``, ``--quiet``) turns off regardless of
    the terminal; otherwise drawn only on a terminal."""
    return Progress(total, description, enabled=False if quiet else None, stream=stream)
