"""The cheap models of the global phase (`oed.design.search`): Psi over the knots of the designed vehicles and its exact
gradient, without a PDE solve per evaluation.

- actuator designs with given sensors: the model's `SourceResponse` (`PDEModel.source_response`, declared by
  `PDEModel.offers_source_response`), whose error the model states;
- sensor designs: the PDE solution, solved once (the designed sensors do not change the field), evaluated with
  its spatial derivatives at every sensor and time: the high-fidelity Psi itself;
- everything else that moves a source (given sensors that move, joint designs of sensors and actuators): the
  model's modal reduced model (`PDEModel.modal_model`, `oed.core.reduced.ModalModel` with
  `offers_position_gradients`) for the designed sources' part, the PDE solution for the given inputs' part
  (`ModalCheapModel`). Its only error is the truncation to MODAL_MODES = 100 modes: at the local optima of
  Table 1's setups 4 and 5 and the joint wave case on the default grid Psi_D within 2.0e-2 of the full PDE,
  differences between designs within 1.2e-2, 0.54 at poor designs (`python benchmarks/bench_search_modal.py`).
  Where the kernels apply they are used: their error is about 1e-5.

(Over 400 lines: the three cheap models and the robust one that stacks them share one interface and one choice,
`cheap_model`, which reads best beside them.)
"""

from __future__ import annotations

import copy
import math

import numpy as np

from oed.core.fim import quadrature_nodes, trapezoid_weights
from oed.core.geometry import Path, Window
from oed.core.problem import DesignProblem
from oed.core.robust import combine, lost_sets, needs_epigraph
from oed.errors import InputError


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
    exact: bool = False  # whether its Psi is the high-fidelity one (its optima are the problem's)

    def value_and_gradient(self, knots_times: np.ndarray, knots: np.ndarray) -> tuple[float, np.ndarray]:
        raise NotImplementedError

    def for_screening(self) -> "CheapModel":
        """The model the screening of many starts uses: this one, or a faster copy whose extra error is far
        below this one's (the optima are converged on this one)."""
        return self


class HatWeights:
    """The hat weights of knots at given times (`Path.interpolation_weights`), kept for the few grids a search
    uses: each cheap model owns one (its copies for the screening share it: the same grids)."""

    def __init__(self, size: int = 16):
        self.size = size
        self.kept: dict = {}

    def __call__(self, knot_times: np.ndarray, times: np.ndarray) -> np.ndarray:
        key = (knot_times.tobytes(), times.tobytes())
        if key not in self.kept:
            if len(self.kept) > self.size:
                self.kept.clear()
            self.kept[key] = Path(knot_times, np.zeros((knot_times.size, 1))).interpolation_weights(times)
        return self.kept[key]


