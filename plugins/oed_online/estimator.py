"""Re-estimation of theta from all data so far (section 5.1, eqs. 44-45; step 3 of section 5.2).

    theta_hat = argmin_theta 1/2 sum_p r_p(theta)^2,   r_p = (z_p - y(x_p, t_p; theta)) / sigma_p,

solved by `scipy.optimize.least_squares` (trust-region reflective, 'trf') with
the exact Jacobian J = -g / sigma: g = dy/dtheta is the exact derivative of the
model's discrete scheme at the measurement points (eq. 49 discretized), so J is
the derivative of the very residual being minimized (4e-10 relative to central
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
(diffusion: kappa = theta . phi > 0 everywhere, eq. 47). `least_squares` cannot
be given such a set (only box bounds), so a trial point outside it returns
residuals of +inf *without a solve*, after `model.check_admissible`; 'trf'
treats a non-finite residual as a failed step and shrinks its trust region to a
quarter of that step, so the iteration stays in the set and keeps the geometry
of the problem. Chosen over a bounded reparametrization, which needs the set's
shape (the model only answers yes or no) and distorts the Gauss-Newton
covariance, and over a penalty, which biases estimates near the boundary. A
trial point where the PDE solver fails (`SolverError`) is rejected the same way.
Steps are scaled by the Jacobian's column norms (x_scale='jac'): with unit
scaling the shrunk trust region is a ball and the iterates crept along the
boundary (from (0.05, 0.6, 0.8) to theta_true = (0.005, 0.5, 0.7): 50
evaluations spent at theta1 = 1e-11; scaled, 7 solves and 1 rejection). A fit
that still stalls against the boundary, with xtol or ftol met, is reported as
failed (status 'boundary') unless a full Gauss-Newton step from it would gain
nothing (`STATIONARITY`).

A statistical stop for the online loop (`step_tolerance` > 0): the fit ends at
the first point from which a full Gauss-Newton step would move theta by less
than `step_tolerance` standard errors, i.e. whose chi^2 gain ||P_J r||^2 is
below step_tolerance^2 (status 'step_tolerance'). Started from the previous
segment's estimate, the first Gauss-Newton step usually lands there: one PDE
solve per segment instead of two or three for scipy's 1e-10 tolerances, for a
difference far below the noise (0.002 standard errors measured, tests).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.optimize import least_squares

from oed.errors import InputError, SolverError
from oed.model import Actuator, PDEModel, Solution
from oed.online import Estimate, Estimator, Measurements

__all__ = ["Estimate", "EstimatorSettings", "LeastSquaresEstimator"]

# scipy's status codes of a converged least_squares
CONVERGED = {1: "gtol", 2: "ftol", 3: "xtol", 4: "ftol+xtol", -2: "step_tolerance"}
# A converged fit must be a minimum: a full Gauss-Newton step from it may lower
# ||r||^2 by at most this fraction (of max(1, ||r||^2): in the standardized
# residuals a change far below 1 is statistically nothing).
STATIONARITY = 1e-6


@dataclass(frozen=True)
class EstimatorSettings:
    """Tolerances of `least_squares` (relative; see its documentation), its evaluation budget, and a
    statistical stop: `step_tolerance` > 0 ends the fit at the first point from which a full Gauss-Newton
    step would move theta by less than that many standard errors (0: scipy's tolerances only)."""

    xtol: float = 1e-10
    ftol: float = 1e-10
    gtol: float = 1e-10
    max_evaluations: int = 50
    step_tolerance: float = 0.0

    def __post_init__(self):
        for name in ("xtol", "ftol", "gtol"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not (np.finfo(float).eps <= value < 1):
                raise InputError(f"estimator.{name}", f"must lie in [2.2e-16, 1), got {value!r}")
        if isinstance(self.max_evaluations, bool) or not isinstance(self.max_evaluations, (int, np.integer)) \
                or self.max_evaluations < 1:
            raise InputError("estimator.max_evaluations", f"must be an integer >= 1, got {self.max_evaluations!r}")
        if isinstance(self.step_tolerance, bool) or not isinstance(self.step_tolerance, (int, float)) \
                or not 0 <= self.step_tolerance < 1:
            raise InputError("estimator.step_tolerance", f"must lie in [0, 1) (standard errors), "
                             f"got {self.step_tolerance!r}")


class LeastSquaresEstimator(Estimator):
    """Least-squares re-estimation over all data so far: `setup()`, then `make_step(new_measurements)`.

    model: the design's model (its grid is the planner's). theta0: the first
    estimate (default: the model's nominal theta), which must be admissible;
    each step starts from the last successful estimate. The data accumulate:
    pass each step only the measurements that are new.
    """

    def __init__(self, model: PDEModel, theta0: Sequence[float] | None = None, horizon: float = 1.0,
                 actuators: Sequence[Actuator] = (), xtol: float = 1e-10, ftol: float = 1e-10, gtol: float = 1e-10,
                 max_evaluations: int = 50, step_tolerance: float = 0.0):
        self.model = model
        self.settings = EstimatorSettings(xtol, ftol, gtol, max_evaluations, step_tolerance)
        if not (isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon > 0):
            raise InputError("estimator.horizon", f"must be a number > 0, got {horizon!r}")
        self.horizon = float(horizon)
        self.actuators = tuple(actuators)
        if theta0 is None:
            theta0 = model.nominal_theta
        try:
            theta0 = np.array(theta0, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise InputError("estimator.theta0", f"must be an array of numbers, got {theta0!r}") from None
        model.check_admissible(theta0, "estimator.theta0")
        self.theta0 = theta0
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

        NaN where `residual` is +inf (scipy asks for J at the start point even then).
        """
        theta = np.array(theta, dtype=float)
        if self._solved(theta) is None:
            return np.full((len(self.data), theta.size), np.nan)
        entry = self._cache[theta.tobytes()]
        if entry[2] is None:  # asked by least_squares, the statistical stop and the final check alike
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
        m = start.size

        if len(self.data) < m:
            return self._failure(start, started, "no_data", f"{len(self.data)} samples cannot determine {m} parameters")
        if self.settings.step_tolerance > 0 and self._small_step(start):  # the new data moved nothing
            return self._success(start, started, CONVERGED[-2], "the start is within step_tolerance", 0)
        callback = None
        if self.settings.step_tolerance > 0:
            def callback(x):  # the statistical stop: StopIteration ends least_squares with status -2
                if self._small_step(np.asarray(x, dtype=float)):
                    raise StopIteration
        try:
            result = least_squares(self.residual, start, jac=self.jacobian, method="trf",
                                   xtol=self.settings.xtol, ftol=self.settings.ftol, gtol=self.settings.gtol,
                                   max_nfev=self.settings.max_evaluations, x_scale="jac", callback=callback)
        except InputError:  # bad input is the caller's to fix, not a failed fit
            raise
        except (ValueError, np.linalg.LinAlgError) as exc:  # e.g. "Residuals are not finite in the initial point"
            detail = f" ({self._last_failure})" if self._last_failure else ""
            return self._failure(start, started, "error", f"least_squares: {exc}{detail}")
        iterations = max(int(result.njev) - 1, 0)  # Jacobians after the first = accepted steps
        if result.status not in CONVERGED:
            return self._failure(start, started, "max_evaluations" if result.status == 0 else f"status {result.status}",
                                 result.message, attempted=result.x, iterations=iterations)
        return self._success(np.array(result.x, dtype=float), started, CONVERGED[result.status], result.message,
                             iterations)

    def _small_step(self, theta: np.ndarray) -> bool:
        """Whether a full Gauss-Newton step from theta (solved: cached) moves it by < step_tolerance standard
        errors: its chi^2 gain ||P_J r||^2 is the squared length of that step in the metric of (J^T J)^-1."""
        found = self._solved(theta)
        if found is None:
            return False
        jac = self.jacobian(theta)
        u, s, _ = np.linalg.svd(jac, full_matrices=False)
        if s.size < theta.size or s[-1] <= s[0] * max(jac.shape) * np.finfo(float).eps:
            return False
        return float(np.sum((u.T @ found[1]) ** 2)) < self.settings.step_tolerance ** 2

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
        # A trust region squeezed against the admissible set's boundary ends in
        # tiny steps that pass xtol/ftol without a minimum; at a minimum J^T r = 0,
        # so a full Gauss-Newton step (to theta_hat - J^+ r) would gain nothing.
        gain = float(np.sum((u.T @ residual) ** 2))  # ||r||^2 - ||r + J delta||^2 of that step
        if gain > max(STATIONARITY * max(1.0, float(residual @ residual)), self.settings.step_tolerance ** 2):
            target = theta_hat - (vt.T / s) @ (u.T @ residual)
            inside = self.admissible(target)
            return self._failure(start, started, "not_stationary" if inside else "boundary",
                                 f"least_squares stopped ({message}) at theta = {theta_hat.tolist()}, "
                                 f"not a minimum: a Gauss-Newton step to {target.tolist()} "
                                 f"({'inside' if inside else 'outside'} the admissible set) would lower "
                                 f"||r||^2 = {residual @ residual:.6g} by {gain:.3g}",
                                 attempted=theta_hat, iterations=iterations)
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
