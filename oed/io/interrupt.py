"""Stopping long runs cleanly: the first Ctrl-C (SIGINT), SIGTERM or SIGHUP (the terminal closed) asks the run
to stop after the current solver call; the second stops at once.

    with stop_requests() as stop:
        for ...:
            if stop():           # true after the first signal
                break
            solver_call()        # not interrupted by the first signal

The first signal only sets a flag. A solver in C code runs on to the end of
its call: CasADi's Ipopt calls `PyErr_CheckSignals` between iterations, which
runs this handler; the handler returns without raising, so CasADi sees no
interrupt and Ipopt goes on. (With Python's default handler the
KeyboardInterrupt raised there makes CasADi end the solve with status
NonIpopt_Exception_Thrown and swallow the exception: the start looked failed
and the run went on.) The run keeps what finished and exits with status 130.

The second signal raises KeyboardInterrupt, which unwinds through the atomic
writers (`oed.io.storage`), so no file is left half written. Where C code
swallows it (CasADi, as above), the next `stop()` raises it again, so a loop
that asks `stop()` after each solver call stops at once all the same.
`deferred()` holds signals back for the few milliseconds a run needs to close
its manifest.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from contextlib import contextmanager

log = logging.getLogger("oed")

# SIGHUP (POSIX only): a closed terminal or a lost ssh session stops the run as SIGTERM does
SIGNALS = (signal.SIGINT, signal.SIGTERM) + ((signal.SIGHUP,) if hasattr(signal, "SIGHUP") else ())
ENDING = SIGNALS[1:]  # the signals that end a command (SIGINT raises KeyboardInterrupt by itself)


class StopRequest:
    """A flag raised by the first SIGINT/SIGTERM/SIGHUP; callable: `stop()` is True once asked.

    `forced` turns true with the second signal, which raises KeyboardInterrupt;
    `stop()` raises it again from then on (in case C code swallowed the first one).
    """

    def __init__(self):
        self.requested = False
        self.forced = False
        self.signal_name = ""

    def __call__(self) -> bool:
        if self.forced:
            raise KeyboardInterrupt(f"second {self.signal_name}")
        return self.requested

    def handle(self, signum, frame):
        name = signal.Signals(signum).name
        if self.requested:
            self.forced = True
            raise KeyboardInterrupt(f"second {name}")
        self.requested = True
        self.signal_name = name
        try:  # the handler must never raise anything else into the code it interrupted
            log.warning(f"{name}: stopping after the current solver call and keeping what finished "
                        f"(press Ctrl-C again to stop at once)")
        except Exception:  # noqa: BLE001
            pass


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def stop_requests():
    """Handle SIGINT, SIGTERM and SIGHUP as stop requests inside the block (main thread only; elsewhere a no-op flag).
    An ignored SIGHUP (`nohup`) stays ignored."""
    stop = StopRequest()
    if not _in_main_thread():
        yield stop
        return
    previous = {s: signal.getsignal(s) for s in SIGNALS}
    previous = {s: h for s, h in previous.items() if not (s in ENDING[1:] and h is signal.SIG_IGN)}
    for s in previous:
        signal.signal(s, stop.handle)
    try:
        yield stop
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


@contextmanager
def deferred():
    """SIGINT, SIGTERM and SIGHUP held back inside the block (delivered when it ends), e.g. while closing a manifest.

    The handlers are swapped for one that only records the signal, then the
    recorded signals are raised again: unlike a thread's signal mask, this holds
    whichever thread of the process the signal arrives at (OpenBLAS's, Dask's).
    """
    if not _in_main_thread():
        yield
        return
    pending: list[int] = []
    previous = {s: signal.getsignal(s) for s in SIGNALS}
    for s in SIGNALS:
        signal.signal(s, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for signum in pending:
            signal.raise_signal(signum)


def _terminate(signum, frame):
    raise KeyboardInterrupt(signal.Signals(signum).name)


@contextmanager
def sigterm_as_interrupt():
    """Inside the block SIGTERM and SIGHUP raise KeyboardInterrupt like Ctrl-C, so a command stopped by them
    exits with 130 instead of being killed by the signal (each unless someone else already handles it, or it is
    ignored: `nohup` leaves SIGHUP ignored, and then it stays so)."""
    if not _in_main_thread():
        yield
        return
    taken = [s for s in ENDING if signal.getsignal(s) in (signal.SIG_DFL, None)]
    for s in taken:
        signal.signal(s, _terminate)
    try:
        yield
    finally:
        for s in taken:
            signal.signal(s, signal.SIG_DFL)


@contextmanager
def sigint_handled_by(handler):
    """Inside the block SIGINT goes to `handler`, the previous handler restored after; main thread only (signals
    can be set nowhere else)."""
    if not _in_main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def ctrl_c_raises():
    """Inside the block SIGINT raises KeyboardInterrupt, also in a process that inherited it ignored (a script
    that starts a command in the background with `&` leaves SIGINT ignored in it); main thread only."""
    return sigint_handled_by(signal.default_int_handler)


@contextmanager
def signals_ignored():
    """SIGINT, SIGTERM and SIGHUP ignored inside the block (the handlers restored after, nothing re-raised): a
    command's last line, printed as it stops, is not cut by one more Ctrl-C."""
    previous = {s: signal.getsignal(s) for s in SIGNALS}
    try:
        for s in previous:
            signal.signal(s, signal.SIG_IGN)
    except ValueError:  # not the main thread: signals cannot be set here, nor arrive
        pass
    try:
        yield
    finally:
        for s, handler in previous.items():
            try:
                signal.signal(s, handler if handler is not None else signal.SIG_DFL)
            except ValueError:
                pass


@contextmanager
def interrupted_quietly():
    """Inside the block SIGINT, SIGTERM and SIGHUP end the process at once with the line "oed: interrupted" and
    exit status 130 (for a command's start, while it imports its modules and has written nothing); only signals
    left at their default, main thread only. The handlers are restored after."""
    if not _in_main_thread():
        yield
        return

    def end(signum, frame):
        try:
            sys.stderr.write("oed: interrupted\n")
            sys.stderr.flush()
        finally:
            os._exit(130)

    taken = {s: h for s in SIGNALS if (h := signal.getsignal(s)) in (signal.default_int_handler, signal.SIG_DFL)}
    for s in taken:
        signal.signal(s, end)
    try:
        yield
    finally:
        for s, handler in taken.items():
            signal.signal(s, handler)


def ignore_signals() -> None:
    """SIGINT, SIGTERM and SIGHUP ignored from now on (a command that has said its last word and only exits)."""
    if _in_main_thread():
        for s in SIGNALS:
            signal.signal(s, signal.SIG_IGN)
