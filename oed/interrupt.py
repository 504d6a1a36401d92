"""Stopping long runs cleanly: the first Ctrl-C (SIGINT) or SIGTERM asks the run to stop after the
current solver call; the second stops at once.

    with stop_requests() as stop:
        for ...:
            if stop():           # true after the first signal
                break
            solver_call()        # not interrupted by the first signal

The first signal only sets a flag (a solver inside C code runs on to the end
of its call); the run keeps what finished and exits with status 130. The
second raises KeyboardInterrupt, which unwinds through the atomic writers
(`oed.storage`), so no file is left half written.
"""

from __future__ import annotations

import logging
import signal
import threading
from contextlib import contextmanager

log = logging.getLogger("oed")


class StopRequest:
    """A flag raised by the first SIGINT/SIGTERM; callable: `stop()` is True once asked."""

    def __init__(self):
        self.requested = False
        self.signal_name = ""

    def __call__(self) -> bool:
        return self.requested

    def handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self.requested:
            raise KeyboardInterrupt(f"second {name}")
        self.requested = True
        self.signal_name = name
        log.warning(f"{name}: stopping after the current solver call and keeping what finished "
                    f"(press Ctrl-C again to stop at once)")


@contextmanager
def stop_requests():
    """Handle SIGINT and SIGTERM as stop requests inside the block (main thread only; elsewhere a no-op flag)."""
    stop = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in previous:
        signal.signal(s, stop.handle)
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
