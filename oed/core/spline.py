"""Tensor-product cubic B-spline interpolation of grid fields, vectorized.

Used to evaluate a PDE solution between grid nodes. On a uniform grid of
spacing h the interpolant is C2, its values have error O(h^4) and its first
derivatives O(h^3) for smooth fields. End conditions are not-a-knot
(continuous third derivative at the first and last interior knots), so no
boundary behaviour of the field is assumed.
"""

from __future__ import annotations

import numpy as np


def coefficient_matrix(n_nodes: int) -> np.ndarray:
    """Inverse of the map from B-spline coefficients c_{-1..n} to node values and end conditions."""
    n_coef = n_nodes + 2
    a = np.zeros((n_coef, n_coef))
    for i in range(n_nodes):  # value at node i = (c_{i-1} + 4 c_i + c_{i+1}) / 6
        a[i, i : i + 3] = np.array([1.0, 4.0, 1.0]) / 6
    a[n_nodes, 0:5] = [1, -4, 6, -4, 1]  # not-a-knot at the first interior knot
    a[n_nodes + 1, -5:] = [1, -4, 6, -4, 1]  # and at the last
    inverse = np.linalg.inv(a)
    return inverse[:, :n_nodes]  # end-condition right-hand sides are zero


def fit_coefficients(values: np.ndarray, axes: tuple[int, int]) -> np.ndarray:
    """Spline coefficients of node values along two axes (same uniform grid on both)."""
    b = coefficient_matrix(values.shape[axes[0]])
    c = np.moveaxis(np.tensordot(b, values, axes=(1, axes[0])), 0, axes[0])
    c = np.moveaxis(np.tensordot(b, c, axes=(1, axes[1])), 0, axes[1])
    return c


def basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 4 uniform cubic B-spline weights at local coordinate u in [0, 1], and d/du."""
    u2, u3 = u * u, u * u * u
    w = np.stack([(1 - u) ** 3, 3 * u3 - 6 * u2 + 4, -3 * u3 + 3 * u2 + 3 * u + 1, u3], axis=-1) / 6
    dw = np.stack([-3 * (1 - u) ** 2, 9 * u2 - 12 * u, -9 * u2 + 6 * u + 3, 3 * u2], axis=-1) / 6
    return w, dw


def locate(s: np.ndarray, n_intervals: int) -> tuple[np.ndarray, np.ndarray]:
    """Interval index and local coordinate of grid coordinate s (in units of h)."""
    i = np.clip(np.floor(s).astype(int), 0, n_intervals - 1)
    return i, s - i
