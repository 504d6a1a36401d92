"""Bounds on the diffusion solution's field for certificates of sensor designs (`oed.certify`).

Between nodes, g is a tensor-product cubic B-spline in space whose coefficients are linear in time between
steps (`DiffusionSolution.evaluate`). At one time, on the spline interval [i, i+1] x [j, j+1] (units of h):

- g is a convex combination of the coefficient vectors c[i..i+3, j..j+3] (the weights are >= 0 and sum to 1);
- d2g/dx1^2 is n^2 times a convex combination of the second differences c[a+2, b] - 2 c[a+1, b] + c[a, b],
  a = i..i+1, b = j..j+3 (linear times cubic B-splines); likewise d2g/dx2^2; d2g/dx1 dx2 is n^2 times one of the
  mixed differences (c[a+1, b+1] - c[a+1, b] - c[a, b+1] + c[a, b]), a = i..i+2, b = j..j+2 (quadratic x
  quadratic).

So the largest Euclidean norm of those differences bounds each second derivative on the closed interval, for the
spline as computed (up to roundoff): no smoothness of the PDE's solution is assumed. The boundary's Dirichlet
zeros, which `evaluate` imposes exactly, equal the spline there to roundoff.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from oed.certificate.field import FieldBounds
from oed.core import spline

HOW = ("the solution's cubic B-spline in space (coefficients linear in time between steps): its second "
       "derivatives on each spline interval bounded by the largest second differences of its coefficients "
       "(the convex-hull property of B-splines; exact for the spline as computed)")


def field_bounds(solution, times, points1, points2):
    """g and dg/dx at points1 x points2 at `times`, and second-derivative bounds on every spline interval."""
    times = np.asarray(times, dtype=float)
    points1, points2 = np.asarray(points1, dtype=float), np.asarray(points2, dtype=float)
    solution._check_points(np.column_stack([points1, np.full(points1.size, 0.5)]))
    solution._check_points(np.column_stack([np.full(points2.size, 0.5), points2]))
    k, w = solution._time_location(times)
    coef = solution._coef[..., 1:]  # (nt+1, c, c, m): the sensitivities' coefficients
    blended = (1 - w)[:, None, None, None] * coef[k] + w[:, None, None, None] * coef[k + 1]  # (Q, c, c, m)
    n = solution.n_intervals
    by_field = np.ascontiguousarray(np.moveaxis(blended, 3, 0))  # (m, Q, c, c)
    values1, slopes1 = _basis_rows(points1, n, blended.shape[1])
    values2, slopes2 = _basis_rows(points2, n, blended.shape[2])

    def right(x, rows):  # x (m, Q, n1, c) times rows^T along the last axis, as one 2-d product
        return (x.reshape(-1, x.shape[-1]) @ rows.T).reshape(x.shape[:-1] + (rows.shape[0],))

    along1 = values1 @ by_field  # (m, Q, n1, c)
    g, dg2 = right(along1, values2), right(along1, slopes2)
    dg1 = right(slopes1 @ by_field, values2)
    on_edge1 = (points1 <= 0.0) | (points1 >= 1.0)
    on_edge2 = (points2 <= 0.0) | (points2 >= 1.0)
    g[:, :, on_edge1, :] = 0.0  # the Dirichlet zeros, as evaluate gives them
    g[:, :, :, on_edge2] = 0.0

    def norm(x):
        return np.sqrt(np.sum(x * x, axis=-1))

    def window_max(values, shape):
        out = sliding_window_view(values, shape[0], axis=1).max(axis=-1)
        return sliding_window_view(out, shape[1], axis=2).max(axis=-1)

    d11 = window_max(norm(np.diff(blended, 2, axis=1)), (2, 4))
    d22 = window_max(norm(np.diff(blended, 2, axis=2)), (4, 2))
    d12 = window_max(norm(np.diff(np.diff(blended, axis=1), axis=2)), (3, 3))
    curvature = n * n * np.stack([d11, d12, d22], axis=-1)  # (Q, n, n, 3)
    edges = np.linspace(0.0, 1.0, n + 1)
    return FieldBounds(g, dg1, dg2, edges, edges.copy(), curvature, HOW)


def _basis_rows(points: np.ndarray, n: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """(values, d/dx) (P, count): the cubic B-spline weights of each point on the coefficients, as `evaluate`."""
    i, u = spline.locate(points * n, n)
    b, db = spline.basis(u)
    values = np.zeros((points.size, count))
    slopes = np.zeros((points.size, count))
    rows = np.arange(points.size)
    for a in range(4):
        values[rows, i + a] = b[:, a]
        slopes[rows, i + a] = n * db[:, a]
    return values, slopes
