"""The classical design criteria as an `oed` plugin; all are minimized.

- D: -log det M (eq. 10), the volume of the confidence ellipsoid.
- A: trace M^-1, the mean variance of the estimates.
- E: -lambda_min(M); minimizing it maximizes the smallest eigenvalue, i.e.
  shrinks the longest axis of the confidence ellipsoid.
- turing: Turing's measure of conditioning (1/m) ||M||_F ||M^-1||_F, which is
  >= 1 with equality exactly when M is a multiple of the identity. It does not
  change when M is scaled, so it rewards balance, not amount, of information:
  on Fig. 2a's setting its optimum has -log det M = 11.8 against 3.68 for the
  D-optimum. Use it with care, or with a prior FIM.
"""

from __future__ import annotations

import numpy as np

from oed import hookimpl
from oed.core.criteria import ConvexForm, Criterion


# -- smooth NLP formulations (eqs. 39-43 need Psi of the terminal FIM states) --

def _cholesky_factor(block, fim, shift=None):
    """Lower-triangular L with fim - shift I = L L^T; L_ii >= 0 keeps it unique."""
    import pyomo.environ as pyo  # deferred (all Pyomo imports here): only an NLP needs it

    m = len(fim)
    pairs = [(a, b) for a in range(m) for b in range(a + 1)]
    block.L = pyo.Var(pairs)
    for a in range(m):
        block.L[a, a].setlb(0.0)
    block.factor = pyo.Constraint(pairs, rule=lambda blk, a, b: sum(blk.L[a, c] * blk.L[b, c] for c in range(b + 1))
                                  == fim[a][b] - (shift if shift is not None and a == b else 0))
    return block.L


def _init_cholesky(block, guess):
    m = guess.shape[0]
    try:
        l0 = np.linalg.cholesky(guess)
    except np.linalg.LinAlgError:
        l0 = np.sqrt(max(np.trace(guess) / m, 1e-12)) * np.eye(m)
    for (a, b), var in block.L.items():
        var.set_value(max(float(l0[a, b]), var.lb) if a == b else float(l0[a, b]))


def _cholesky_inverse(block, L, m):
    """Lower-triangular W = L^-1 (L W = I), so M^-1 = W^T W; defined wherever L_ii > 0."""
    import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

    pairs = [(a, b) for a in range(m) for b in range(a + 1)]
    block.W = pyo.Var(pairs)
    block.inverse = pyo.Constraint(pairs, rule=lambda blk, a, b: sum(L[a, c] * blk.W[c, b] for c in range(b, a + 1))
                                   == (1.0 if a == b else 0.0))
    return block.W


def _init_cholesky_inverse(block, guess):
    _init_cholesky(block, guess)
    m = guess.shape[0]
    l0 = np.zeros((m, m))
    for (a, b), var in block.L.items():
        l0[a, b] = var.value
    w0 = np.linalg.inv(l0)
    for (a, b), var in block.W.items():
        var.set_value(float(w0[a, b]))


def _positive_definite_inverse(block, fim):
    """M = L L^T with L_ii >= 1e-10 and W = L^-1: M stays positive definite at every iterate.

    An unconstrained inverse X with M X = I would let Ipopt wander through indefinite
    M, where trace(M^-1) is unbounded below.
    """
    m = len(fim)
    L = _cholesky_factor(block, fim)
    for a in range(m):
        L[a, a].setlb(1e-10)
    return L, _cholesky_inverse(block, L, m)


# -- convex forms (for convex relaxations of the design, e.g. static_convex) --

class LogDet(ConvexForm):
    """D: maximize log det X; G = X^-1; efficiency (det M / det M_bound)^(1/m)."""

    def program(self, x, cp):
        return cp.Maximize(cp.log_det(x)), []

    def equivalence_matrix(self, x, constraints):
        return np.linalg.inv(x)

    def efficiency(self, psi_bound, psi, m):
        return float(np.exp(-(psi - psi_bound) / m))


class TraceInverse(ConvexForm):
    """A: minimize trace X^-1; G = X^-2; efficiency trace M_bound^-1 / trace M^-1."""

    def program(self, x, cp):
        return cp.Minimize(cp.tr_inv(x)), []

    def equivalence_matrix(self, x, constraints):
        inverse = np.linalg.inv(x)
        return inverse @ inverse

    def efficiency(self, psi_bound, psi, m):
        return float(psi_bound / psi)


