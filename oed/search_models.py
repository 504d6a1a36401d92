"""The cheap models of the global phase (`oed.search`): Psi over the knots of the designed vehicles and its exact
gradient, without a PDE solve per evaluation.

- actuator designs with given sensors: the model's `SourceResponse` (`PDEModel.source_response`, declared by
  `PDEModel.offers_source_response`), whose error the model states;
- sensor designs: the PDE solution, solved once (the designed sensors do not change the field), evaluated with
  its spatial derivatives at every sensor and time: the high-fidelity Psi itself.
"""

from __future__ import annotations

import math

import numpy as np

from oed.errors import InputError
from oed.geometry import Path, Window
from oed.problem import DesignProblem


def velocity_controlled(problem: DesignProblem) -> str | None:
    """Why the designed vehicles cannot be parametrized by knots (None when they can: dx/dt = u per axis)."""
    d = problem.model.domain.dim
    for v in problem.designed:
        dyn = v.dynamics
        if not (len(dyn.state_names) == d == len(dyn.control_names) and tuple(dyn.position_indices) == tuple(range(d))):
            return f"vehicle {v.name!r} ({dyn.name}) is not velocity-controlled"
    return None


class CheapModel:
    """Psi over the knots of the designed vehicles and its exact gradient, without a PDE solve per evaluation."""

    description: str

    def value_and_gradient(self, knots_times: np.ndarray, knots: np.ndarray) -> tuple[float, np.ndarray]:
        raise NotImplementedError


_WEIGHTS: dict = {}


def _weights(knot_times: np.ndarray, times: np.ndarray) -> np.ndarray:
    """The hat weights of knots at `times` (`Path.interpolation_weights`), kept for the few grids a search uses."""
    key = (knot_times.tobytes(), times.tobytes())
    if key not in _WEIGHTS:
        if len(_WEIGHTS) > 16:
            _WEIGHTS.clear()
        _WEIGHTS[key] = Path(knot_times, np.zeros((knot_times.size, 1))).interpolation_weights(times)
    return _WEIGHTS[key]


class ActuatorCheapModel(CheapModel):
    """Designed actuators, given sensors: the model's `SourceResponse`."""

    def __init__(self, problem: DesignProblem, theta, window: Window, prior):
        sensors = [v.sensor() for v in problem.of_role("sensor")]
        given = [v.input() for v in problem.of_role("actuator") if not v.designed]
        sources = [v.input() for v in problem.designed]
        self.response = problem.model.source_response(theta, problem.horizon, sensors, window, given, sources)
        self.criterion, self.prior = problem.criterion, prior
        from oed.fim import trapezoid_weights

        self.weights = trapezoid_weights(self.response.observation_times)
        self.description = self.response.error

    def value_and_gradient(self, knot_times, knots):
        w_pos = _weights(knot_times, self.response.times)  # (T, K+1)
        positions = np.einsum("tk,nkd->ntd", w_pos, knots)
        g = self.response.sample(positions)  # (S, Q, m)
        value, g_bar = _psi_and_g_bar(self.criterion, self.weights, 1.0 / self.response.sigmas ** 2, g, self.prior)
        if g_bar is None:
            return math.inf, np.zeros_like(knots)
        d_positions = self.response.pullback(positions, g_bar)
        return value, np.einsum("tk,ntd->nkd", w_pos, d_positions)


def _psi_and_g_bar(criterion, weights, precision, g, prior):
    """Psi of eq. 8 from g at the sensors (S, Q, m) with quadrature `weights` (Q) and 1/sigma^2 `precision` (S),
    plus a prior, and dPsi/dg; (inf, None) where Psi is not finite."""
    scale = (precision[:, None] * weights[None, :])[:, :, None]  # (S, Q, 1): each sample's weight in eq. 8
    rows = g.reshape(-1, g.shape[-1])
    fim = (scale * g).reshape(rows.shape).T @ rows  # one matrix product, not a four-operand einsum
    if prior is not None:
        fim = fim + prior
    value = float(criterion.value(fim))
    if not math.isfinite(value):
        return math.inf, None
    grad_m = criterion.gradient(fim)
    grad_m = (grad_m + grad_m.T) / 2
    return value, 2 * scale * (g @ grad_m)


