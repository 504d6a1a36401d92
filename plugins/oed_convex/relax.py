"""The convex relaxation itself: the conic program over the simplex solved by cvxpy (with its fallback
solver), and the equivalence theorem checked at its optimum."""

from __future__ import annotations

import math

import numpy as np

from oed.errors import SolverError
from oed_convex.setting import FALLBACK_SOLVER, SUPPORT_TOL


def solve_relaxation(form, unit: np.ndarray, prior: np.ndarray, cap: float | None, solver: str, say):
    """Solve the scaled relaxation over the simplex: X(u) = sum_k u_k unit_k + prior, with the criterion's
    convex form (`oed.core.criteria.ConvexForm`) as objective.

    Returns (u, cvxpy status, iterations, the form's constraints as solved (their duals set), solver used,
    note).
    """
    import cvxpy as cp  # deferred: checking a case must not import cvxpy

    k, m = unit.shape[0], unit.shape[1]
    u = cp.Variable(k, nonneg=True)
    flat = cp.reshape(unit.reshape(k, m * m).T @ u, (m, m), order="C") + prior
    # symmetric by construction (an extra symmetric variable tied by X == flat made Clarabel stall)
    x = (flat + flat.T) / 2
    constraints = [cp.sum(u) == 1]
    if cap is not None:
        constraints.append(u <= cap)
    objective, own = form.program(x, cp)
    problem = cp.Problem(objective, constraints + own)
    note = ""
    try:
        problem.solve(solver=solver)
    except cp.error.SolverError as exc:
        if solver == FALLBACK_SOLVER or FALLBACK_SOLVER not in cp.installed_solvers():
            raise SolverError(f"static_convex: cvxpy solver {solver} failed: {exc}") from None
        note = f"{solver} failed ({exc}); retried with {FALLBACK_SOLVER}"
        say(note)
        solver = FALLBACK_SOLVER
        try:
            problem.solve(solver=solver)
        except cp.error.SolverError as exc2:
            raise SolverError(f"static_convex: cvxpy solvers failed: {note}; {exc2}") from None
    status = str(problem.status)
    if u.value is None or status not in ("optimal", "optimal_inaccurate"):
        raise SolverError(f"static_convex: the relaxation was not solved (cvxpy status: {status})")
    stats = problem.solver_stats
    iterations = int(stats.num_iters) if stats is not None and stats.num_iters is not None else -1
    weights = np.clip(np.asarray(u.value, float), 0.0, None)
    if cap is not None:
        weights = np.minimum(weights, cap)
    weights /= weights.sum()
    return weights, status, iterations, own, solver, note


def equivalence_check(form, unit, u, prior, solved, cap):
    """The equivalence theorem (Kiefer & Wolfowitz; general form): at the optimum

        d_k = trace(G unit_k) <= sum_l u_l d_l   for every point k below the cap,

    with equality on the support; G is the convex form's matrix (X^-1 for D, X^-2 for A, the dual of
    X - t I >= 0 for E). Reported as ratios d_k / sum_l u_l d_l (1 at the optimum).
    """
    x = np.einsum("k,kij->ij", u, unit) + prior
    g = form.equivalence_matrix(x, solved)
    if g is None:
        return {"available": False}
    d = np.einsum("ij,kij->k", g, unit)
    base = float(u @ d)
    ratio = d / base
    free = np.ones(u.size, bool) if cap is None else u < cap * (1 - 1e-6)
    support = u > SUPPORT_TOL
    return {"max_ratio": float(ratio[free].max()) if free.any() else None,
            "support_ratio_min": float(ratio[support].min()), "support_ratio_max": float(ratio[support].max())}


def relaxed_efficiency(criterion, psi_relaxed, psi, m):
    """The rounded design's efficiency against the relaxed bound, in (0, 1] (the convex form's measure)."""
    if psi is None or not math.isfinite(psi):
        return 0.0
    return criterion.convex.efficiency(psi_relaxed, psi, m)

