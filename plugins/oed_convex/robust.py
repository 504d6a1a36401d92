"""Robust stationary designs ([design.robust], `oed.core.robust`) as one convex problem over the samples.

At samples theta_k (weights w_k, k = 1..S) the candidate FIMs M_{k,j} differ, but each sample's relaxed FIM
M_k(u) = P sum_j u_j M_{k,j} + M_prior is affine in the same weights u, so each sample's convex form
f_k(u) (-log det M_k for D, trace M_k^-1 for A, -lambda_min for E) is convex in u, and so is the aggregate:

    expected:  sum_k w_k f_k(u)
    worst:     min t  subject to  t >= f_k(u) - r_k          (every k with w_k > 0)
    cvar:      min t + (1/alpha) sum_k w_k z_k  subject to  z_k >= f_k(u) - r_k - t, z_k >= 0
               (Rockafellar & Uryasev, 2000)

with r_k = Psi*(theta_k) where scores are relative (the driver's references) and 0 otherwise. One common scale
X = M / s serves every sample, so the program's f_k differ from Psi_k by the same constant for D (m log s)
and by the same positive factor for A and E: the argmin is the aggregate's. Relative scores need the constant
shift and are planned for D only.

The samples' FIMs stacked block-diagonally, diag(M_1, ..., M_S) of size S m, carry the whole problem, so the
planner's stages run unchanged on the stack: `RobustForm` is the convex form of the aggregate over the diagonal
blocks (its equivalence matrix diag(lambda_k G_k), lambda_k = w_k for expected, the epigraph rows' duals for
worst and cvar), and `RobustCriterion` the exact aggregate of the blocks' criterion values for the rounding, the
exchange polish and the off-grid refinement, which minimizes worst and cvar in their exact epigraph form over the
blocks' values and gradients (`RobustCriterion.per_sample_and_gradients`, `oed.core.robust.epigraph_minimize`).
"""

from __future__ import annotations

import math

import numpy as np

from oed.core.criteria import ConvexForm
from oed.core.robust import Aggregate, combine, needs_epigraph
from oed.errors import InputError


def stack(blocks) -> np.ndarray:
    """diag(B_1, ..., B_S) of S arrays (..., m, m): (..., S m, S m)."""
    blocks = [np.asarray(b, float) for b in blocks]
    m, count = blocks[0].shape[-1], len(blocks)
    out = np.zeros(blocks[0].shape[:-2] + (count * m, count * m))
    for k, b in enumerate(blocks):
        out[..., k * m:(k + 1) * m, k * m:(k + 1) * m] = b
    return out


def blocks_of(matrices: np.ndarray, m: int) -> np.ndarray:
    """The diagonal blocks (..., S, m, m) of stacked matrices (..., S m, S m)."""
    count = matrices.shape[-1] // m
    return np.stack([matrices[..., k * m:(k + 1) * m, k * m:(k + 1) * m] for k in range(count)], axis=-3)


class RobustForm(ConvexForm):
    """The aggregate's convex program over the diagonal blocks of a stacked X (module docstring)."""

    def __init__(self, base: ConvexForm, m: int, weights: np.ndarray, aggregate: Aggregate,
                 reference: np.ndarray | None):
        self.base, self.m, self.weights, self.aggregate = base, m, np.asarray(weights, float), aggregate
        self.reference = np.zeros(len(self.weights)) if reference is None else np.asarray(reference, float)
        self.rows, self.own = [], []

    def program(self, x, cp):
        terms, extra = [], []
        self.own = []
        for k in range(len(self.weights)):
            objective, own = self.base.program(x[k * self.m:(k + 1) * self.m, k * self.m:(k + 1) * self.m], cp)
            terms.append(objective.args[0] if isinstance(objective, cp.Minimize) else -objective.args[0])
            self.own.append(own)
            extra += own
        live = [k for k in range(len(terms)) if self.weights[k] > 0]
        if self.aggregate.kind == "expected":
            self.rows = []
            return cp.Minimize(sum(self.weights[k] * terms[k] for k in live)), extra
        t = cp.Variable()
        if self.aggregate.kind == "worst":
            self.rows = [(k, terms[k] - self.reference[k] <= t) for k in live]
            return cp.Minimize(t), extra + [row for _, row in self.rows]
        z = cp.Variable(len(live), nonneg=True)
        self.rows = [(k, terms[k] - self.reference[k] - t <= z[i]) for i, k in enumerate(live)]
        objective = t + sum(self.weights[k] * z[i] for i, k in enumerate(live)) / self.aggregate.alpha
        return cp.Minimize(objective), extra + [row for _, row in self.rows]

    def multipliers(self) -> np.ndarray | None:
        """lambda_k: the aggregate's derivative in f_k at the solved program (w_k, or the epigraph rows' duals)."""
        if self.aggregate.kind == "expected":
            return self.weights.copy()
        out = np.zeros(len(self.weights))
        for k, row in self.rows:
            if row.dual_value is None:
                return None
            out[k] = max(float(np.asarray(row.dual_value).ravel()[0]), 0.0)
        return out

    def equivalence_matrix(self, x, constraints):
        lam = self.multipliers()
        if lam is None or any(self.own):  # a form with its own rows (E) has its G in their duals, already scaled
            return None
        blocks = blocks_of(np.asarray(x, float), self.m)
        return stack([lam[k] * self.base.equivalence_matrix(blocks[k], []) for k in range(len(lam))])

    def efficiency(self, psi_bound, psi, m):
        return self.base.efficiency(psi_bound, psi, self.m)


