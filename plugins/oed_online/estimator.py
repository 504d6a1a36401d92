"""Re-estimation of theta from all data so far (section 5.1, eqs. 44-45; step 3 of section 5.2).
(Over 400 lines, as one idea: the fit, its cache of PDE solves, its stopping rules and the checks of its data
belong to one estimator; the constrained step itself is `oed_online.constrained`.)

    theta_hat = argmin_theta 1/2 sum_p r_p(theta)^2,   r_p = (z_p - y(x_p, t_p; theta)) / sigma_p,

subject to the model's admissible set, solved by Gauss-Newton with the exact
Jacobian J = -g / sigma: g = dy/dtheta is the exact derivative of the model's
discrete scheme at the measurement points (eq. 49 discretized), so J is the
derivative of the very residual being minimized (4e-10 relative to central
differences, tests/test_online_estimator.py). The paper interpolated a database
of offline solves in theta (lsqnonlin); here every residual evaluation is one
PDE solve on the design model's grid, cached so that the Jacobian at the same
theta reuses it.

What it approximates and how well: the least-squares estimate of theta for the
*model* on its grid. Noise-free data of the same model give theta back to
roundoff (2e-15). Against data of the real field (here: of a finer grid) the
estimate carries the model's discretization error as a bias, second order in h:
with data of the 90 x 180 truth grid (theta_true = (0.15, 0.5, 0.7), three
moving sensors, 150 samples) the largest component is 5.1e-3 on a 20 x 40 grid,
1.1e-3 on 40 x 80 and 3.3e-4 on the design's 60 x 120: 0.6 standard errors
at sigma = 1e-3, but 6 at the paper's sigma = 1e-4, where the design grid is
too coarse for the bias to stay below the noise. (The online cases therefore
use the Richardson-extrapolated model, `richardson = true` of the diffusion
model: its bias is about 25 times smaller, docs/online.md.) The covariance
(J^T J)^-1 of the standardized residuals is the Gauss-Newton approximation, the
inverse of the FIM of the samples at theta_hat (`oed_online.sample_information`),
exact to first order in the noise: over 100 noise seeds the estimates' scatter
matches it and its 95% intervals cover 94-99% (tests).

The admissible set: the PDE is only well posed where the model says so
(diffusion: kappa = theta . phi > 0 everywhere, eq. 47). A model that can state
that set as linear inequalities G theta >= b (`PDEModel.admissible_constraints`;
diffusion: kappa >= 1e-6 at the domain's four corners, since kappa is linear in
theta and in x) gets its constrained least-squares problem solved as such: each
iteration's step minimizes the linearized ||r + J delta|| subject to
G (theta + delta) >= b, a small inequality-constrained least-squares problem
solved exactly by Lawson and Hanson's reduction to non-negative least squares
(`constrained_gauss_newton_step`), and is then halved until ||r||^2 falls by at
least a quarter of what the linearization predicts (the set is convex, so every
point of the step stays inside). The fit ends at a point from which that step
gains nothing (a Karush-Kuhn-Tucker point: J^T r is a non-negative combination
of the active constraints' normals); if constraints are active there, the
status says `bound` and the message names them. Before, a trust-region solver
that only learned the set point by point (+inf residuals outside) crept along
the boundary and stopped there without a minimum: in 4 of 12 first fits at
sigma = 1e-2 of truths near kappa = 0 or far from theta^0
(tests/test_online_estimator.py fits those truths). For a model that states no
such set, a trial point outside it (`model.check_admissible`) or where the
solver fails (`SolverError`) is a failed trial, without a solve, and the step
is halved. The problem is not convex: from a start far from the data's theta a
local method can end in a constrained local minimum (a vertex of the set, with
a reduced chi^2 that shows the misfit; tested).

A statistical stop for the online loop (`step_tolerance` > 0): the fit ends at
the first point from which a full Gauss-Newton step would move theta by less
than `step_tolerance` standard errors, i.e. whose chi^2 gain ||r||^2 - ||r + J delta||^2
is below step_tolerance^2 (status 'step_tolerance'). Started from the previous
segment's estimate, the first Gauss-Newton step usually lands there: one PDE
solve per segment instead of two or three for tolerances of 1e-10, for a
difference far below the noise (0.002 standard errors measured, tests).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from oed.closedloop.estimator import Estimate, Estimator
from oed.closedloop.measurements import Measurements
from oed.core.model import Actuator, LinearConstraints, PDEModel, Solution
from oed_online.constrained import constrained_gauss_newton_step, project_inside  # re-exported: their first home
from oed.core.validate import integer, number
from oed.errors import InputError, SolverError

__all__ = ["Estimate", "EstimatorSettings", "LeastSquaresEstimator", "constrained_gauss_newton_step", "project_inside"]

STEP_TOLERANCE = "step_tolerance"  # the status of the statistical stop
# A step along the Gauss-Newton direction is accepted when ||r||^2 falls by at least this share of what the
# linearization predicts for it (Armijo's condition on the Gauss-Newton model); otherwise it is halved, down to
# MIN_STEP of the full step.
SUFFICIENT_DECREASE = 0.25
MIN_STEP = 1e-6
# A converged fit must be a minimum: a full Gauss-Newton step from it may lower
# ||r||^2 by at most this fraction (of max(1, ||r||^2): in the standardized
# residuals a change far below 1 is statistically nothing).
STATIONARITY = 1e-6


@dataclass(frozen=True)
class EstimatorSettings:
    """Tolerances of the Gauss-Newton iteration (relative: ftol on the fall of ||r||^2 in a step against
    ||r||^2, xtol on a step's length against ||theta||, gtol on the chi^2 gain a constrained Gauss-Newton step
    would still bring against ||r||^2), its evaluation budget, and a statistical stop: `step_tolerance` > 0
    ends the fit at the first point from which a full Gauss-Newton step would move theta by less than that
    many standard errors (0: the tolerances only)."""

    # no defaults: the estimator builds it from its LeastSquaresOptions, where they are declared
    xtol: float
    ftol: float
    gtol: float
    max_evaluations: int
    step_tolerance: float

    def __post_init__(self):
        for name in ("xtol", "ftol", "gtol"):
            number(getattr(self, name), f"estimator.{name}", low=float(np.finfo(float).eps), high=1.0, high_open=True,
                   note="a relative tolerance")
        integer(self.max_evaluations, "estimator.max_evaluations", low=1)
        number(self.step_tolerance, "estimator.step_tolerance", low=0.0, high=1.0, high_open=True,
               note="standard errors")


@dataclass
class LeastSquaresOptions:
    """What `LeastSquaresEstimator` takes after its model: the [online.estimator] table (the stopping rules) and
    what the loop sets itself (`theta0`, `horizon`, `actuators`: never offered as options of the table). The
    fields' order is the order in which they may also be given positionally (theta0 first)."""

    theta0: Sequence[float] | None = None
    horizon: float = 1.0
    actuators: Sequence[Actuator] = ()
    xtol: float = 1e-10
    ftol: float = 1e-10
    gtol: float = 1e-10
    max_evaluations: int = 50
    step_tolerance: float = 0.0


