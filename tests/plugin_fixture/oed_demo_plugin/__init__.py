"""A third-party `oed` plugin for the tests: the criterion "G".

G(M) = lambda_max(M^-1) = 1 / lambda_min(M), the largest variance of a linear
combination of the estimates with unit coefficients (the longest axis of the
confidence ellipsoid, squared). Minimized, like every `oed` criterion.
"""

from __future__ import annotations

import numpy as np

from oed import hookimpl
from oed.criteria import Criterion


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
