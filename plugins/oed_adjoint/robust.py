"""The reduced-space objective of a robust design ([design.robust], `oed.core.robust`): one `Objective` per
planning sample theta_k (each its own PDE solves and adjoints), the exact aggregate over their Psi with a
subgradient sum_k dR/dPsi_k grad Psi_k (`oed.core.robust.combine`), and for worst and cvar, which are not smooth,
the per-sample values and gradients that the planner's epigraph form takes as constraint rows (`per_sample`)."""

from __future__ import annotations

import numpy as np

from oed.core.problem import DesignProblem
from oed.core.robust import combine, needs_epigraph
from oed.errors import InputError


class RobustObjective:
    """R(Psi(z, theta_1), ..., Psi(z, theta_K)) and a subgradient, as `Objective` offers Psi and its gradient;
    `epigraph`: R is not smooth, so SLSQP minimizes its epigraph form over `per_sample` instead."""

    def __init__(self, problem: DesignProblem, feasible, window, prior, objective_type):
        spec = problem.robust
        if spec.lose:
            raise InputError("design.robust.lose", "the reduced_space planner plans no lost vehicles: lose needs "
                             "the global phase's own polish (designs whose knots express the problem)")
        self.parts = [objective_type(sub, feasible, sub.theta, window, prior) for sub in problem.sample_problems()]
        self.weights, self.aggregate = spec.draw().weights, spec.aggregate
        self.reference = problem.robust_reference if spec.relative else None
        if spec.relative and self.reference is None:
            raise InputError("design.robust.relative", "relative scores need Psi*(theta_k) at each sample first")
        self.epigraph = needs_epigraph(self.aggregate, 1)

    def _combined(self, z):
        psi = np.array([[part.value(z)] for part in self.parts])
        value, coefficients, _ = combine(psi, self.weights, self.aggregate, self.reference)
        return value, coefficients[:, 0]

    def value(self, z) -> float:
        return self._combined(z)[0]

    def gradient(self, z) -> np.ndarray:
        _, coefficients = self._combined(z)
        return sum(c * part.gradient(z) for c, part in zip(coefficients, self.parts) if c != 0.0)

    def per_sample(self, z) -> tuple[np.ndarray, np.ndarray]:
        """Psi (K, 1) of each sample and its gradient (K, 1, n): a PDE solve and an adjoint per sample."""
        psi = np.array([[part.value(z)] for part in self.parts])
        grads = np.array([[part.gradient(z) if np.isfinite(v) else np.zeros(np.size(z))]
                          for part, (v,) in zip(self.parts, psi)])
        return psi, grads

    @property
    def counts(self) -> dict:
        return {key: sum(p.counts[key] for p in self.parts) for key in self.parts[0].counts}

    @property
    def seconds(self) -> dict:
        return {key: sum(p.seconds[key] for p in self.parts) for key in self.parts[0].seconds}