class LeastSquaresEstimator(Estimator):
    """Least-squares re-estimation over all data so far: `setup()`, then `make_step(new_measurements)`.

    model: the design's model (its grid is the planner's). theta0: the first
    estimate (default: the model's nominal theta), which must be admissible;
    each step starts from the last successful estimate. The data accumulate:
    pass each step only the measurements that are new.
    """

    Options = LeastSquaresOptions  # after the positional argument, the model (theta0 may follow it positionally)

    def __init__(self, model: PDEModel, *positional, **options):
        opts = LeastSquaresOptions(*positional, **options)
        self.model = model
        self.settings = EstimatorSettings(opts.xtol, opts.ftol, opts.gtol, opts.max_evaluations, opts.step_tolerance)
        self.horizon = number(opts.horizon, "estimator.horizon", low=0.0, low_open=True)
        self.actuators = tuple(opts.actuators)
        theta0 = model.nominal_theta if opts.theta0 is None else opts.theta0
        try:
            theta0 = np.array(theta0, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise InputError("estimator.theta0", f"must be an array of numbers, got {theta0!r}") from None
        model.check_admissible(theta0, "estimator.theta0")
        self.theta0 = theta0
        self.constraints: LinearConstraints | None = model.admissible_constraints()
        self.estimate: Estimate | None = None
        self.data = Measurements.empty(model.domain.dim)
        self._cache: dict[bytes, list] = {}  # theta -> [solution, residual, Jacobian (None until asked)]
        self._pinned: set[bytes] = set()
        self._refused: set[bytes] = set()  # thetas rejected in this step
        self._counts = {"evaluations": 0, "solves": 0, "rejected": 0, "pde_seconds": 0.0}
        self._last_failure = ""
        self._ready = False

    def setup(self) -> "LeastSquaresEstimator":
        self.data = Measurements.empty(self.model.domain.dim)
        self.estimate = None
        self._cache.clear()
        self._ready = True
        return self

    @property
    def theta(self) -> np.ndarray:
        """The current estimate: theta0 until a step succeeds."""
        return self.theta0.copy() if self.estimate is None else self.estimate.theta_hat.copy()

    def restore(self, data: Measurements, estimate: Estimate | None) -> None:
        """Continue from a checkpoint: all data so far and the last successful estimate (re-solved there)."""
        if not self._ready:
            raise RuntimeError("LeastSquaresEstimator.restore: call setup() first")
        self.data = data
        self.estimate = None
        if estimate is not None:
            solution = self.model.solve(np.asarray(estimate.theta_hat, dtype=float), self.horizon, self.actuators)
            self.estimate = dataclasses.replace(estimate, solution=solution)

    # -- residual and Jacobian of the data so far --------------------------------

    def admissible(self, theta: np.ndarray) -> bool:
        try:
            self.model.check_admissible(theta)
        except InputError:
            return False
        return True

    def residual(self, theta: Sequence[float]) -> np.ndarray:
        """r = (z - y(theta)) / sigma over the data so far; +inf, without a solve, outside the admissible set."""
        theta = np.array(theta, dtype=float)
        self._counts["evaluations"] += 1
        found = self._solved(theta)
        if found is None:
            return np.full(len(self.data), np.inf)
        return found[1].copy()

    def jacobian(self, theta: Sequence[float]) -> np.ndarray:
        """J = dr/dtheta = -g / sigma at the data so far (the solve cached by `residual` at the same theta).

        NaN where `residual` is +inf.
        """
        theta = np.array(theta, dtype=float)
        if self._solved(theta) is None:
            return np.full((len(self.data), theta.size), np.nan)
        entry = self._cache[theta.tobytes()]
        if entry[2] is None:  # asked by the step, the line search and the final check alike
            entry[2] = -entry[0].evaluate(self.data.positions, self.data.times).g / self.data.sigma[:, None]
        return entry[2].copy()

    def _solved(self, theta: np.ndarray) -> tuple[Solution, np.ndarray] | None:
        """(solution, residual) at theta: cached or one solve; None if theta is inadmissible or the solve fails."""
        key = theta.tobytes()
        if key in self._cache:
            return tuple(self._cache[key][:2])
        if key in self._refused:
            return None
        if not self.admissible(theta):
            self._refused.add(key)
            self._counts["rejected"] += 1
            return None
        clock = time.perf_counter()
        try:
            solution = self.model.solve(theta, self.horizon, self.actuators)
        except SolverError as exc:
            self._refused.add(key)
            self._counts["rejected"] += 1
            self._last_failure = str(exc)
            return None
        finally:
            self._counts["pde_seconds"] += time.perf_counter() - clock
        self._counts["solves"] += 1
        self._remember(key, solution, self._residual_of(solution))
        return tuple(self._cache[key][:2])

    def _residual_of(self, solution: Solution) -> np.ndarray:
        return (self.data.values - solution.evaluate(self.data.positions, self.data.times).y) / self.data.sigma

    def _remember(self, key: bytes, solution: Solution, residual: np.ndarray) -> None:
        # Keep the start point (pinned), the best point so far (trf only accepts
        # decreases, so it ends there) and the newest (its Jacobian comes next).
        self._cache[key] = [solution, residual, None]
        costs = {k: float(entry[1] @ entry[1]) for k, entry in self._cache.items()}
        best = min(costs, key=costs.get)
        for k in list(self._cache):
            if k not in (key, best) and k not in self._pinned:
                del self._cache[k]

    # -- one step --------------------------------------------------------------------

    def make_step(self, measurements: Measurements) -> Estimate:
        """Add the new measurements and re-estimate theta from all data so far, from the last estimate."""
        if not self._ready:
            raise RuntimeError("LeastSquaresEstimator.make_step: call setup() first")
        started = time.perf_counter()
        start = self._add(measurements)
        m = start.size
        if len(self.data) < m:
            return self._failure(start, started, "no_data", f"{len(self.data)} samples cannot determine {m} parameters")
        theta, residual = start, self.residual(start)
        if not np.all(np.isfinite(residual)):
            detail = f" ({self._last_failure})" if self._last_failure else " (outside the admissible set)"
            return self._failure(start, started, "error", f"the model cannot be solved at the start {start.tolist()}"
                                                          f"{detail}")
        cost, iterations = float(residual @ residual), 0
        while True:
            step = self._step(theta)
            if step is None:  # J^T J singular: _success says so
                return self._success(theta, started, "singular", "", iterations)
            delta, gain, _ = step
            if self.settings.step_tolerance > 0 and gain < self.settings.step_tolerance ** 2:
                return self._success(theta, started, STEP_TOLERANCE, "a Gauss-Newton step would move theta by less "
                                     f"than step_tolerance = {self.settings.step_tolerance:g} standard errors",
                                     iterations)
            if gain <= self.settings.gtol * cost:
                return self._success(theta, started, "gtol", f"the constrained Gauss-Newton step would lower "
                                     f"||r||^2 by {gain:.3g} <= gtol ||r||^2", iterations)
            if float(np.linalg.norm(delta)) <= self.settings.xtol * (self.settings.xtol + float(np.linalg.norm(theta))):
                return self._success(theta, started, "xtol", f"the Gauss-Newton step {np.linalg.norm(delta):.3g} "
                                     f"<= xtol (xtol + ||theta||)", iterations)
            found = self._line_search(start, started, theta, residual, cost, delta, gain, iterations)
            if isinstance(found, Estimate):
                return found
            trial, trial_residual, trial_cost = found
            iterations += 1
            moved = float(np.linalg.norm(trial - theta))
            decrease = cost - trial_cost
            theta, residual, cost = trial, trial_residual, trial_cost
            if decrease <= self.settings.ftol * cost:
                return self._success(theta, started, "ftol", f"||r||^2 fell by {decrease:.3g} <= ftol ||r||^2",
                                     iterations)
            if moved <= self.settings.xtol * (self.settings.xtol + float(np.linalg.norm(theta))):
                return self._success(theta, started, "xtol", f"theta moved by {moved:.3g} <= xtol (xtol + ||theta||)",
                                     iterations)

    def _add(self, measurements: Measurements) -> np.ndarray:
        """Take the new measurements, forget the old data's residuals; the start (the last estimate, pinned)."""
        self._check_data(measurements)
        self.data = Measurements.concatenate([self.data, measurements])
        self._cache.clear()  # residuals of the old data
        self._pinned.clear()
        self._refused.clear()
        self._counts = {"evaluations": 0, "solves": 0, "rejected": 0, "pde_seconds": 0.0}
        self._last_failure = ""
        start = self.theta
        self._pinned.add(start.tobytes())
        if self.estimate is not None:  # the warm start's solve is the last estimate's: reuse it
            self._remember(start.tobytes(), self.estimate.solution, self._residual_of(self.estimate.solution))
        return start

    def _line_search(self, start, started, theta, residual, cost, delta, gain, iterations):
        """Backtracking along the step, which stays in the (convex) admissible set: (the accepted trial point,
        its residual, its cost), or the `Estimate` that ends the fit (a minimum to roundoff, or a failure)."""
        alpha, jd = 1.0, self.jacobian(theta) @ delta
        while True:
            if self._counts["evaluations"] >= self.settings.max_evaluations:
                return self._failure(start, started, "max_evaluations",
                                     f"{self.settings.max_evaluations} residual evaluations spent at theta = "
                                     f"{theta.tolist()} (||r||^2 = {cost:.6g})", attempted=theta,
                                     iterations=iterations)
            trial = self._inside(theta + alpha * delta)
            trial_residual = self.residual(trial)
            trial_cost = float(trial_residual @ trial_residual)
            predicted = cost - float(np.sum((residual + alpha * jd) ** 2))
            if np.isfinite(trial_cost) and cost - trial_cost >= SUFFICIENT_DECREASE * predicted:
                return trial, trial_residual, trial_cost
            alpha /= 2
            if alpha < MIN_STEP and gain <= STATIONARITY * max(1.0, cost):  # what is left is roundoff
                return self._success(theta, started, "gtol", f"no step lowers ||r||^2 = {cost:.3g} further, "
                                     f"and a Gauss-Newton step would gain {gain:.3g}: a minimum to roundoff",
                                     iterations)
            if alpha < MIN_STEP:
                return self._failure(start, started, "no_descent",
                                     f"no decrease of ||r||^2 = {cost:.6g} along the Gauss-Newton step from "
                                     f"theta = {theta.tolist()} down to {alpha:.1e} of it"
                                     + (f" ({self._last_failure})" if self._last_failure else ""),
                                     attempted=theta, iterations=iterations)

    def _step(self, theta: np.ndarray) -> tuple[np.ndarray, float, tuple[str, ...]] | None:
        """The constrained Gauss-Newton step from theta (solved: cached): delta minimizing ||r + J delta||
        subject to the model's linear constraints at theta + delta, its chi^2 gain ||r||^2 - ||r + J delta||^2
        and the labels of the constraints active there. None if J has not full column rank."""
        residual = self._solved(theta)[1]
        jac = self.jacobian(theta)
        if jac.shape[0] < jac.shape[1] or np.linalg.matrix_rank(jac) < jac.shape[1]:
            return None
        delta, active = constrained_gauss_newton_step(jac, residual, self.constraints, theta)
        gain = float(residual @ residual - np.sum((residual + jac @ delta) ** 2))
        return delta, max(gain, 0.0), active

    def _inside(self, theta: np.ndarray) -> np.ndarray:
        """theta moved into the model's linear admissible set if rounding left it outside: the step is
        computed in floating point (the least-distance program's error is ~1e-11 in theta), so its end can miss
        a bound it lies on by that much, on one CPU's BLAS kernels and not on another's."""
        return theta if self.constraints is None else project_inside(self.constraints, theta)

    def _success(self, theta_hat: np.ndarray, started: float, status: str, message: str, iterations: int) -> Estimate:
        """The estimate at theta_hat after checking that it is a minimum with a regular J^T J."""
        start = self.theta
        m = start.size
        solution, residual = self._solved(theta_hat)  # cached: the best point is kept
        jac = self.jacobian(theta_hat)
        u, s, vt = np.linalg.svd(jac, full_matrices=False)
        if s.size < m or s[-1] <= s[0] * max(jac.shape) * np.finfo(float).eps:
            return self._failure(start, started, "singular",
                                 f"J^T J is singular at theta = {theta_hat.tolist()} (singular values of J "
                                 f"{np.array2string(s, precision=3)}): the data so far do not determine theta",
                                 attempted=theta_hat, iterations=iterations)
        # At a (constrained) minimum the constrained Gauss-Newton step gains nothing: ftol or xtol met by
        # short steps far from one is not convergence.
        delta, gain, active = self._step(theta_hat)
        if gain > max(STATIONARITY * max(1.0, float(residual @ residual)), self.settings.step_tolerance ** 2):
            return self._failure(start, started, "not_stationary",
                                 f"the fit stopped ({message}) at theta = {theta_hat.tolist()}, not a minimum: "
                                 f"a Gauss-Newton step to {(theta_hat + delta).tolist()} would lower "
                                 f"||r||^2 = {residual @ residual:.6g} by {gain:.3g}",
                                 attempted=theta_hat, iterations=iterations)
        if active:  # a minimum on the admissible set's boundary: legitimate, and said
            status = f"{status}, bound"
            message = f"{message}; on the admissible set's boundary: {', '.join(active)} active"
        covariance = (vt.T / s**2) @ vt
        self.estimate = Estimate(theta_hat, covariance, True, status, message,
                                 float(np.linalg.norm(residual)), len(self.data), iterations,
                                 self._counts["evaluations"], self._counts["solves"], self._counts["rejected"],
                                 time.perf_counter() - started, solution, pde_seconds=self._counts["pde_seconds"],
                                 information=jac.T @ jac)  # the samples' FIM at theta_hat: the next plan's prior
        return self.estimate

    def _failure(self, start: np.ndarray, started: float, status: str, message: str,
                 attempted: np.ndarray | None = None, iterations: int = 0) -> Estimate:
        """The previous estimate, kept, with what went wrong (the estimator's state does not change)."""
        previous = self.estimate
        found = self._solved(start) if len(self.data) else None
        residual_norm = float(np.linalg.norm(found[1])) if found is not None else math.nan
        solution = previous.solution if previous is not None else (found[0] if found is not None else None)
        return Estimate(start, previous.covariance if previous is not None else None, False, status, message,
                        residual_norm, len(self.data), iterations, self._counts["evaluations"],
                        self._counts["solves"], self._counts["rejected"], time.perf_counter() - started, solution,
                        None if attempted is None else np.array(attempted, dtype=float),
                        pde_seconds=self._counts["pde_seconds"])

    def _check_data(self, measurements: Measurements) -> None:
        if not isinstance(measurements, Measurements):
            raise InputError("measurements", f"must be Measurements, got {type(measurements).__name__}")
        if len(measurements) == 0:
            return
        if measurements.dim != self.model.domain.dim:
            raise InputError("measurements.positions", f"must have {self.model.domain.dim} coordinates, "
                             f"got {measurements.dim}")
        outside = ~self.model.domain.contains(measurements.positions)
        if np.any(outside):
            raise InputError("measurements.positions", f"{measurements.positions[np.argmax(outside)].tolist()} "
                             f"lies outside the domain {self.model.domain}")
        times = measurements.times
        if np.any((times < 0) | (times > self.horizon * (1 + 1e-12))):
            bad = times[(times < 0) | (times > self.horizon * (1 + 1e-12))][0]
            raise InputError("measurements.times", f"must lie in [0, {self.horizon:g}], got {bad:g}")