class ActuatorCheapModel(CheapModel):
    """Designed actuators, given sensors: the model's `SourceResponse`."""

    def __init__(self, problem: DesignProblem, theta, window: Window, prior):
        sensors = [v.sensor() for v in problem.of_role("sensor")]
        given = [v.input() for v in problem.of_role("actuator") if not v.designed]
        sources = [v.input() for v in problem.designed]
        self.response = problem.model.source_response(theta, problem.horizon, sensors, window, given, sources)
        self.criterion, self.prior = problem.criterion, prior
        self.hats = HatWeights()
        self.weights = trapezoid_weights(self.response.observation_times)
        self.description = self.response.error
        self.kept = list(range(len(sources)))  # the designed actuators whose sources are on
        self._made_from = (problem, theta, window, sensors, given, sources)

    def without(self, lost) -> "ActuatorCheapModel":
        """A copy without the designed actuators `lost` (indices): their sources are off, their terms drop out of
        g (linear in the sources) and their knots get no gradient ([design.robust] lose)."""
        other = copy.copy(self)
        other.kept = [k for k in self.kept if k not in set(lost)]
        if self.response.offers_without:
            other.response = self.response.without([self.kept.index(k) for k in lost if k in self.kept])
        else:  # the model's response to the remaining sources alone
            problem, theta, window, sensors, given, sources = self._made_from
            other.response = problem.model.source_response(theta, problem.horizon, sensors, window, given,
                                                           [sources[k] for k in other.kept])
        return other

    def value_and_gradient(self, knot_times, knots):
        w_pos = self.hats(knot_times, self.response.times)  # (T, K+1)
        positions = np.einsum("tk,nkd->ntd", w_pos, knots[self.kept])
        g = self.response.sample(positions)  # (S, Q, m)
        value, g_bar = _psi_and_g_bar(self.criterion, self.weights, 1.0 / self.response.sigmas ** 2, g, self.prior)
        gradient = np.zeros_like(knots, dtype=float)
        if g_bar is None:
            return math.inf, gradient
        d_positions = self.response.pullback(positions, g_bar)
        gradient[self.kept] = np.einsum("tk,ntd->nkd", w_pos, d_positions)
        return value, gradient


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
    trapezoid rule of `oed.core.fim` and its gradient as `oed.core.gradients.criterion_gradient` takes it, in one evaluation
    of the solution at every sensor and time."""

    exact = True

    def __init__(self, problem: DesignProblem, theta, window: Window, prior):
        self.criterion, self.prior = problem.criterion, prior
        self.hats = HatWeights()
        self.solution = problem.solve(theta)
        self.times = quadrature_nodes(self.solution, window)
        self.weights = trapezoid_weights(self.times)
        self.readout = self.solution.readout(self.times)
        sensors = problem.of_role("sensor")
        self.designed = [j for j, v in enumerate(sensors) if v.designed]
        self.given = {j: v.path.position(self.times) for j, v in enumerate(sensors) if not v.designed}
        self.precision = np.array([1.0 / v.sigma ** 2 for v in sensors])
        # regions that are not boxes: a trial point may leave them, where the model has no field; such sensors
        # are read at the nearest points inside (the gradient exact wherever the path is inside)
        self.walls = {k: sensors[j].region for k, j in enumerate(self.designed) if not sensors[j].region.is_convex_box()}
        self.description = (f"the PDE solution at theta, solved once ({self.solution.discretization.describe()}); "
                            "the designed sensors do not change it, so this is the high-fidelity Psi; the screening "
                            "reads every other time node")

    def for_screening(self) -> "SensorCheapModel":
        """A copy on every other quadrature node (the window's ends kept; the trapezoid rule of those): half the
        points to read. Its Psi_D differs from this model's by 2e-4 (median) along random walks and 5e-4 at the
        optima of Figs. 2a and 2b (at most 1e-2 on walks whose M is near singular; tests/test_search.py), below
        the differences the screening ranks by; the optima it finds are converged on this model."""
        coarse = copy.copy(self)
        keep = np.unique(np.r_[np.arange(0, self.times.size, 2), self.times.size - 1])
        coarse.times = self.times[keep]
        coarse.weights = trapezoid_weights(coarse.times)
        coarse.readout = self.solution.readout(coarse.times)
        coarse.given = {j: p[keep] for j, p in self.given.items()}
        return coarse

    def without(self, lost) -> "SensorCheapModel":
        """A copy without the designed sensors `lost` (indices among the designed ones): their 1/sigma^2 is 0, so
        they add nothing to M and their knots get no gradient ([design.robust] lose)."""
        other = copy.copy(self)
        other.precision = self.precision.copy()
        other.precision[[self.designed[j] for j in lost]] = 0.0
        return other

    def value_and_gradient(self, knot_times, knots):
        w_pos = self.hats(knot_times, self.times)  # (Q, K+1)
        n_sensors, q = len(self.precision), self.times.size
        x = np.empty((n_sensors, q, knots.shape[-1]))
        for j, p in self.given.items():
            x[j] = p
        x[self.designed] = np.matmul(w_pos, knots)  # (Q, K+1) @ (N, K+1, d)
        for k, region in self.walls.items():
            x[self.designed[k]] = region.nearest_inside(x[self.designed[k]], margin=1e-9)
        g, dg = self.readout(x)
        value, g_bar = _psi_and_g_bar(self.criterion, self.weights, self.precision, g, self.prior)
        if g_bar is None:
            return math.inf, np.zeros_like(knots)
        d_position = np.matmul(g_bar[self.designed][:, :, None, :], dg[self.designed])[:, :, 0]  # (N, Q, d)
        return value, np.matmul(w_pos.T, d_position)


class ModalCheapModel(CheapModel):
    """Designed actuators and/or sensors on the model's modal reduced model (`oed.core.reduced.ModalModel`, from
    `PDEModel.modal_model`), for what the response kernels cannot do: given sensors that move, joint designs.

    The field splits by linearity: the given inputs' part (the fixed forcing, given actuators) is the PDE
    solution itself, solved once; the designed sources' part is the modal (y_hat, g_hat) system stepped with
    the solution's own time steps by Crank-Nicolson as `ModalModel.simulate` does (y_hat = P f with P the
    scheme's lower-triangular propagator per mode, g_hat_i = P C_i y_hat), read by each sensor through
    psi(x(t)) at the FIM's quadrature nodes (linear in time between steps, as a solution is evaluated). The
    gradient is the discrete adjoint of exactly that: P^T and C^T backward, then d s/da and d psi/dx
    (`ModalModel.source_projection_and_gradient`, `mode_values_and_gradients`) and the hat weights of the knots.
    The only error against the full PDE is the truncation to r modes of the designed sources' part (the
    sensitivities converge slowly in r: A_i y amplifies the Gaussian source's fine scales); it is measured,
    never assumed. At the default MODAL_MODES = 100 on the default grid (60 x 60 nodes, 120 steps),
    `python benchmarks/bench_search_modal.py` on Table 1's setups 4 and 5 and the joint wave case: at the
    local optima SLSQP reaches on the cheap model from random walks (the designs whose ranking matters) Psi_D
    within 2.0e-2 of the full PDE and differences of Psi_D between two designs within 1.2e-2; along the random
    walks themselves (poor designs, M near singular) within 0.54; 7-15 ms per evaluation of Psi and its gradient.
    60 modes: 6.7e-2 at the optima, 4.5-9 ms; 150 modes: 1.6e-2, 13-27 ms. The steps are the solution's
    stored times: a model that keeps every k-th step, extrapolates two grids or starts by backward Euler steps
    differently from this Crank-Nicolson, an error of its own that the comparison with the full PDE includes.
    """

    def __init__(self, problem: DesignProblem, theta, window: Window, prior, modes: int | None = None):
        modes = MODAL_MODES if modes is None else modes
        unknowns = problem.model.spatial_unknowns
        if unknowns is not None:
            modes = min(modes, unknowns - 1)
        self.criterion, self.prior = problem.criterion, prior
        self.hats = HatWeights()
        self.modal = problem.model.modal_model(theta, modes)
        if not self.modal.offers_position_gradients:
            raise NotImplementedError(f"the modal model of '{problem.model.name}' offers no derivatives of its "
                                      "modes and source projection in the positions (ModalModel."
                                      "offers_position_gradients)")
        given_inputs = [v.input() for v in problem.of_role("actuator") if not v.designed]
        self.base = problem.solve(theta, given_inputs)  # the given inputs' part, at high fidelity
        self.step_times = np.asarray(self.base.times, dtype=float)
        self.times = quadrature_nodes(self.base, window)
        self.weights = trapezoid_weights(self.times)
        self.observe = self.hats(self.step_times, self.times)
        self.propagator = _crank_nicolson_propagator(self.modal.eigenvalues, self.step_times)
        designed = {v.name: k for k, v in enumerate(problem.designed)}
        sensors = problem.of_role("sensor")
        self.precision = np.array([1.0 / v.sigma ** 2 for v in sensors])
        self.sources = [(designed[v.name], v.input()) for v in problem.of_role("actuator") if v.designed]
        self.designed_sensors = [(j, designed[v.name]) for j, v in enumerate(sensors) if v.designed]
        self.walls = {j: v.region for j, v in enumerate(sensors) if v.designed and not v.region.is_convex_box()}
        self.given = {}
        for j, v in enumerate(sensors):
            if not v.designed:
                x = v.path.position(self.times)
                self.given[j] = (self.base.evaluate(x, self.times).g, self.modal.mode_values(x))
        self.description = (f"the given inputs' field solved once ({self.base.discretization.describe()}) plus "
                            f"the designed sources' part on {self.modal.modes} modes, Crank-Nicolson with the "
                            "solve's steps; at 100 modes on the default grid Psi_D within 2e-2 of the full PDE at "
                            "local optima (0.54 at poor designs), benchmarks/bench_search_modal.py")

    def value_and_gradient(self, knot_times, knots):
        # layouts for batched matrix products: per mode (r, T, m) through the propagator, per quadrature node
        # (Q, r, m) for the readout
        t_count, q_count = self.step_times.size, self.times.size
        couplings, propagator = self.modal.couplings, self.propagator
        m, r = couplings.shape[0], self.modal.modes
        flat_couplings = couplings.reshape(m * r, r)  # rows (i, r), columns s: C_i[r, s]
        forcing = np.zeros((t_count, r))
        derivatives = []
        if self.sources:
            w_step = self.hats(knot_times, self.step_times)  # (T, K+1)
            for k, source in self.sources:
                s, ds = self.modal.source_projection_and_gradient(source, w_step @ knots[k])
                forcing += s
                derivatives.append(ds)
        y = np.matmul(propagator, forcing.T[:, :, None])[:, :, 0]  # (r, T)
        coupled = (flat_couplings @ y).reshape(m, r, t_count).transpose(1, 2, 0)  # (r, T, m)
        g_hat = np.matmul(propagator, coupled)  # (r, T, m)
        g_hat_q = (self.observe @ g_hat.transpose(1, 0, 2).reshape(t_count, r * m)).reshape(q_count, r, m)
        n_sensors = self.precision.size
        psi = np.empty((q_count, n_sensors, r))  # psi(x_j(t_q))
        g = np.empty((q_count, n_sensors, m))  # the given inputs' part, then + psi . g_hat
        for j, (g_given, psi_j) in self.given.items():
            psi[:, j], g[:, j] = psi_j, g_given
        if self.designed_sensors:
            w_obs = self.hats(knot_times, self.times)  # (Q, K+1)
            x = np.concatenate([self._inside(j, w_obs @ knots[k]) for j, k in self.designed_sensors])
            base = self.base.evaluate(x, np.tile(self.times, len(self.designed_sensors)), gradient=True)
            psi_moving, dpsi_moving = self.modal.mode_values_and_gradients(x)
            columns = [j for j, _ in self.designed_sensors]
            psi[:, columns] = psi_moving.reshape(len(columns), q_count, r).transpose(1, 0, 2)
            g[:, columns] = base.g.reshape(len(columns), q_count, m).transpose(1, 0, 2)
        g += np.matmul(psi, g_hat_q)
        value, g_bar = _psi_and_g_bar(self.criterion, self.weights, self.precision, g.transpose(1, 0, 2), self.prior)
        if g_bar is None:
            return math.inf, np.zeros_like(knots)
        g_bar = g_bar.transpose(1, 0, 2)  # (Q, S, m)
        gradient = np.zeros_like(knots, dtype=float)
        if self.designed_sensors:
            d = knots.shape[-1]
            dg_base = base.dg.reshape(len(columns), q_count, m, d)
            dpsi_moving = dpsi_moving.reshape(len(columns), q_count, r, d)
            for n, (j, k) in enumerate(self.designed_sensors):
                dg = dg_base[n] + np.matmul(dpsi_moving[n].transpose(0, 2, 1), g_hat_q).transpose(0, 2, 1)  # (Q, m, d)
                gradient[k] += w_obs.T @ np.einsum("qi,qic->qc", g_bar[:, j], dg)
        if self.sources:
            # the discrete adjoint: g_hat_q -> g_hat -> coupling -> y_hat -> forcing, each step transposed
            g_hat_q_bar = np.matmul(psi.transpose(0, 2, 1), g_bar)  # (Q, r, m)
            g_hat_bar = (self.observe.T @ g_hat_q_bar.reshape(q_count, r * m)).reshape(t_count, r, m).transpose(1, 0, 2)
            coupled_bar = np.matmul(propagator.transpose(0, 2, 1), g_hat_bar)  # (r, T, m)
            y_bar = flat_couplings.T @ coupled_bar.transpose(2, 0, 1).reshape(m * r, t_count)  # (r, T)
            forcing_bar = np.matmul(propagator.transpose(0, 2, 1), y_bar[:, :, None])[:, :, 0].T  # (T, r)
            for (k, _), ds in zip(self.sources, derivatives):
                gradient[k] += w_step.T @ np.einsum("tr,trc->tc", forcing_bar, ds)
        return value, gradient

    def without(self, lost) -> "ModalCheapModel":
        """A copy without the designed vehicles `lost` (indices among all designed ones, [design.robust] lose):
        a lost actuator's source is off (its term drops out of the forcing, linear in the sources), a lost
        sensor's 1/sigma^2 is 0; their knots get no gradient."""
        other = copy.copy(self)
        other.sources = [(k, source) for k, source in self.sources if k not in set(lost)]
        other.precision = self.precision.copy()
        other.precision[[j for j, k in self.designed_sensors if k in set(lost)]] = 0.0
        return other

    def for_screening(self) -> "ModalCheapModel":
        """A copy on the modal model in single precision (`ModalModel.in_single_precision`): Psi within ~1e-5
        of this model's, against its 2e-2 of the full PDE."""
        single = copy.copy(self)
        single.modal = self.modal.in_single_precision()
        return single

    def _inside(self, j: int, x: np.ndarray) -> np.ndarray:
        """A designed sensor's trial points, moved to the nearest points inside a region that is not a box."""
        return self.walls[j].nearest_inside(x, margin=1e-9) if j in self.walls else x


