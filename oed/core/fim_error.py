"""The error of a computed FIM against the converged model's, and of every criterion: `FIMError`.

A model that offers an estimate (`PDEModel.offers_error_estimate`) solves the same experiment again on
coarser discretizations and hands the FIMs to `richardson_estimate`. With M(h, dt) the FIM on mesh size h
and time step dt, the error model is

    M(h, dt) = M* + a h^p + b dt^2        (entry by entry; a, b matrices, p one observed order),

the time term second order (Crank-Nicolson, and the trapezoidal rule of eq. 8 on its nodes). Four levels
determine it: L0 = (h, dt) the evaluation itself, L1 = (2h, 2dt), and two on one coarser mesh, L2 = (4h, 4dt)
and L3 = (4h, 2dt) (a model may put L2 on L1's mesh instead, (2h, 4dt): more accurate in time, dearer). The
pair on one mesh gives b; with the time part removed, L0, L1 and L3 give the space differences
D1 = a (h0^p - h1^p), D2 = a (h1^p - h3^p) and from the ratio of their norms the observed order p (capped by
the order the model says its discretization can reach there: a re-entrant corner limits it). Then, as in
Richardson extrapolation,

    space part  S = a h0^p = -D1 / ((h1/h0)^p - 1),      time part  T = b dt0^2,

signed estimates of M(h, dt) - M* (S, entry by entry, is the larger of this and the same from L3 alone,
-(c0 - c3) / ((h3/h0)^p - 1): `_Parts.space` says why). The coarse levels cost 1/8 + 1/64 + 1/32 of the
evaluation's solve where the solve's cost grows like (unknowns x steps), plus each level's fixed cost
(meshing, assembly, set-up, per-step overhead): 0.15-0.34 of the evaluation at the models' default grids and
finer (docs/fem.md, docs/convergence.md).
The time part from the 4h mesh was within 11-27% of the true time error on the unit square (0-7% from the
2h mesh), well inside the safety factor.

What is reported, each times the safety factor SAFETY:
* `fim`: |S| + |T| entry by entry (an estimate of |M - M*|, not a proof), with the order observed on the
  FIM as a whole (the ratio of the scaled norms of D2 and D1), and at least FLOOR times the largest such
  estimate relative to sqrt(M_ii M_jj), times sqrt(M_ii M_jj): the entries do not all converge at the
  FIM's order, and on meshes that are not nested (Triangle's, graded ones) each carries some of its mesh's
  own pattern, so an entry whose estimate is small beside the others' is not trusted to be that small
  (without the floor one entry in the first 40 cases of `benchmarks/fim_error_check.py` fell short, 0.74 of
  its true error, on a graded mesh of a square with a hole). The largest relative estimate, which a
  tolerance bounds, is unchanged by it;
* `criteria`: each criterion by the same estimate applied to its own values Psi(M_k) at the four levels
  (its order observed on them where its differences fall monotonically, else the FIM's). Not by
  propagating the matrix estimate to first order, <grad Psi, S + T>: a FIM of few sensors is ill-conditioned
  (condition 8.7e4, scaled, for one centre sensor), and on the 40 x 40 grid an estimate of M - M* within 16%
  of every entry gave Psi_D's error as 2.5e-3 where it is 2.0e-2; the bound sum_ij |grad Psi|_ij |dM|_ij
  overstates it 31 to 4600 times (`python benchmarks/fim_error_check.py`). The values Psi(M_k) carry the
  criterion's own convergence.
The estimate holds where the coarse levels are in the asymptotic range; where they are not (a coarse
mesh that does not resolve the forcing) it overstates the error as a rule, and can understate it where the
error is not smooth in h (point values of P2 fields on very coarse meshes: once in the 56 cases of
docs/fem.md, 0.52 of Psi_D's error on a graded L at h = 0.09).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from oed.core.fim import fisher_information

__all__ = ["FIMError", "Level", "SAFETY", "criteria_errors", "estimate_for", "meet_tolerance_for", "plan_error",
           "richardson_estimate"]

#: the factor on every estimate: Roache's grid convergence index uses 1.25 for three grids with an observed
#: order; ours is larger because the time part's order is assumed and the levels are coarse (docs/fem.md)
SAFETY = 2.0
#: the lowest space order used: below it (differences that do not fall) the levels are not asymptotic
MIN_ORDER = 0.5
#: every entry's estimate relative to sqrt(M_ii M_jj) is at least this fraction of the largest (module docstring)
FLOOR = 0.5


@dataclass(frozen=True)
class Level:
    """One discretization of an estimate: its FIM (of the same sensors), mesh size h, time step dt, grid."""

    fim: np.ndarray
    h: float
    dt: float
    grid: dict = field(default_factory=dict)
    seconds: float = 0.0


@dataclass
class FIMError:
    """An estimate of the error of a FIM M against the converged model's M*, and of each criterion.

    `fim` (m, m) bounds |M - M*| entry by entry as estimated; `space` and `time` are the signed estimates of
    the two parts of M - M*; `orders` the observed space order (in h), the one used, and the time order;
    `seconds` what the estimate cost (its coarse solves and their FIMs).
    """

    fim: np.ndarray
    method: str
    criteria: dict[str, float | None] = field(default_factory=dict)
    space: np.ndarray | None = None
    time: np.ndarray | None = None
    orders: dict = field(default_factory=dict)
    seconds: float = 0.0
    levels: list[dict] = field(default_factory=list)
    safety: float = SAFETY

    def relative(self, fim: np.ndarray) -> np.ndarray:
        """The entry errors relative to sqrt(M_ii M_jj) (what a tolerance bounds)."""
        d = np.sqrt(np.abs(np.diag(np.asarray(fim, dtype=float))))
        scale = np.outer(d, d)
        return np.divide(self.fim, scale, out=np.full_like(self.fim, np.inf), where=scale > 0)

    def with_criteria(self, criteria: dict, prior: np.ndarray | None = None) -> "FIMError":
        """This estimate with every criterion's error, of the FIM with `prior` added (what it qualifies)."""
        self.criteria = criteria_errors(self, criteria, prior)
        return self

    def to_dict(self) -> dict:
        out = {"fim": np.asarray(self.fim).tolist(), "criteria": dict(self.criteria), "method": self.method,
               "orders": dict(self.orders), "safety": self.safety, "seconds": round(self.seconds, 4),
               "levels": list(self.levels)}
        for name in ("space", "time"):
            value = getattr(self, name)
            out[name] = None if value is None else np.asarray(value).tolist()
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "FIMError":
        def array(key):
            return None if data.get(key) is None else np.array(data[key], dtype=float)

        return cls(fim=np.array(data["fim"], dtype=float), method=data["method"],
                   criteria=dict(data.get("criteria", {})), space=array("space"), time=array("time"),
                   orders=dict(data.get("orders", {})), seconds=float(data.get("seconds", 0.0)),
                   levels=list(data.get("levels", [])), safety=float(data.get("safety", SAFETY)))

    def describe_orders(self) -> str:
        """'order observed 1.36 in space (h), 2 in time (assumed)', for the discretization line."""
        space, used = self.orders.get("space"), self.orders.get("space_used")
        observed = "n/a" if space is None or not math.isfinite(space) else f"{space:.2f}"
        if used is None or (space is not None and math.isfinite(space) and abs(used - space) < 5e-3):
            capped = ""
        elif used == self.orders.get("space_cap"):
            capped = f"; {used:.2f} used, the most this discretization reaches here"
        else:
            capped = f"; {used:.2f} used: the levels are not yet asymptotic"
        return (f"order observed {observed} in space (in {self.orders.get('h', 'h')}{capped}), "
                f"{self.orders.get('time', 2):g} in time (Crank-Nicolson, assumed)")


