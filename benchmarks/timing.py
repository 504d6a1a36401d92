"""Timing helper shared by the benchmark scripts."""

import gc
import time

import numpy as np


def best_of(fn, repeats: int) -> float:
    """The shortest wall time of `repeats` calls of `fn`, each after a garbage collection."""
    best = np.inf
    for _ in range(repeats):
        gc.collect()
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best
