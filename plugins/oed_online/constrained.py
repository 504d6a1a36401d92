"""The constrained Gauss-Newton step of the least-squares estimator (`oed_online.estimator`): the step
minimizing the linearized residual subject to the model's linear admissible set, by Lawson and Hanson's
reduction to non-negative least squares, and the projection of a point into that set."""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls

from oed.core.model import LinearConstraints
from oed.errors import InputError

__all__ = ["constrained_gauss_newton_step", "least_distance", "project_inside"]


def constrained_gauss_newton_step(jac: np.ndarray, residual: np.ndarray, constraints: LinearConstraints | None,
                                  theta: np.ndarray) -> tuple[np.ndarray, tuple[str, ...]]:
    """The step delta minimizing ||r + J delta|| subject to G (theta + delta) >= b, and the active rows' labels.

    Lawson and Hanson's reduction (Solving Least Squares Problems, 1974, ch. 23), exact in finitely many
    steps: with J = Q R and z = R delta + Q^T r, ||r + J delta||^2 = ||z||^2 + const, so the problem is
    the least-distance program min ||z|| s.t. (G R^-1) z >= h, h = b - G theta + G R^-1 Q^T r; its solution
    is z = -e[:m] / e[m] with e = E u - f of the non-negative least squares u = argmin_{u >= 0} ||E u - f||,
    E = [(G R^-1)^T; h^T], f = (0, ..., 0, 1). J must have full column rank.
    """
    q, r = np.linalg.qr(jac)
    qtr = q.T @ residual
    free = -np.linalg.solve(r, qtr)
    if constraints is None:
        return free, ()
    slack = constraints.slack(theta)
    if np.all(constraints.matrix @ free + slack >= 0):
        return free, ()
    g = np.linalg.solve(r.T, constraints.matrix.T).T  # G R^-1
    z = least_distance(g, -slack + g @ qtr)
    delta = np.linalg.solve(r, z - qtr)
    activity = constraints.matrix @ delta + slack
    # A row is active where the step ends on it to the precision the step is computed with: its error is
    # relative to the sizes of theta and of the free step (all of theta enters every row's slack through the
    # solve), not to the row's own terms, which may be tiny (kappa(0, 0) = theta_1 = 1e-6).
    scale = np.linalg.norm(constraints.matrix, axis=1) * (np.linalg.norm(theta) + np.linalg.norm(free)) \
        + np.abs(constraints.lower)
    active = tuple(label for label, a, s in zip(constraints.labels, activity, scale)
                   if a <= 1e-9 * max(s, 1e-300))
    return delta, active


def least_distance(matrix: np.ndarray, h: np.ndarray) -> np.ndarray:
    """z minimizing ||z|| subject to matrix @ z >= h, by Lawson and Hanson's reduction to non-negative least
    squares: z = -e[:m] / e[m] with e = E u - f, u = argmin_{u >= 0} ||E u - f||, E = [matrix^T; h^T],
    f = (0, ..., 0, 1)."""
    m = matrix.shape[1]
    e_matrix = np.vstack([matrix.T, h[None, :]])
    f = np.zeros(m + 1)
    f[-1] = 1.0
    u, _ = nnls(e_matrix, f, maxiter=50 * (m + 1) + 10 * len(h))
    e = e_matrix @ u - f
    if not abs(e[-1]) > 1e-14:  # E u = f solvable: the constraints contradict each other
        raise InputError("model.admissible_constraints", "the admissible set is empty")
    return -e[:m] / e[-1]


def project_inside(constraints: LinearConstraints, theta: np.ndarray) -> np.ndarray:
    """The point of {G theta >= b} nearest to theta, with every slack >= 0 as `constraints.slack` computes it.

    The Euclidean projection is a least-distance program (`least_distance`); what its rounding leaves
    outside is pushed in along the violated rows' normals by a margin that doubles from one ulp of the
    row's size until every row holds (a few ulps in practice).
    """
    theta = np.asarray(theta, dtype=float)
    slack = constraints.slack(theta)
    if np.all(slack >= 0):
        return theta
    inside = theta + least_distance(constraints.matrix, -slack)
    row_size = np.abs(constraints.matrix) @ np.abs(inside) + np.abs(constraints.lower)
    for doubling in range(60):
        slack = constraints.slack(inside)
        violated = slack < 0
        if not np.any(violated):
            return inside
        margin = np.finfo(float).eps * row_size[violated] * 2.0 ** doubling
        push, *_ = np.linalg.lstsq(constraints.matrix[violated], margin - slack[violated], rcond=None)
        inside = inside + push
    raise InputError("model.admissible_constraints", f"theta = {theta.tolist()} cannot be brought inside the "
                     "admissible set (its rows may contradict each other)")