MODAL_MODES = 100  # the default of `ModalCheapModel` (class docstring: its measured error)


def _crank_nicolson_propagator(eigenvalues: np.ndarray, times: np.ndarray) -> np.ndarray:
    """P (r, T, T) with z = P u for z' = lambda z + u by Crank-Nicolson on `times` from z(0) = 0, each mode
    decoupled: z_{k+1} = (1 + dt/2 lambda) / (1 - dt/2 lambda) z_k + dt/2 / (1 - dt/2 lambda) (u_k + u_{k+1})."""
    dt = np.diff(times)[:, None]
    lam = np.asarray(eigenvalues, dtype=float)[None, :]
    alpha = (1 + dt / 2 * lam) / (1 - dt / 2 * lam)  # (T-1, r)
    beta = (dt / 2) / (1 - dt / 2 * lam)
    out = np.zeros((lam.size, times.size, times.size))
    for k in range(times.size - 1):
        out[:, k + 1] = alpha[k][:, None] * out[:, k]
        out[:, k + 1, k] += beta[k]
        out[:, k + 1, k + 1] += beta[k]
    return out


def cheap_model(problem: DesignProblem, theta, window: Window, prior) -> tuple[CheapModel | None, str]:
    """The cheap model of this problem and what it is, or None and why there is none.

    Designed sensors alone: the solved field (exact). Designed actuators with static given sensors: the
    model's response kernels (`ActuatorCheapModel`, more exact than modes). Everything else with a designed
    actuator (given sensors that move, joint designs): the modal model (`ModalCheapModel`)."""
    reason = velocity_controlled(problem)
    if reason:
        return None, reason
    if problem.robust is not None:
        model = RobustCheapModel(problem, window, prior, problem.robust_reference)
        return model, model.description
    roles = {v.role for v in problem.designed}
    if not problem.moves_the_source:
        model = SensorCheapModel(problem, theta, window, prior)
        return model, model.description
    kernels = "joint designs of sensors and actuators"
    if roles == {"actuator"}:
        if not problem.model.offers_source_response:
            kernels = f"model '{problem.model.name}' offers no source response (PDEModel.source_response)"
        else:
            try:
                model = ActuatorCheapModel(problem, theta, window, prior)
            except NotImplementedError as exc:
                kernels = str(exc)
            else:
                return model, model.description
    if not problem.model.offers_modal_model:
        return None, (f"no response kernels ({kernels}) and no modal model (model '{problem.model.name}' offers no "
                      "modal reduced model: PDEModel.modal_model)")
    try:
        model = ModalCheapModel(problem, theta, window, prior)
    except NotImplementedError as exc:  # a modal model without the derivatives in the positions
        return None, f"no response kernels ({kernels}) and no modal model ({exc})"
    return model, f"{model.description} (no response kernels: {kernels})"


