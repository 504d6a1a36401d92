"""Fisher information of a sensor fleet (eq. 8) and the svec/Smat maps (eq. 32).

M = sum_j (1/sigma_j^2) int_T g(x_j(t), t) g(x_j(t), t)^T dt.  With sigma_j = 1
this is eq. 8 as printed. The time integral is the trapezoidal rule on the
solution's own time nodes (error O(dt^2), the order of the time stepping); over
a window [t0, tf] it runs on the nodes inside it plus t0 and tf
(`quadrature_nodes`), so FIMs of adjacent windows that meet at a node add up to
the FIM of their union.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from oed.core.fleet import Sensor
from oed.core.geometry import Window
from oed.core.model import Solution
from oed.errors import InputError


def information_rate(solution: Solution, sensors: Sequence[Sensor], t: np.ndarray) -> np.ndarray:
    """Integrand of eq. 8, sum_j g g^T / sigma_j^2, at times t: shape (len(t), m, m)."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    m = len(solution.parameter_names)
    rate = np.zeros((t.size, m, m))
    for sensor in sensors:
        g = solution.evaluate(sensor.path.position(t), t).g
        rate += np.einsum("ti,tj->tij", g, g) / sensor.sigma**2
    return rate


def quadrature_nodes(solution: Solution, window: Window | None = None) -> np.ndarray:
    """The time nodes of eq. 8's trapezoidal rule: the solution's, or `window.nodes` of them.

    Weights: `trapezoid_weights` of these nodes. A window must lie inside the solution's.
    """
    if window is None:
        return np.asarray(solution.times, dtype=float)
    if not isinstance(window, Window):
        raise InputError("window", f"must be an oed.core.geometry.Window, got {type(window).__name__}")
    span = solution.window
    tol = 1e-12 * max(1.0, abs(span.tf))
    if window.t0 < span.t0 - tol or window.tf > span.tf + tol:
        raise InputError("window", f"{window} must lie inside the solution's time span {span}")
    return window.nodes(solution.times)


def fisher_information(solution: Solution, sensors: Sequence[Sensor], window: Window | None = None) -> np.ndarray:
    """The FIM of eq. 8 (scaled by 1/sigma^2 per sensor) over the solution's horizon, or over `window`."""
    t = quadrature_nodes(solution, window)
    return np.trapezoid(information_rate(solution, sensors, t), t, axis=0)


def trapezoid_weights(t: np.ndarray) -> np.ndarray:
    """Weights w with sum_k w_k f(t_k) = np.trapezoid(f, t): the time rule of eq. 8 here."""
    dt = np.diff(np.asarray(t, dtype=float))
    weights = np.zeros(dt.size + 1)
    weights[:-1] += dt / 2
    weights[1:] += dt / 2
    return weights


def static_fim_and_gradient(solution: Solution, points: np.ndarray, sigmas: np.ndarray,
                            window: Window | None = None) -> tuple[np.ndarray, np.ndarray]:
    """FIM of stationary sensors at `points` (N, d) and its derivative in each coordinate.

    Returns M (m, m), as `fisher_information` computes it (over the window), and dM (N, d, m, m) with
    dM[j, k] = (1/sigma_j^2) int (dg/dx_k g^T + g dg/dx_k^T) dt at x_j, by the same rule.
    """
    t = quadrature_nodes(solution, window)
    weights = trapezoid_weights(t)
    points = np.atleast_2d(np.asarray(points, dtype=float))
    n, d = points.shape
    values = solution.evaluate(np.tile(points, (t.size, 1)), np.repeat(t, n), gradient=True)
    m = values.g.shape[-1]
    g = values.g.reshape(t.size, n, m)
    dg = values.dg.reshape(t.size, n, m, d)
    precision = 1.0 / np.asarray(sigmas, dtype=float) ** 2
    fim = np.einsum("t,j,tja,tjb->ab", weights, precision, g, g)
    half = np.einsum("t,j,tjak,tjb->jkab", weights, precision, dg, g)
    return fim, half + half.transpose(0, 1, 3, 2)


def svec(a: np.ndarray) -> np.ndarray:
    """Stack the lower triangle column by column (eq. 32): A11, A21, ..., Am1, A22, ..."""
    a = np.asarray(a)
    m = a.shape[-1]
    rows, cols = lower_triangle_indices(m)
    return a[..., rows, cols]


def smat(v: np.ndarray) -> np.ndarray:
    """The symmetric matrix A with svec(A) = v."""
    v = np.asarray(v)
    m = int(round((np.sqrt(8 * v.shape[-1] + 1) - 1) / 2))
    if m * (m + 1) // 2 != v.shape[-1]:
        raise ValueError(f"length {v.shape[-1]} is not m(m+1)/2 for any m")
    rows, cols = lower_triangle_indices(m)
    a = np.zeros(v.shape[:-1] + (m, m), dtype=v.dtype)
    a[..., rows, cols] = v
    a[..., cols, rows] = v
    return a


def lower_triangle_indices(m: int) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of the lower triangle in svec order (column-major)."""
    cols, rows = np.triu_indices(m)  # row-major upper triangle = column-major lower triangle
    return rows, cols