class SensorCheapModel(CheapModel):
    """Designed sensors: the field solved once, its spline at the sensors (exact at high fidelity): eq. 8 by the
    trapezoid rule of `oed.fim` and its gradient as `oed.gradients.criterion_gradient` takes it, in one evaluation
    of the solution at every sensor and time."""

    def __init__(self, problem: DesignProblem, theta, window: Window, prior):
        from oed.fim import quadrature_nodes, trapezoid_weights

        self.criterion, self.prior = problem.criterion, prior
        self.solution = problem.solve(theta)
        self.times = quadrature_nodes(self.solution, window)
        self.weights = trapezoid_weights(self.times)
        sensors = problem.of_role("sensor")
        self.designed = [j for j, v in enumerate(sensors) if v.designed]
        self.given = {j: v.path.position(self.times) for j, v in enumerate(sensors) if not v.designed}
        self.precision = np.array([1.0 / v.sigma ** 2 for v in sensors])
        # regions that are not boxes: a trial point may leave them, where the model has no field; such sensors
        # are read at the nearest points inside (the gradient exact wherever the path is inside)
        self.walls = {k: sensors[j].region for k, j in enumerate(self.designed) if not sensors[j].region.is_convex_box()}
        self.description = (f"the PDE solution at theta, solved once ({self.solution.discretization.describe()}); "
                            "the designed sensors do not change it, so this is the high-fidelity Psi")

    def value_and_gradient(self, knot_times, knots):
        w_pos = _weights(knot_times, self.times)  # (Q, K+1)
        n_sensors, q = len(self.precision), self.times.size
        x = np.empty((n_sensors, q, knots.shape[-1]))
        for j, p in self.given.items():
            x[j] = p
        x[self.designed] = np.matmul(w_pos, knots)  # (Q, K+1) @ (N, K+1, d)
        for k, region in self.walls.items():
            x[self.designed[k]] = region.nearest_inside(x[self.designed[k]], margin=1e-9)
        values = self.solution.evaluate(x.reshape(-1, x.shape[-1]), np.tile(self.times, n_sensors), gradient=True)
        g = values.g.reshape(n_sensors, q, -1)
        dg = values.dg.reshape(n_sensors, q, g.shape[-1], -1)
        value, g_bar = _psi_and_g_bar(self.criterion, self.weights, self.precision, g, self.prior)
        if g_bar is None:
            return math.inf, np.zeros_like(knots)
        d_position = np.matmul(g_bar[self.designed][:, :, None, :], dg[self.designed])[:, :, 0]  # (N, Q, d)
        return value, np.matmul(w_pos.T, d_position)


def cheap_model(problem: DesignProblem, theta, window: Window, prior) -> tuple[CheapModel | None, str]:
    """The cheap model of this problem and what it is, or None and why there is none."""
    reason = velocity_controlled(problem)
    if reason:
        return None, reason
    roles = {v.role for v in problem.designed}
    if roles == {"sensor"} and not problem.moves_the_source:
        model = SensorCheapModel(problem, theta, window, prior)
        return model, model.description
    if roles == {"sensor"}:
        return None, "designed sensors with designed actuators: no cheap model of joint designs yet"
    if roles == {"actuator"}:
        if not problem.model.offers_source_response:
            return None, f"model '{problem.model.name}' offers no source response (PDEModel.source_response)"
        try:
            model = ActuatorCheapModel(problem, theta, window, prior)
        except NotImplementedError as exc:
            return None, str(exc)
        return model, model.description
    return None, "joint designs of sensors and actuators: no cheap model yet"