def _scaled_norm(matrix: np.ndarray, fim: np.ndarray) -> float:
    d = np.sqrt(np.abs(np.diag(fim)))
    scale = np.outer(d, d)
    return float(np.linalg.norm(np.divide(matrix, scale, out=np.zeros_like(matrix), where=scale > 0)))


def observed_order(ratio: float, h: Sequence[float]) -> float:
    """p with (h1^p - h3^p) / (h0^p - h1^p) = ratio for h0 < h1 < h3; nan where none in (0.05, 12).

    The left side grows with p (like (h3/h1)^p for h in geometric steps), so bisection finds it (to 1e-6;
    scipy.optimize alone would add 0.2 s of import to the first estimate)."""
    h0, h1, h3 = h
    if not (np.isfinite(ratio) and ratio > 0):
        return math.nan

    def f(p):
        return (h1**p - h3**p) / (h0**p - h1**p) - ratio

    lo, hi = 0.05, 12.0
    if f(lo) * f(hi) > 0:
        return math.nan
    while hi - lo > 1e-6:
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if f(mid) * f(lo) > 0 else (lo, mid)
    return (lo + hi) / 2


@dataclass(frozen=True)
class _Parts:
    """The time part, the time-corrected space differences D1 = c0 - c1, D2 = c1 - c3 and D3 = c0 - c3 of one
    quantity at the four levels."""

    time: np.ndarray | float
    d1: np.ndarray | float
    d2: np.ndarray | float
    d3: np.ndarray | float

    @classmethod
    def of(cls, values: Sequence, levels: Sequence[Level]) -> "_Parts":
        """L2 shares its mesh with L1 or with L3: that pair gives the time coefficient."""
        dt = [lv.dt for lv in levels]
        pair = 1 if np.isclose(levels[2].h, levels[1].h) else 3
        b = (values[pair] - values[2]) / (dt[pair] ** 2 - dt[2] ** 2)
        corrected = [v - b * t**2 for v, t in zip(values, dt)]
        return cls(b * dt[0] ** 2, corrected[0] - corrected[1], corrected[1] - corrected[3],
                   corrected[0] - corrected[3])

    def space(self, order: float, levels: Sequence[Level]):
        """-D / ((h_k/h0)^p - 1) from L1 and from L3 alone, the larger in magnitude (entry by entry): point
        values of P2 fields depend on where the point falls in its triangle, so the error is not smooth in h
        (docs/fem.md: Psi_D's error changes sign four times between h = 0.09 and 0.03 on a graded L-shape)
        and one coarser level can agree with the evaluation by chance."""
        from_l1 = -self.d1 / ((levels[1].h / levels[0].h) ** order - 1.0)
        from_l3 = -self.d3 / ((levels[3].h / levels[0].h) ** order - 1.0)
        return np.where(np.abs(from_l3) > np.abs(from_l1), from_l3, from_l1)