class SmallestEigenvalue(ConvexForm):
    """E: maximize t with X - t I >= 0; G is that constraint's dual; efficiency lambda_min / lambda_min bound."""

    def program(self, x, cp):
        t = cp.Variable()
        return cp.Maximize(t), [x - t * np.eye(x.shape[0]) >> 0]

    def equivalence_matrix(self, x, constraints):
        dual = constraints[0].dual_value
        return None if dual is None else (np.asarray(dual, float) + np.asarray(dual, float).T) / 2

    def efficiency(self, psi_bound, psi, m):
        return float(psi / psi_bound)  # both Psi = -lambda_min < 0


class DOptimal(Criterion):
    """D-optimality: -log det M (eq. 10)."""

    name = "D"
    convex_in_fim = True  # -log det is convex on the positive definite matrices; G = -M^-1 exactly
    description = "-log det M (eq. 10)"
    convex = LogDet()

    def value(self, fim):
        sign, logdet = np.linalg.slogdet(fim)
        return -logdet if sign > 0 else np.inf

    def values(self, fims):
        sign, logdet = np.linalg.slogdet(fims)
        return np.where(sign > 0, -logdet, np.inf)

    def gradient(self, fim):
        return -np.linalg.inv(fim)

    def nlp_objective(self, fim, block, guess):
        import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

        L = _cholesky_factor(block, fim)
        for a in range(len(fim)):  # log needs L_ii > 0
            L[a, a].setlb(1e-10)
        self.nlp_initialize(block, guess)
        return -2 * sum(pyo.log(L[a, a]) for a in range(len(fim)))

    def nlp_initialize(self, block, guess):
        _init_cholesky(block, guess)


class AOptimal(Criterion):
    """A-optimality: trace M^-1."""

    name = "A"
    convex_in_fim = True  # trace M^-1 is convex on the positive definite matrices; G = -M^-2 exactly
    description = "trace M^-1"
    convex = TraceInverse()

    def values(self, fims):
        lam = np.linalg.eigvalsh(fims)
        with np.errstate(divide="ignore"):
            return np.where(lam[:, 0] > 0, np.sum(1.0 / np.where(lam > 0, lam, 1.0), axis=1), np.inf)

    def value(self, fim):
        return float(np.trace(np.linalg.inv(fim)))

    def gradient(self, fim):
        inv = np.linalg.inv(fim)
        return -inv @ inv

    def nlp_objective(self, fim, block, guess):
        _, W = _positive_definite_inverse(block, fim)
        self.nlp_initialize(block, guess)
        return sum(w**2 for w in W.values())  # trace(W^T W) = ||W||_F^2

    def nlp_initialize(self, block, guess):
        _init_cholesky_inverse(block, guess)


class EOptimal(Criterion):
    """E-optimality: -lambda_min(M), minimized."""

    name = "E"
    convex_in_fim = True  # -lambda_min is convex; -v v^T for any unit eigenvector v of lambda_min is a subgradient
    description = "-lambda_min(M) (maximizes the smallest eigenvalue)"
    convex = SmallestEigenvalue()

    def values(self, fims):
        return 0.0 - np.linalg.eigvalsh(fims)[:, 0]

    def value(self, fim):
        return 0.0 - float(np.linalg.eigvalsh(fim)[0])  # 0.0 - : never print "-0"

    def gradient(self, fim):
        # Exact where the smallest eigenvalue is simple.
        _, vectors = np.linalg.eigh(fim)
        v = vectors[:, 0]
        return -np.outer(v, v)

    def nlp_objective(self, fim, block, guess):
        import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

        block.lam = pyo.Var()
        _cholesky_factor(block, fim, shift=block.lam)
        self.nlp_initialize(block, guess)
        return -block.lam

    def nlp_initialize(self, block, guess):
        lam0 = 0.9 * float(np.linalg.eigvalsh(guess)[0])  # keeps M - lam I positive definite
        block.lam.set_value(lam0)
        _init_cholesky(block, guess - lam0 * np.eye(guess.shape[0]))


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

    def nlp_objective(self, fim, block, guess):
        import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

        m = len(fim)
        _, W = _positive_definite_inverse(block, fim)
        self.nlp_initialize(block, guess)
        inverse = [[sum(W[c, a] * W[c, b] for c in range(max(a, b), m)) for b in range(m)] for a in range(m)]
        norm = pyo.sqrt(sum(fim[a][b] ** 2 for a in range(m) for b in range(m)))
        norm_inv = pyo.sqrt(sum(inverse[a][b] ** 2 for a in range(m) for b in range(m)))
        return norm * norm_inv / m

    def nlp_initialize(self, block, guess):
        _init_cholesky_inverse(block, guess)


CRITERIA = {c.name: c for c in (DOptimal, AOptimal, EOptimal, Turing)}


@hookimpl
def oed_criteria():
    return dict(CRITERIA)
