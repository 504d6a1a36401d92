"""What a static_convex plan works on: its options (checked), the setting of one plan, the shared tolerances."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oed.core.validate import integer
from oed.core.geometry import Domain, Window
from oed.errors import InputError

WHERE = "design.planner"

SUPPORT_TOL = 1e-3  # support of the rounding: w_k > SUPPORT_TOL * N (Pukelsheim & Rieder)
REPORT_TOL = 1e-6  # weights w_k > REPORT_TOL * N are listed in info["relaxation"]["support"]
DEFAULT_SOLVER = "CLARABEL"
FALLBACK_SOLVER = "SCS"
MAX_CANDIDATES = 201  # per axis: 40,401 candidate FIMs, one weight each in the relaxation (13 s, 330 MB at nx = 10)


@dataclass
class StaticSetting:
    """What the baseline needs of a problem at one plan: the solution, region, sensors, criterion, window."""

    solution: object
    region: Domain  # a box, or a polygon with holes (`oed.core.geometry.Domain`)
    sigmas: np.ndarray
    criterion: object
    keep_out: tuple
    window: Window
    solutions: tuple = ()  # robust plans: one solution per sample theta_k, FIMs stacked block-diagonally


@dataclass
class StaticOptions:
    candidates: int = 21  # candidate points per axis of the grid over the admissible region
    solver: str = DEFAULT_SOLVER  # a cvxpy solver with exponential and PSD cones
    max_per_point: int | None = None  # at most this many sensors at one point (default: no cap)
    polish: bool = True  # exchange polish of the rounded design
    refine: bool = True  # then move the points off the grid by a local gradient method

    def __post_init__(self):
        integer(self.candidates, f"{WHERE}.candidates", 2, MAX_CANDIDATES,
                note=f"points per axis; {MAX_CANDIDATES}^2 candidates are already finer than any practical PDE "
                     f"grid, and the off-grid refinement moves the points anyway")
        if self.max_per_point is not None:
            integer(self.max_per_point, f"{WHERE}.max_per_point", low=1, note="or absent: no cap")
        for name in ("polish", "refine"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"{WHERE}.{name}", f"must be true or false, got {getattr(self, name)!r}")
        if not isinstance(self.solver, str) or not self.solver:
            raise InputError(f"{WHERE}.solver", f"must be a cvxpy solver name, got {self.solver!r}")

