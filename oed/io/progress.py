"""A progress bar for many tasks: done / failed / running and the time left.

On a terminal it redraws one line in place; on anything else (a log file, a
pipe, CI) it prints a plain line whenever a count changes, so a log reads as a
history. Messages (e.g. a failed task's error) go above the bar as whole lines.

The time left is the remaining count over the throughput so far
(finished tasks per second of wall time since the bar started), so it already
accounts for how many tasks run side by side; it is shown once a task has
finished.
"""

from __future__ import annotations

import shutil
import sys
import time
from typing import Callable, TextIO


def format_seconds(seconds: float) -> str:
    """`h:mm:ss` or `m:ss`, rounded to the second."""
    seconds = max(0, int(round(seconds)))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class ProgressBar:
    """Progress of `total` tasks, drawn on `stream` (default stderr).

    While a terminal bar is open it is `ProgressBar.active`, so that log lines
    (the command line's handler of `logging.getLogger("oed")`) go above it.

    Call `update(done=, failed=, running=)` with the current counts (done
    counts successes only; failed ones are counted apart), `message(line)` for a
    line of its own, `tick()` now and then so the clock on a terminal moves, and
    `close()` at the end. `tty=None` asks the stream whether it is a terminal.
    """

    def __init__(self, total: int, stream: TextIO | None = None, label: str = "", tty: bool | None = None,
                 clock: Callable[[], float] = time.monotonic, width: int | None = None):
        self.total = int(total)
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)()) if tty is None else tty
        self.clock = clock
        self.width = width
        self.started = clock()
        self.done = self.failed = self.running = 0
        self._last_plain = None
        self._drawn = False
        if self.tty:
            ProgressBar.active = self

    @property
    def finished(self) -> int:
        return self.done + self.failed

    def seconds_left(self) -> float | None:
        """Remaining tasks over the throughput so far; None before the first task finishes."""
        if self.finished == 0:
            return None
        elapsed = self.clock() - self.started
        if elapsed <= 0:
            return None
        return (self.total - self.finished) * elapsed / self.finished

    def status(self) -> str:
        """The counts and the time left, e.g. `5/32 done, 1 failed, 2 running, 0:45 left`."""
        parts = [f"{self.done}/{self.total} done"]
        if self.failed:
            parts.append(f"{self.failed} failed")
        parts.append(f"{self.running} running")
        left = self.seconds_left()
        if self.finished == self.total:
            parts.append(f"{format_seconds(self.clock() - self.started)} in all")
        elif left is not None:
            parts.append(f"{format_seconds(left)} left")
        return ", ".join(parts)

    def update(self, done: int | None = None, failed: int | None = None, running: int | None = None) -> None:
        if done is not None:
            self.done = done
        if failed is not None:
            self.failed = failed
        if running is not None:
            self.running = running
        self._draw()

    def tick(self) -> None:
        """Redraw a terminal bar (its time left moves); plain output prints on changes only."""
        if self.tty:
            self._draw()

    def message(self, line: str) -> None:
        """A line above the bar (the bar is redrawn below it on a terminal)."""
        if self.tty and self._drawn:
            self.stream.write("\r\x1b[K")
        self.stream.write(line.rstrip("\n") + "\n")
        if self.tty and self._drawn:
            self._draw()
        self.stream.flush()

    active: "ProgressBar | None" = None

    def close(self) -> None:
        """Leave the final state on its own line."""
        if ProgressBar.active is self:
            ProgressBar.active = None
        if self.tty:
            self._draw()
            if self._drawn:
                self.stream.write("\n")
        else:
            self._draw()
        self.stream.flush()
        self._drawn = False

    # -- drawing ----------------------------------------------------------------

    def _prefix(self) -> str:
        return f"{self.label}: " if self.label else ""

    def _draw(self) -> None:
        text = self._prefix() + self.status()
        if not self.tty:
            counts = (self.done, self.failed, self.running)
            if counts != self._last_plain:
                self._last_plain = counts
                self.stream.write(text + "\n")
                self.stream.flush()
            return
        columns = self.width or shutil.get_terminal_size((80, 24)).columns
        room = columns - len(text) - 4
        bar = ""
        if room >= 10:
            cells = min(room, 40)
            full = cells * self.done // max(self.total, 1)
            bad = cells * self.finished // max(self.total, 1) - full
            bar = "[" + "#" * full + "x" * bad + "-" * (cells - full - bad) + "] "
        line = self._prefix() + bar + self.status()
        self.stream.write("\r\x1b[K" + line[: columns - 1])
        self.stream.flush()
        self._drawn = True
