"""How far apart n vehicles can be in a box: the feasibility of a minimum distance (eq. 16), before any solve.

Vehicles that must stay R apart at every time must be R apart at the start,
and if n points R apart fit in the region they can simply stay there, so a
minimum distance R is feasible exactly when R <= D_n, the largest minimum
pairwise distance of n points in the region (the "maximin" or spreading-points
problem). D_1 = inf, D_2 is the diagonal; for 3 <= n <= MAX_EXACT, D_n is
computed by maximizing t subject to |p_i - p_j| >= t (SLSQP from several
deterministic starts: a grid-like spread and seeded random ones), which finds
the known values (sqrt(6) - sqrt(2) = 1.0353 for 3 points in the unit square, 1 for
4, sqrt(2)/2 for 5, 0.6009 for 6; tested); a found spread is feasible, so it
never refuses a distance it has shown to fit; for larger n only the area bound
n pi (R/2)^2 <= (w_1 + R)(w_2 + R) is used (necessary, not sufficient).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

MAX_EXACT = 6


def max_separation(lower, upper, n: int) -> float:
    """D_n (module docstring) for the box [lower, upper] in 2-D: inf for n < 2; for n > MAX_EXACT (or another
    dimension) the largest R the area bound allows."""
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    width = upper - lower
    if n < 2:
        return math.inf
    if n == 2:
        return float(np.linalg.norm(width))
    if n > MAX_EXACT or width.size != 2:
        # largest R with n pi R^2 / 4 <= (w1 + R)(w2 + R): a root of a quadratic
        a = n * math.pi / 4 - 1
        b = -float(width.sum())
        c = -float(np.prod(width))
        return float((-b + math.sqrt(b * b - 4 * a * c)) / (2 * a))
    return _maximin(lower, width, n)


def _maximin(lower, width, n: int) -> float:
    from scipy.optimize import minimize  # deferred: scipy.optimize takes about a second to import

    pairs = list(itertools.combinations(range(n), 2))
    rng = np.random.default_rng(0)
    side = math.ceil(math.sqrt(n))
    grid = np.array([[(i + 0.5) / side, (j + 0.5) / side] for i in range(side) for j in range(side)])[:n]
    starts = [grid] + [rng.uniform(0, 1, (n, 2)) for _ in range(24)]
    best = 0.0
    for p0 in starts:
        x0 = np.concatenate([p0.ravel(), [0.0]])

        def gaps(x):
            p = x[:-1].reshape(n, 2) * width
            return np.array([np.sum((p[i] - p[j]) ** 2) for i, j in pairs]) - x[-1]

        result = minimize(lambda x: -x[-1], x0, jac=lambda x: np.r_[np.zeros(2 * n), -1.0], method="SLSQP",
                          bounds=[(0.0, 1.0)] * (2 * n) + [(0.0, None)],
                          constraints=[{"type": "ineq", "fun": gaps}], options={"maxiter": 300, "ftol": 1e-12})
        p = result.x[:-1].reshape(n, 2) * width
        best = max(best, min(float(np.linalg.norm(p[i] - p[j])) for i, j in pairs))  # a feasible spread, measured
    return best