class RobustCheapModel(CheapModel):
    """[design.robust]: one cheap model per planning sample theta_k (`DesignProblem.sample_problems`) and per lost
    set of designed vehicles (`per_sample`: their Psi and gradients), and the exact risk measure over them
    (`oed.core.robust.combine`; its gradient the sum of the per-sample gradients times a subgradient
    dR/dPsi_{k,l}). `epigraph`: the aggregate is not smooth, so `oed.design.search.local_optimum` minimizes its
    epigraph form over the per-sample values. K samples cost K evaluations of the nominal cheap model (times the
    lost sets)."""

    def __init__(self, problem: DesignProblem, window: Window, prior, reference=None):
        spec = problem.robust
        self.aggregate, self.weights = spec.aggregate, spec.draw().weights
        self.reference = None if reference is None else np.asarray(reference, dtype=float)
        self.lost = lost_sets(len(problem.designed), spec.lose)  # of every designed vehicle, either role
        self.models = []
        for sub in problem.sample_problems():
            base, why = cheap_model(sub, sub.theta, window, prior)
            if base is None:
                raise InputError("design.robust", f"the global phase has no cheap model here ({why})")
            self.models.append([base.without(lost) if lost else base for lost in self.lost])
        self.exact = self.models[0][0].exact
        self.epigraph = needs_epigraph(self.aggregate, len(self.lost))
        form = " (exact epigraph form)" if self.epigraph else ""
        self.description = (f"{spec.aggregate.describe()}{form} over {len(self.models)} samples x {len(self.lost)} "
                            f"lost sets of: {self.models[0][0].description}")

    def per_sample(self, knot_times, knots) -> tuple[np.ndarray, np.ndarray]:
        """Psi (K, L) per sample and lost set and its gradients over the knots (K, L, *knots.shape)."""
        psi = np.empty((len(self.models), len(self.lost)))
        grads = np.empty(psi.shape + knots.shape)
        for k, row in enumerate(self.models):
            for j, model in enumerate(row):
                psi[k, j], grads[k, j] = model.value_and_gradient(knot_times, knots)
        return psi, grads

    def value_and_gradient(self, knot_times, knots):
        psi, grads = self.per_sample(knot_times, knots)
        value, coefficients, _ = combine(psi, self.weights, self.aggregate, self.reference)
        if not math.isfinite(value):
            return math.inf, np.zeros_like(knots)
        return value, sum(c * g for c, g in zip(coefficients.ravel(), grads.reshape((-1,) + knots.shape)))

    def for_screening(self) -> "RobustCheapModel":
        screening = copy.copy(self)
        screening.models = [[m.for_screening() for m in row] for row in self.models]
        return screening
