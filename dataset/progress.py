"""Progress counting episodes (or windows, steps) with rate and ETA: a rich bar on a terminal, and plain lines
(`ProgressLines`) when the output is a log file or a pipe, where a bar shows nothing until it ends."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text


class _RateColumn(ProgressColumn):
    def __init__(self, unit: str) -> None:
        super().__init__()
        self.unit = unit

    def render(self, task) -> Text:
        speed = task.finished_speed or task.speed
        return Text(f"{speed:,.1f} {self.unit}/s" if speed else f"- {self.unit}/s", style="cyan")


LINE_EVERY_S = 30.0  # seconds between progress lines off a terminal; MPD_PROGRESS_EVERY_S sets another


def on_terminal() -> bool:
    """Whether progress goes to a terminal (a live bar) rather than a file or pipe (lines)."""
    from rich.console import Console

    return Console().is_terminal


class ProgressLines:
    """`<description>: 120/31,034 ep (0 %), 35.2 ep/s, eta 14 min` on stderr, at most every `every_s` seconds
    (and at the end)."""

    def __init__(self, description: str, total: int, unit: str, every_s: float | None = None) -> None:
        self.description, self.total, self.unit = description, total, unit
        self.every_s = float(os.environ.get("MPD_PROGRESS_EVERY_S", LINE_EVERY_S)) if every_s is None else every_s
        self.done, self.started = 0, time.monotonic()
        self.last = self.started

    def advance(self, n: int) -> None:
        self.done += n
        if time.monotonic() - self.last >= self.every_s or self.done >= self.total:
            self.report(self.done)

    def report(self, done: int, note: str = "") -> None:
        """Print the line for `done` now."""
        self.done, self.last = done, time.monotonic()
        elapsed = max(self.last - self.started, 1e-9)
        rate = done / elapsed
        eta = f", eta {_duration((self.total - done) / rate)}" if 0 < done < self.total else ""
        pct = 100.0 * done / self.total if self.total else 100.0
        print(f"{self.description}: {done:,}/{self.total:,} {self.unit} ({pct:.0f} %), {rate:,.1f} {self.unit}/s"
              f"{eta}{', ' + note if note else ''}", file=sys.stderr, flush=True)


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min" if seconds < 7200 \
        else f"{seconds / 3600:.1f} h"


@contextmanager
def episode_progress(description: str, total: int, enabled: bool = True,
                     unit: str = "ep") -> Iterator[Callable[[int], None]]:
    """Yields advance(n). Disabled: a no-op, so library callers and tests stay quiet."""
    if not enabled:
        yield lambda n: None
        return
    if not on_terminal():
        yield ProgressLines(description, total, unit).advance
        return
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), _RateColumn(unit),
               TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn())
    with Progress(*columns, transient=False) as bar:
        task = bar.add_task(description, total=total)
        yield lambda n: bar.advance(task, n)
