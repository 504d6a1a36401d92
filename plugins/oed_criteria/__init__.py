"""The classical design criteria as an `oed` plugin; all are minimized.

- D: -log det M (eq. 10), the volume of the confidence ellipsoid.
- A: trace M^-1, the mean variance of the estimates.
- E: -lambda_min(M); minimizing it maximizes the smallest eigenvalue, i.e.
  shrinks the longest axis of the confidence ellipsoid.
- turing: Turing's measure of conditioning (1/m) ||M||_F ||M^-1||_F, which is
  >= 1 with equality exactly when M is a multiple of the identity.
"""

from __future__ import annotations

import numpy as np

from oed import hookimpl
from oed.criteria import Criterion


class DOptimal(Criterion):
    """D-optimality: -log det M (eq. 10)."""

    name = "D"
    description = "-log det M (eq. 10)"

    def value(self, fim):
        sign, logdet = np.linalg.slogdet(fim)
        return -logdet if sign > 0 else np.inf

    def gradient(self, fim):
        return -np.linalg.inv(fim)


class AOptimal(Criterion):
    """A-optimality: trace M^-1."""

    name = "A"
    description = "trace M^-1"

    def value(self, fim):
        return float(np.trace(np.linalg.inv(fim)))

    def gradient(self, fim):
        inv = np.linalg.inv(fim)
        return -inv @ inv


class EOptimal(Criterion):
    """E-optimality: -lambda_min(M), minimized."""

    name = "E"
    description = "-lambda_min(M) (maximizes the smallest eigenvalue)"

    def value(self, fim):
        return -float(np.linalg.eigvalsh(fim)[0])

    def gradient(self, fim):
        # Exact where the smallest eigenvalue is simple.
        _, vectors = np.linalg.eigh(fim)
        v = vectors[:, 0]
        return -np.outer(v, v)


class Turing(Criterion):
    """Turing's measure of conditioning (1/m)||M||_F ||M^-1||_F (1 iff M = cI)."""

    name = "turing"
    description = "(1/m) ||M||_F ||M^-1||_F, Turing's measure of conditioning"

    def value(self, fim):
        m = fim.shape[0]
        return float(np.linalg.norm(fim) * np.linalg.norm(np.linalg.inv(fim)) / m)

    def gradient(self, fim):
        m = fim.shape[0]
        inv = np.linalg.inv(fim)
        norm, norm_inv = np.linalg.norm(fim), np.linalg.norm(inv)
        # d||M^-1||_F = -tr(M^-3 dM) / ||M^-1||_F for symmetric M
        return (norm_inv * fim / norm - norm * (inv @ inv @ inv) / norm_inv) / m


CRITERIA = {c.name: c for c in (DOptimal, AOptimal, EOptimal, Turing)}


@hookimpl
def oed_criteria():
    return dict(CRITERIA)
