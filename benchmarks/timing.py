"""Timing helpers shared by the benchmark scripts."""

import gc
import os
import platform
import time

import numpy as np


def best_of(fn, repeats: int = 5) -> float:
    """The shortest wall time of `repeats` calls of `fn`, each after a garbage collection."""
    best = np.inf
    for _ in range(repeats):
        gc.collect()
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def machine_line() -> str:
    """The package, Python, cores, thread setting and load average a timing was taken with."""
    import oed

    return (f"oed {oed.__version__}, Python {platform.python_version()}, {os.cpu_count()} cores, "
            f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, load average "
            f"{', '.join(f'{v:.1f}' for v in os.getloadavg())}")


def timed_online_run(experiment, loop=None) -> tuple[float, list]:
    """An online experiment run through its loop (`oed.closedloop.loop.Loop`, made here unless given): (seconds of
    the loop's set-up, the segment records)."""
    from oed.closedloop.loop import Loop

    loop = Loop(experiment) if loop is None else loop
    clock = time.perf_counter()
    loop.setup()
    setup = time.perf_counter() - clock
    rows = []
    while not loop.done:
        rows.append(loop.make_step())
    return setup, rows
