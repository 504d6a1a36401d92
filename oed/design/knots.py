"""The feasible knots of the global phase (`oed.design.search`): the designed vehicles' path knots at K + 1
equally spaced times, the box bounds of their regions, the exact speed rows of a velocity-controlled vehicle,
and what SLSQP is given of them; `check_segments` refuses a control grid too large for the memory limit.
"""

from __future__ import annotations

import numpy as np

from oed.core.validate import format_bytes, memory_limit
from oed.core.geometry import Path, Window
from oed.core.problem import DesignProblem
from oed.errors import InputError


# -- the feasible knots ---------------------------------------------------------------

class Knots:
    """Knots z (N, K+1, d) flattened, their bounds (region, fixed starts) and the speed rows A z in [low, high]."""

    def __init__(self, problem: DesignProblem, window: Window, segments: int):
        self.vehicles = problem.designed
        self.n, self.d, self.segments = len(self.vehicles), problem.model.domain.dim, segments
        self.times = np.linspace(window.t0, window.tf, segments + 1)
        self.shape = (self.n, segments + 1, self.d)
        dt = np.diff(self.times)
        lower, upper = np.empty(self.shape), np.empty(self.shape)
        self.speed_low, self.speed_high = np.empty((self.n, segments, self.d)), np.empty((self.n, segments, self.d))
        for j, v in enumerate(self.vehicles):
            lower[j], upper[j] = v.region.lower, v.region.upper
            if v.fixed_start or window.t0 > problem.window.t0:
                lower[j, 0] = upper[j, 0] = v.start(window.t0)
            bounds = v.dynamics.control_bounds
            self.speed_low[j] = np.outer(dt, bounds.lower)
            self.speed_high[j] = np.outer(dt, bounds.upper)
        self.lower, self.upper = lower.ravel(), upper.ravel()
        size = lower.size
        rows = []
        for j in range(self.n):
            for k in range(segments):
                for c in range(self.d):
                    row = np.zeros(size)
                    row[np.ravel_multi_index((j, k + 1, c), self.shape)] = 1.0
                    row[np.ravel_multi_index((j, k, c), self.shape)] = -1.0
                    rows.append(row)
        self.rows = np.array(rows)
        self.low, self.high = self.speed_low.ravel(), self.speed_high.ravel()
        self._slsqp_problem(lower, upper)

    def _slsqp_problem(self, lower: np.ndarray, upper: np.ndarray, slack: float = 1e-6) -> None:
        """What SLSQP is given: the free knots only (`free`; a fixed start is a constant, not a variable with
        equal bounds, which makes SLSQP's QP subproblems degenerate: their steps then leave the speed rows),
        the inequality rows [A z - low, high - A z] >= 0 in them with their constant Jacobian, and the box
        bounds without those the speed rows already imply from the bounds before them (a fixed start cannot
        reach a wall in its first steps, nor ever a far one): every bound is a row of the QP subproblem, whose
        cost grows with the rows. The feasible set is the same; `slack` keeps the implied chain's roundoff away
        from a dropped bound."""
        self.free = lower.ravel() < upper.ravel()
        self.fixed_values = lower.ravel()[~self.free]
        rows = np.vstack([self.rows, -self.rows])
        offset = np.concatenate([-self.low, self.high]) + rows[:, ~self.free] @ self.fixed_values
        keep = np.any(rows[:, self.free] != 0, axis=1)  # a row between two fixed knots is a constant
        self.jacobian, self.offset = rows[keep][:, self.free], offset[keep]
        reach_low, reach_high = lower.copy(), upper.copy()  # how far the knots can reach under the speed rows
        for k in range(self.segments):
            reach_low[:, k + 1] = np.maximum(reach_low[:, k] + self.speed_low[:, k], lower[:, k + 1])
            reach_high[:, k + 1] = np.minimum(reach_high[:, k] + self.speed_high[:, k], upper[:, k + 1])
        low = np.where(reach_low > lower + slack, None, lower).ravel()[self.free]
        high = np.where(reach_high < upper - slack, None, upper).ravel()[self.free]
        self.bounds = list(zip(low, high))

    def full(self, free_values: np.ndarray) -> np.ndarray:
        """The knots (N, K+1, d) from the values of the free ones."""
        z = np.empty(self.lower.size)
        z[self.free], z[~self.free] = free_values, self.fixed_values
        return z.reshape(self.shape)

    def feasible(self, knots: np.ndarray) -> np.ndarray:
        """The nearest-by-construction feasible knots: each step clipped to the speed bounds, then into the box
        (clipping toward a point inside the box never lengthens a step)."""
        knots = np.array(knots, dtype=float).reshape(self.shape)
        lower, upper = self.lower.reshape(self.shape), self.upper.reshape(self.shape)
        out = np.empty_like(knots)
        out[:, 0] = np.clip(knots[:, 0], lower[:, 0], upper[:, 0])
        for k in range(self.segments):
            step = np.clip(knots[:, k + 1] - knots[:, k], self.speed_low[:, k], self.speed_high[:, k])
            out[:, k + 1] = np.clip(out[:, k] + step, lower[:, k + 1], upper[:, k + 1])
        for j, v in enumerate(self.vehicles):  # a region not a box: a free start moved inside, then halts at walls
            if not v.region.is_convex_box():
                if lower[j, 0, 0] < upper[j, 0, 0]:
                    out[j, 0] = v.region.nearest_inside(out[j, :1], margin=1e-6)[0]
                out[j] = v.region.hold_inside(out[j])
        return out

    def on(self, other: "Knots", knots: np.ndarray) -> np.ndarray:
        """The same paths on `other`'s grid: feasible there too (each new step's velocity is an average of the
        old ones', each new knot a point of the old path)."""
        return other.feasible(np.array([Path(self.times, k).position(other.times) for k in knots.reshape(self.shape)]))

    def refined(self, problem: DesignProblem, window: Window, knots: np.ndarray) -> tuple["Knots", np.ndarray]:
        """The same paths on twice as many segments."""
        fine = Knots(problem, window, 2 * self.segments)
        return fine, self.on(fine, knots)


def knots_memory(vehicles: int, dim: int, segments: int) -> int:
    """Bytes of one SLSQP run on `segments` intervals: V = N (K+1) d knots, R = N K d speed rows, held dense
    (the rows, [A; -A] and its Jacobian: 5 R V doubles) and SLSQP's workspace (scipy's formula for V variables
    and 2R inequality rows plus 2V bounds, about V (8.5 V + 6 R) doubles)."""
    variables, rows = vehicles * (segments + 1) * dim, vehicles * segments * dim
    return 8 * (5 * rows * variables + variables * (17 * variables // 2 + 6 * rows))


def check_segments(problem: DesignProblem, segments: int) -> None:
    """InputError naming search.segments when the refined control grid (2K segments, the largest the global
    phase builds) would need more than the memory limit (`oed.core.validate.memory_limit`)."""
    need = knots_memory(len(problem.designed), problem.model.domain.dim, 2 * segments)
    limit, source = memory_limit()
    if need > limit:
        raise InputError("design.search.segments", f"the global phase on {segments} segments (refined to "
                         f"{2 * segments}) needs about {format_bytes(need)} of dense SLSQP rows, more than the memory "
                         f"limit of {format_bytes(limit)} ({source}); use fewer segments")
