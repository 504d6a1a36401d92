"""A third-party `oed` plugin for the tests: the criterion "G" and the transcription "stay_put".

G(M) = lambda_max(M^-1) = 1 / lambda_min(M), the largest variance of a linear
combination of the estimates with unit coefficients (the longest axis of the
confidence ellipsoid, squared). Minimized, like every `oed` criterion.
"""

from __future__ import annotations

import numpy as np

from oed import hookimpl
from oed.criteria import Criterion
from oed.design import Design


class GLike(Criterion):
    """G-like: lambda_max(M^-1) = 1/lambda_min(M)."""

    name = "G"
    description = "lambda_max(M^-1) = 1/lambda_min(M)"

    def value(self, fim):
        lam = float(np.linalg.eigvalsh(fim)[0])
        return 1.0 / lam if lam > 0 else np.inf

    def gradient(self, fim):
        # d(1/lambda) = -dlambda / lambda^2 and dlambda = v^T dM v for a
        # simple smallest eigenvalue with unit eigenvector v.
        values, vectors = np.linalg.eigh(fim)
        v = vectors[:, 0]
        return -np.outer(v, v) / values[0] ** 2


@hookimpl
def oed_criteria():
    return {"G": GLike}


class StayPut:
    """Keeps every sensor at its start: the smallest transcription the contract allows."""

    def __init__(self):  # no options, no progress flag
        pass

    def optimize(self, problem):  # no on_start
        times = np.array([0.0, problem.horizon])
        positions = np.repeat(problem.initial_positions[:, None, :], 2, axis=1)
        return Design.from_trajectories(problem, problem.hifi_fim(times, positions), status="not optimized",
                                        optimal=True, iterations=0, times=times, positions=positions,
                                        controls=np.zeros((len(positions), 2, 0)), states=positions)


@hookimpl
def oed_transcriptions():
    return {"stay_put": StayPut}
