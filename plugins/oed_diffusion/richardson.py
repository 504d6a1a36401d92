"""Richardson extrapolation of the diffusion model: (4 u_h - u_2h) / 3 from the grid and its half.

The scheme (5-point finite differences and Crank-Nicolson) has an error
C_x h^2 + C_t dt^2 + O(h^4 + dt^4) at the nodes of a smooth solution. On the
grid with every other node and step (2h, 2dt) both second-order terms are four
times larger, so u_R = (4 u_h - u_2h) / 3 cancels them. Everything the model
returns is linear in the two solutions, so it is extrapolated the same way:
y, the sensitivities g (still the exact derivative of what is computed: the
same combination of two exact derivatives), their spatial gradients, and the
adjoint pullback to actuator paths. Cost: one solve on each grid, 1 + 1/8 of
one solve.

What it achieves here, measured (docs/online.md): the bias of theta estimated
from noise-free samples of a much finer (extrapolated) solution falls from
(-1.8e-4, -6e-5, 5.6e-4) on the plain 61 x 61 x 122 grid to (-1e-5, 8e-6, 2e-5)
extrapolated, about 25 times less. Not removed: the linear interpolation in time
between steps (error O(dt^2)) at times off the coarse grid's steps, and the
solution's weaker smoothness near t = 0 at the boundary (the wave's forcing is
nonzero where y = 0 is imposed), which is where the extrapolated solutions of two
grids still differ most.
"""

from __future__ import annotations

import copy
from typing import Sequence

import numpy as np

from oed.certificate.field import FieldBounds
from oed.core.model import Actuator, Discretization, FieldValues, Solution

__all__ = ["RichardsonSolution", "extrapolated_solve"]


def coarse_model(model):
    """The model on the grid with every other node and step (cached on the model)."""
    coarse = getattr(model, "_coarse_model", None)
    if coarse is None:
        coarse = copy.copy(model)
        coarse.nx, coarse.nt = (model.nx + 1) // 2 - 1, model.nt // 2
        coarse.richardson = False
        coarse.store_every = max(model.store_every // 2, 1)  # the same stored times
        coarse._operators = coarse._stacked = None
        object.__setattr__(model, "_coarse_model", coarse)
    return coarse


def extrapolated_solve(model, theta, horizon: float, actuators: Sequence[Actuator]) -> "RichardsonSolution":
    fine = model.solve_on_grid(theta, horizon, actuators)
    coarse = coarse_model(model).solve_on_grid(theta, horizon, actuators)
    return RichardsonSolution(fine, coarse)


class RichardsonSolution(Solution):
    """(4 u_h - u_2h) / 3 of two solutions, evaluated (and pulled back) as one."""

    def __init__(self, fine: Solution, coarse: Solution):
        self.fine, self.coarse = fine, coarse
        self.times = fine.times
        self.theta = fine.theta
        self.parameter_names = fine.parameter_names
        self.actuators = fine.actuators
        grid = dict(fine.discretization.grid)
        grid.update(coarse_nx=coarse.discretization.grid["nx"], coarse_nt=coarse.discretization.grid["nt"])
        self.discretization = Discretization(
            method=fine.discretization.method + "; Richardson extrapolation (4 u_h - u_2h)/3",
            grid=grid, order_space=4, order_time=4,
            notes="at the nodes; linear in time between steps (O(dt^2)). " + fine.discretization.notes)

    def evaluate(self, x, t, gradient: bool = False) -> FieldValues:
        a = self.fine.evaluate(x, t, gradient)
        b = self.coarse.evaluate(x, t, gradient)
        out = FieldValues(y=_combine(a.y, b.y), g=_combine(a.g, b.g))
        if gradient:
            out.dy, out.dg = _combine(a.dy, b.dy), _combine(a.dg, b.dg)
        return out

    def field_bounds(self, times, points1, points2):
        """The combination of both grids' (`oed_diffusion.bounds`): values combined, and on each fine spline
        interval the second-derivative bound (4 D_h + D_2h) / 3 with D_2h the largest over the coarse intervals
        it meets (|4 a - b| / 3 <= (4 |a| + |b|) / 3)."""
        a = self.fine.field_bounds(times, points1, points2)
        b = self.coarse.field_bounds(times, points1, points2)
        coarse = b.curvature
        for axis, (fine_edges, coarse_edges) in enumerate(((a.edges1, b.edges1), (a.edges2, b.edges2)), start=1):
            count = coarse_edges.size - 1
            lo = np.clip(np.searchsorted(coarse_edges, fine_edges[:-1], side="left") - 1, 0, count - 1)
            hi = np.clip(np.searchsorted(coarse_edges, fine_edges[1:], side="right") - 1, 0, count - 1)
            widest = np.take(coarse, lo, axis=axis)
            for offset in range(1, int((hi - lo).max()) + 1):
                widest = np.maximum(widest, np.take(coarse, np.minimum(lo + offset, hi), axis=axis))
            coarse = widest
        return FieldBounds(_combine(a.g, b.g), _combine(a.dg1, b.dg1), _combine(a.dg2, b.dg2), a.edges1, a.edges2,
                           (4.0 * a.curvature + coarse) / 3.0, a.how + "; Richardson's combination (4 D_h + D_2h) / 3")

    def pullback(self, x, t, g_bar, y_bar=None) -> list[np.ndarray]:
        a = self.fine.pullback(x, t, g_bar, y_bar)
        b = self.coarse.pullback(x, t, g_bar, y_bar)
        return [_combine(u, v) for u, v in zip(a, b)]


def _combine(fine: np.ndarray, coarse: np.ndarray) -> np.ndarray:
    return (4.0 * fine - coarse) / 3.0