def _used(order: float, cap: float) -> float:
    return min(max(order, MIN_ORDER), cap) if math.isfinite(order) else MIN_ORDER


def _floored(bound: np.ndarray, fim: np.ndarray) -> np.ndarray:
    """The entry estimates raised to FLOOR times the largest, relative to sqrt(M_ii M_jj) (module docstring)."""
    d = np.sqrt(np.abs(np.diag(fim)))
    scale = np.outer(d, d)
    if not np.any(scale > 0):
        return bound
    largest = float(np.max(np.divide(bound, scale, out=np.zeros_like(bound), where=scale > 0)))
    return np.maximum(bound, FLOOR * largest * scale)


def richardson_estimate(levels: Sequence[Level], order_cap: float, method: str, h_name: str = "h",
                        safety: float = SAFETY) -> FIMError:
    """The estimate of the module docstring from L0 = (h, dt), L1 = (2h, 2dt), L2 = (4h or 2h, 4dt) and
    L3 = (4h, 2dt); `order_cap` is the highest space order the model's discretization reaches; `method` says
    how the levels were made (the orders are appended to it)."""
    m0 = np.asarray(levels[0].fim, dtype=float)
    parts = _Parts.of([np.asarray(lv.fim, dtype=float) for lv in levels], levels)
    norm1, norm2 = _scaled_norm(parts.d1, m0), _scaled_norm(parts.d2, m0)
    h = (levels[0].h, levels[1].h, levels[3].h)
    p = observed_order(norm2 / norm1 if norm1 > 0 else math.inf, h)
    used = _used(p, order_cap)
    space_part = parts.space(used, levels)
    bound = _floored(safety * (np.abs(space_part) + np.abs(parts.time)), m0)
    grids = [{**lv.grid, "h": round(lv.h, 6), "dt": round(lv.dt, 6), "seconds": round(lv.seconds, 4),
              "fim": np.asarray(lv.fim).tolist()} for lv in levels]
    observed = f"{p:.2f}" if math.isfinite(p) else "n/a"
    method = (f"{method}, space order {observed} observed in {h_name} ({used:.2f} used, cap {order_cap:.3g}), "
              f"time order 2 (assumed)")
    return FIMError(fim=bound, method=method, space=space_part, time=parts.time,
                    orders={"space": p, "space_used": used, "space_cap": order_cap, "time": 2.0, "h": h_name},
                    seconds=sum(lv.seconds for lv in levels[1:]), levels=grids, safety=safety)