class RobustCriterion:
    """The exact aggregate of a criterion over the diagonal blocks of stacked FIMs (`values`, for rounding and
    polish; `value` and a subgradient `gradient`), and for the off-grid refinement of a non-smooth aggregate
    (`epigraph`) the blocks' values and gradients (`per_sample_and_gradients`)."""

    def __init__(self, base, m: int, weights: np.ndarray, aggregate: Aggregate, reference: np.ndarray | None,
                 form: RobustForm):
        self.base, self.m, self.weights, self.aggregate, self.reference = base, m, weights, aggregate, reference
        self.name, self.convex = base.name, form
        self.epigraph = needs_epigraph(aggregate, 1)

    def per_sample(self, fims: np.ndarray) -> np.ndarray:
        """Psi of each block: (n, S) from stacked FIMs (n, S m, S m)."""
        blocks = blocks_of(fims, self.m)
        return self.base.values(blocks.reshape(-1, self.m, self.m)).reshape(blocks.shape[:2])

    def values(self, fims: np.ndarray) -> np.ndarray:
        return np.array([combine(row[:, None], self.weights, self.aggregate, self.reference)[0]
                         for row in self.per_sample(np.asarray(fims, float))])

    def value(self, fim: np.ndarray) -> float:
        return self._exact(fim)[0]

    def gradient(self, fim: np.ndarray) -> np.ndarray:
        return self._exact(fim)[1]

    def per_sample_and_gradients(self, fim: np.ndarray, dfim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Psi (S, 1) of each block of a stacked FIM and its gradient (S, 1, n) through dfim (n, S m, S m)."""
        blocks, dblocks = blocks_of(np.asarray(fim, float), self.m), blocks_of(np.asarray(dfim, float), self.m)
        psi = np.array([self.base.value(b) for b in blocks])
        grads = np.array([np.einsum("ab,jab->j", self.base.gradient(b), dblocks[:, k]) if np.isfinite(v)
                          else np.zeros(dfim.shape[0]) for k, (b, v) in enumerate(zip(blocks, psi))])
        return psi[:, None], grads[:, None]

    def _exact(self, fim: np.ndarray) -> tuple[float, np.ndarray]:
        blocks = blocks_of(np.asarray(fim, float), self.m)
        psi = self.base.values(blocks)
        value, outer, _ = combine(psi[:, None], self.weights, self.aggregate, self.reference)
        if not math.isfinite(value):
            return math.inf, np.zeros_like(fim)
        return value, stack([outer[k, 0] * self.base.gradient(blocks[k]) for k in range(len(blocks))])


def robust_criterion(problem, criterion, m: int) -> RobustCriterion:
    """The stacked problem's criterion for a DesignProblem with [design.robust]; InputError (one line) for what
    static_convex cannot plan: lost vehicles, relative scores without Psi*(theta_k) or with a criterion other
    than D (module docstring)."""
    spec = problem.robust
    if spec.lose:
        raise InputError("design.robust.lose", "static_convex cannot plan for lost sensors (the worst lost set "
                         "is not convex in the weights); use lose = 0 or the reduced_space planner")
    reference = None
    if spec.relative:
        if criterion.name != "D":
            raise InputError("design.robust.relative", f"static_convex plans relative scores for criterion D only "
                             f"(its program differs from Psi by one constant), got {criterion.name!r}")
        if problem.robust_reference is None:
            raise InputError("design.robust.relative", "static_convex needs Psi*(theta_k) at every sample: plan "
                             "through `oed run` / oed.optimize, which finds them by the global phase")
        reference = np.asarray(problem.robust_reference, float)
    drawn = spec.draw()
    form = RobustForm(criterion.convex, m, drawn.weights, spec.aggregate, reference)
    return RobustCriterion(criterion, m, drawn.weights, spec.aggregate, reference, form)