def criteria_errors(error: FIMError, criteria: dict, prior: np.ndarray | None = None) -> dict[str, float | None]:
    """Each criterion's estimated error at the evaluated FIM + prior: the estimate of the module docstring
    applied to its values Psi(M_k + prior) at the four levels; None where it is undefined at any level."""
    levels = [Level(np.asarray(g["fim"], dtype=float), g["h"], g["dt"]) for g in error.levels]
    if len(levels) != 4:
        return {name: None for name in criteria}
    prior = 0.0 if prior is None else np.asarray(prior, dtype=float)
    h = (levels[0].h, levels[1].h, levels[3].h)
    cap, fallback = error.orders.get("space_cap", MIN_ORDER), error.orders.get("space_used", MIN_ORDER)
    out = {}
    for name, criterion in criteria.items():
        try:
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                values = [float(criterion.value(lv.fim + prior)) for lv in levels]
        except (np.linalg.LinAlgError, ValueError, FloatingPointError, OverflowError):
            values = [math.nan]
        if not np.all(np.isfinite(values)):
            out[name] = None
            continue
        parts = _Parts.of(values, levels)
        own = observed_order(parts.d2 / parts.d1, h) if parts.d1 != 0 else math.nan
        order = _used(own, cap) if math.isfinite(own) else fallback
        out[name] = float(error.safety * (abs(float(parts.space(order, levels))) + abs(parts.time)))
    return out


def estimate_for(model, solution, fim: Callable, criteria: dict, computed: np.ndarray,
                 prior: np.ndarray | None = None) -> FIMError | None:
    """The model's estimate of the error of `computed` = fim(solution), with the criteria's errors at
    computed + prior (the FIM it qualifies); None for a model that offers none, or none here."""
    if not getattr(model, "offers_error_estimate", False):
        return None

    def known(s):  # the evaluation's own FIM is not computed twice
        return computed if s is solution else fim(s)

    error = model.fim_error(solution, known)
    return None if error is None else error.with_criteria(criteria, prior)


def meet_tolerance_for(problem) -> None:
    """A model with a tolerance chooses its mesh for the design problem's fleet at its given (starting) paths,
    before anything is planned on it (`PDEModel.meet_tolerance`)."""
    sensors, actuators = problem.fleet_along(None)
    problem.model.meet_tolerance(lambda s: fisher_information(s, sensors, problem.window), problem.theta,
                                 problem.horizon, actuators)


def plan_error(problem, plan) -> FIMError | None:
    """The estimated error of a plan's high-fidelity FIM (prior included) and criteria: its re-check's solve
    (cached by the problem) and the model's estimate."""
    sensors, actuators = problem.fleet_along(plan.trajectories)
    solution = problem.solve(plan.theta, actuators)

    def fim(s):
        return fisher_information(s, sensors, plan.window)

    return estimate_for(problem.model, solution, fim, problem.criteria, fim(solution), problem.prior_fim)
