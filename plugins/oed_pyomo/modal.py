"""Actuators and joint designs by pyomo.dae: the field's dependence on the actuators carried in the NLP.

When actuators move, the sensitivities depend on the design, so a fixed
surrogate of g (the `pyomo_dae` planner) no longer describes the problem. This
planner puts the modal reduced model of `oed.core.reduced` (r eigenmodes of
A(theta)) into the NLP, with the vehicles and the FIM states of eqs. 35-43 on
tau in [0, 1], t = T tau (collocation by pyomo.dae, Radau by default):

    ds_j/dtau     = T f(s_j, u_j)                                     (eq. 11 / 55)
    scale dr/dtau = T svec( sum_j g_j g_j^T / sigma_j^2 )             (eq. 35)

The field enters through the source projection s(a) = V^T F(a), r smooth
functions of an actuator's position a, held as exact polynomials (Chebyshev fits
to a measured tolerance, `surrogate.ChebyshevField`), so Ipopt gets exact
derivatives. Two formulations of g_j, chosen by `formulation`:

- "balanced" (all sensors given, section 6.2): only what the sensors read
  matters, so the modal system is cut by balanced truncation to the q states
  that carry it (`response.BalancedResponse`: tens of states instead of
  (m + 1) r), w' = A_q w + B_q f, g_i(x_j(t), t) = c_j(t) . (C_q w)_{j,i}, collocated
  with everything else, and the NLP carries only the q functions B_q s(a).
- "modal" (any sensors, joint designs): the modal states themselves are
  collocated, with Y = y_hat / c_y, G_i = g_hat_i / c_i of order one,

      dY_r/dtau  = T ( lambda_r Y_r + (b_r(t) + sum_a s_r(a)) / c_y ),
      dG_ir/dtau = T ( lambda_r G_ir + (c_y / c_i) sum_q C_i[r, q] Y_q ),    g_ji = c_i psi(x_j) . G_i,

  designed sensors reading the modes psi(x) through a Chebyshev fit of them.

Errors, all measured against the full PDE along the plan's paths and reported
with every plan (`info["reduced_model"]`): the modal truncation alone (the
modal model stepped like the full model), and the NLP's own g at the sensors and
its FIM against the high-fidelity re-check (truncation, time sampling, fits).

The NLP is built once per (theta, window) and re-solved for every start (the
FIM scale and the prior are CasADi parameters); a new theta or window rebuilds
it, since the modes themselves change. By default each plan is then polished at
full fidelity by the `reduced_space` planner (exact Psi and adjoint gradient),
which also reports the projected-gradient norm; `polish = ""` returns the NLP's
plan as it is.
"""

from __future__ import annotations

import logging
import math
import dataclasses
import time
from dataclasses import asdict, dataclass, replace

import numpy as np

from oed.core.fim import smat
from oed.core.geometry import Box, Path, Window
from oed.core.model import FieldValues
from oed.core.problem import DesignProblem, Trajectories
from oed.design.planner import Plan, default_guesses, resample, with_stacked_actuators
from oed.errors import InputError, SolverError
from oed_pyomo.planner import (SCHEMES, PyomoDaePlanner, apply_trajectory_guess, bound_vehicles, check_region_margin,
                               checked_in_regions, collocate, cumulative_fim, dynamics_constraint, fim_constraint,
                               pin_scale_and_prior, region_constraint, require_nlp_form, trajectory_model)
from oed_pyomo.response import BalancedResponse
from oed_pyomo.surrogate import ChebyshevField

log = logging.getLogger("oed")

WHERE = "design.planner"
FORMULATIONS = ("auto", "balanced", "modal")


@dataclass
class ModalOptions:
    nfe: int = 10  # finite elements
    ncp: int = 2  # collocation points per element
    scheme: str = "LAGRANGE-RADAU"
    formulation: str = "auto"  # "balanced" (given sensors), "modal" (any), "auto": balanced when it applies
    modes: int = 40  # r: eigenmodes of A(theta) in the reduced model
    balanced_tolerance: float = 1e-3  # Hankel singular values kept: sigma_q / sigma_1 above this
    balanced_order: int = 24  # at most this many balanced states
    fit_tolerance: float = 2e-3  # relative error of the Chebyshev fits of s(a) and psi(x)
    degree: int = 0  # fixed fit degree (0: the lowest meeting the tolerance)
    rank: int = 0  # fixed fit rank (0: the lowest meeting the tolerance)
    starts: int = 4  # multi-start: the given starts at rest, then random ones
    seed: int = 0
    solver: str = "casadi-ipopt"
    max_iter: int = 1000
    tol: float = 1e-6
    hessian: str = "exact"  # Ipopt's hessian_approximation: "exact" or "limited-memory"
    polish: str = "reduced_space"  # a planner that polishes each plan at full fidelity ("" for none)
    polish_segments: int = 20  # its knots per vehicle
    polish_iter: int = 100  # its iteration limit
    polish_margin: float = 0.05  # polish only plans within this of the best Psi at high fidelity so far (inf: all)
    region_margin: float = -1.0  # as pyomo_dae's: kept from the outside of a region that is not a box (regions.py)

    def __post_init__(self):
        for name, low in (("nfe", 1), ("ncp", 1), ("modes", 1), ("starts", 1), ("max_iter", 1), ("degree", 0),
                          ("rank", 0), ("polish_segments", 1), ("polish_iter", 1), ("balanced_order", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InputError(f"{WHERE}.{name}", f"must be an integer >= {low}, got {value!r}")
        if self.scheme not in SCHEMES:
            raise InputError(f"{WHERE}.scheme", f"must be one of {', '.join(SCHEMES)}, got {self.scheme!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise InputError(f"{WHERE}.seed", f"must be an integer >= 0, got {self.seed!r}")
        if self.hessian not in ("limited-memory", "exact"):
            raise InputError(f"{WHERE}.hessian", f"must be \"limited-memory\" or \"exact\", got {self.hessian!r}")
        if self.formulation not in FORMULATIONS:
            raise InputError(f"{WHERE}.formulation", f"must be one of {', '.join(FORMULATIONS)}, got "
                             f"{self.formulation!r}")
        if not (isinstance(self.polish_margin, (int, float)) and not isinstance(self.polish_margin, bool)
                and self.polish_margin >= 0):
            raise InputError(f"{WHERE}.polish_margin", f"must be a number >= 0 (or inf), got {self.polish_margin!r}")
        check_region_margin(self.region_margin)
        for name in ("tol", "fit_tolerance", "balanced_tolerance"):
            if not 0 < getattr(self, name) < 1:
                raise InputError(f"{WHERE}.{name}", f"must lie in (0, 1), got {getattr(self, name)}")


class _Sampled:
    """A vector field given as a function of position, dressed as a `Solution` for `ChebyshevField.fit`."""

    def __init__(self, function):
        self.function = function

    def evaluate(self, x, t, gradient=False):
        values = self.function(np.atleast_2d(x))
        return FieldValues(y=np.zeros(values.shape[0]), g=values)


def fit_vector_field(function, region: Box, tolerance: float, degree: int = 0, rank: int = 0,
                     degrees=(8, 12, 16, 20, 24, 28, 32, 40)) -> tuple[ChebyshevField, dict]:
    """Chebyshev fit of r functions of position over `region`: the lowest degree, then rank, whose error is
    within `tolerance`. Error: max over an offset 37 x 37 grid of |fit - f|_2 / max |f|_2 (vector norms
    over the r components), i.e. relative to the size of the whole vector, not of each component."""
    sampled = _Sampled(function)
    s = (np.arange(37) + 0.5) / 37
    lo, hi = np.array(region.lower), np.array(region.upper)
    x1, x2 = np.meshgrid(lo[0] + s * (hi[0] - lo[0]), lo[1] + s * (hi[1] - lo[1]), indexing="ij")
    exact = function(np.column_stack([x1.ravel(), x2.ravel()]))  # (P, r)
    size = np.linalg.norm(exact, axis=1).max()

    def error(field):
        approx = field.on_grid(s, s)[0].reshape(exact.shape[1], -1).T  # (P, r)
        return float(np.linalg.norm(approx - exact, axis=1).max() / size) if size > 0 else 0.0

    for p in ((degree,) if degree else degrees):
        full = ChebyshevField.fit(sampled, np.array([0.0]), p, region)
        err = error(full)
        if err <= tolerance or degree:
            break
    best, best_err = full, err
    for q in ((rank,) if rank else range(1, p + 1)):
        if q >= p + 1:
            break
        field = full.compressed(q)
        e = error(field)
        if e <= max(tolerance, err) or rank:
            best, best_err = field, e
            break
    return best, {"degree": best.degree, "rank": min(best.rank, best.degree + 1), "max_rel_error": best_err,
                  "check_points": int(exact.shape[0])}


class PyomoModalPlanner(PyomoDaePlanner):
    """Actuators (and sensors) by pyomo.dae collocation with a modal reduced model; Ipopt; polished at full fidelity."""

    Options = ModalOptions

    def __init__(self, registry, **options):
        self.options = ModalOptions(**options)  # names and types checked by Registry.create, ranges by it
        self.registry = registry
        self.solver_entry = registry.get("solvers", self.options.solver, f"{WHERE}.solver")
        self.polisher = None
        if self.options.polish:
            self.polisher = registry.create("planners", self.options.polish, f"{WHERE}.polish",
                                            {"segments": self.options.polish_segments,
                                             "max_iter": self.options.polish_iter}, registry)
        self.problem = None
        self.built_for = None
        self.best_polished = math.inf

    def sibling(self) -> "PyomoModalPlanner":
        return PyomoModalPlanner(self.registry, **asdict(self.options))

    def initial_guesses(self) -> list:
        """`starts` default guesses, the last with the actuators stacked (`oed.design.planner.with_stacked_actuators`)."""
        return with_stacked_actuators(self.problem, default_guesses(self.problem, self.options.starts,
                                                                    self.options.seed))

    # -- checks ------------------------------------------------------------------

    def check(self, problem: DesignProblem) -> None:
        designed = problem.designed
        if not designed:
            raise InputError("design.optimize", "nothing to design: no vehicle of the fleet is designed")
        if len({(v.dynamics.state_names, v.dynamics.control_names) for v in designed}) > 1:
            raise InputError("design.actuators.vehicle", "the pyomo_modal planner needs the same kind of vehicle "
                             "(states and controls) for every designed sensor and actuator")
        require_nlp_form(problem.criterion, "pyomo_modal")
        if problem.window.t0 != 0.0:
            raise InputError("design.window", "the pyomo_modal planner starts its reduced model from the initial "
                             "state at t = 0, so the window must start at 0")
        if not problem.of_role("sensor"):
            raise InputError("sensors", "a design needs at least one sensor")
        if self.options.formulation == "balanced" and any(v.designed for v in problem.of_role("sensor")):
            raise InputError(f"{WHERE}.formulation", "\"balanced\" needs every sensor on a given path; designed "
                             "sensors need \"modal\" (or \"auto\")")
        designed_sensors = [v for v in problem.of_role("sensor") if v.designed]
        if any(v.region != designed_sensors[0].region for v in designed_sensors):
            raise InputError("design.region", "the pyomo_modal planner needs one region for all designed sensors")
        try:
            problem.model.modal_model(problem.theta, 1)
        except NotImplementedError as exc:
            raise InputError("design.planner", f"{exc}; use the reduced_space planner") from None
        walled = [v for v in designed if not v.region.is_convex_box()]
        if walled and not problem.model.domain.is_convex_box():
            field = "design.region" if walled[0].role == "sensor" else "design.actuators.region"
            raise InputError(field, f"the pyomo_modal planner fits the reduced model's modes and "
                             f"sources on the bounding box of {walled[0].name}'s region, where model "
                             f"'{problem.model.name}' (domain {problem.model.domain}) has no field; use the "
                             "reduced_space planner")
        unknowns = problem.model.spatial_unknowns
        if unknowns is not None and self.options.modes >= unknowns:
            raise InputError(f"{WHERE}.modes", f"must be below the model's {unknowns} unknowns, got {self.options.modes}")

    @property
    def formulation(self) -> str:
        if self.options.formulation != "auto":
            return self.options.formulation
        return "modal" if any(v.designed for v in self.problem.of_role("sensor")) else "balanced"

    # -- setup: the NLP -----------------------------------------------------------

    def setup(self, problem: DesignProblem) -> None:
        self.check(problem)
        self.problem = problem
        self.best_polished = math.inf
        if self.polisher is not None:
            self.polisher.setup(problem)
        self.build(problem.theta, problem.window)

    def build(self, theta, window: Window) -> None:
        """The NLP for theta over `window`: the reduced model, what the design does not move, the smooth maps of
        what it moves, the Pyomo model with its scales and objective, and Ipopt's functions."""
        problem, opts = self.problem, self.options
        timings = dict.fromkeys(("modal_model", "response", "fits", "model_build", "nl_write", "casadi_build"), 0.0)
        clock = time.perf_counter()
        modal = self.modal = problem.model.modal_model(theta, opts.modes)
        timings["modal_model"] = time.perf_counter() - clock

        clock = time.perf_counter()
        tau = self.tau = self.collocation_points()
        self.times = window.t0 + window.duration * tau
        self.sensor_vehicles = problem.of_role("sensor")
        self.actuator_vehicles = problem.of_role("actuator")
        timings["model_build"] += time.perf_counter() - clock

        clock = time.perf_counter()
        directions = self.given_inputs(modal)
        timings["response"] = time.perf_counter() - clock
        clock = time.perf_counter()
        model, tau_model = self.discretize(problem)
        if not np.allclose(tau_model, tau):
            raise SolverError("the collocation points changed between two discretizations of the same options")
        self.model = model
        timings["model_build"] += time.perf_counter() - clock

        clock = time.perf_counter()
        self.fit_maps(modal, directions)
        timings["fits"] = time.perf_counter() - clock

        clock = time.perf_counter()
        self.scale_and_objective(model, window)
        timings["model_build"] += time.perf_counter() - clock

        log.info(f"building the NLP ({self.formulation} formulation, {modal.modes} modes, {len(tau)} collocation "
                 f"points) and its exact derivatives (once for every start) ...")
        self.solver = self.prepare(model, parameters=[model.scale, model.prior],
                                   options={"max_iter": opts.max_iter, "tol": opts.tol,
                                            "hessian_approximation": opts.hessian}, tee=False)
        for key in ("nl_write", "casadi_build"):
            timings[key] += self.solver.timings.get(key, 0.0)
        self.setup_timings = timings
        self.built_for = (np.asarray(theta, dtype=float).tobytes(), window)
        self._last = None

    def given_inputs(self, modal) -> np.ndarray:
        """What does not move with the design (the fixed forcing and given actuators, given sensors' modes) and,
        for the balanced formulation, the balanced response of the given sensors; returns the directions (r, q)
        in which the sources enter the NLP's states."""
        times, opts = self.times, self.options
        known = modal.forcing_projection(times)
        for v in self.actuator_vehicles:
            if not v.designed:
                known = known + modal.source_projection(v.actuator, v.path.position(times))
        self.given_modes = {v.name: modal.mode_values(v.path.position(times)) for v in self.sensor_vehicles
                            if not v.designed}
        self.known_full = known  # (K, r)
        if self.formulation == "balanced":
            samples = [known]
            for v in self.actuator_vehicles:
                if v.designed:
                    lo, hi = np.array(v.region.lower), np.array(v.region.upper)
                    grid = np.linspace(0.0, 1.0, 15)
                    x1, x2 = np.meshgrid(lo[0] + grid * (hi[0] - lo[0]), lo[1] + grid * (hi[1] - lo[1]))
                    samples.append(modal.source_projection(v.actuator, np.column_stack([x1.ravel(), x2.ravel()])))
            self.response = BalancedResponse(modal, [self.given_modes[v.name] for v in self.sensor_vehicles],
                                             np.vstack(samples), opts.balanced_tolerance, opts.balanced_order)
            directions = self.response.b.T  # (r, q)
            log.info(f"balanced model of the {len(self.sensor_vehicles)} given sensor(s): {self.response.order} states "
                     f"(of {(len(modal.parameter_names) + 1) * modal.modes}; error bound {self.response.error_bound:.1e})")
        else:
            self.response = None
            directions = np.eye(modal.modes)
        self.known_forcing = known @ directions  # (K, q) or (K, r)
        return directions

    def fit_maps(self, modal, directions: np.ndarray) -> None:
        """The smooth maps: s(a) (in the kept directions) per distinct source shape and region, psi(x) of the
        designed sensors."""
        opts = self.options
        self.source_fits, self.fit_report, fitted = {}, {}, {}
        for v in self.actuator_vehicles:
            if not v.designed:
                continue
            key = (v.actuator.source_shape(), v.region)
            if key not in fitted:
                # on the region's bounding box: the model's domain is a box (`check`), the map is defined there
                fitted[key] = fit_vector_field(lambda x, a=v.actuator: modal.source_projection(a, x) @ directions,
                                               v.region.bounds, opts.fit_tolerance, opts.degree, opts.rank)
                self.fit_report[f"source {v.name}"] = fitted[key][1]
            self.source_fits[v.name] = fitted[key][0]
        designed_sensors = [v for v in self.sensor_vehicles if v.designed]
        if designed_sensors:
            self.mode_fit, err = fit_vector_field(modal.mode_values, designed_sensors[0].region.bounds,
                                                  opts.fit_tolerance, opts.degree, opts.rank)
            self.fit_report["modes psi"] = err
        for name, err in self.fit_report.items():
            log.info(f"fit of {name}: Chebyshev degree {err['degree']}, rank {err['rank']}, max relative error "
                     f"{err['max_rel_error']:.2e}")

    def scale_and_objective(self, model, window: Window) -> None:
        """The variables' scales from the first guess, then the constraints and the objective."""
        problem = self.problem
        guess = default_guesses(problem, 1, window=window)[0]
        states, _ = resample(guess, self.times)
        field = self.field_guess(states)
        if field.get("w") is not None:
            # one scale for all: balanced states are of comparable size by construction, and a state that the
            # first guess leaves near zero must not get a huge coefficient
            self.c_w = np.full(field["w"].shape[1], max(float(np.abs(field["w"]).max()), 1e-12))
        if field.get("y_hat") is not None:
            self.c_y = max(float(np.abs(field["y_hat"]).max()), 1e-12)
            self.c_g = np.maximum(np.abs(field["g_hat"]).max(axis=(0, 2)), 1e-12)
        self.constrain(model, problem, window)
        r = cumulative_fim(field["g"], self.reader_sigmas(), self.times)
        m = len(model.P)
        self.set_parameters(model, window, 1.0, np.zeros((m, m)))
        prior0 = np.zeros((m, m)) if problem.prior_fim is None else problem.prior_fim
        self.reference_scale = self.fim_scale(smat(r[-1]), prior0)
        self.set_objective(model, problem, (smat(r[-1]) + prior0) / self.reference_scale)

    def collocation_points(self) -> np.ndarray:
        """The points of tau in [0, 1] that `discretize` will use (from a one-variable model)."""
        import pyomo.dae as dae  # deferred (all Pyomo imports here): only an NLP needs it
        import pyomo.environ as pyo

        probe = pyo.ConcreteModel()
        probe.t = dae.ContinuousSet(bounds=(0.0, 1.0))
        probe.x = pyo.Var(probe.t)
        probe.dx = dae.DerivativeVar(probe.x, wrt=probe.t)
        pyo.TransformationFactory("dae.collocation").apply_to(probe, nfe=self.options.nfe, ncp=self.options.ncp,
                                                              scheme=self.options.scheme)
        return np.array(sorted(probe.t))

    def discretize(self, problem: DesignProblem):
        import pyomo.dae as dae
        import pyomo.environ as pyo

        model = trajectory_model(problem, "modal_design", readers=len(problem.of_role("sensor")))
        if self.formulation == "balanced":
            model.B = pyo.RangeSet(0, self.response.order - 1)
            model.W = pyo.Var(model.B, model.t, initialize=0.0)
            model.dW = dae.DerivativeVar(model.W, wrt=model.t)
        else:
            model.M = pyo.RangeSet(0, self.options.modes - 1)
            model.Y = pyo.Var(model.M, model.t, initialize=0.0)
            model.G = pyo.Var(model.P, model.M, model.t, initialize=0.0)
            model.dY = dae.DerivativeVar(model.Y, wrt=model.t)
            model.dG = dae.DerivativeVar(model.G, wrt=model.t)
        return model, collocate(model, self.options.nfe, self.options.ncp, self.options.scheme)

    def set_parameters(self, model, window: Window, scale: float, prior: np.ndarray) -> None:
        """The NLP parameters of a plan: the FIM's scale and the prior (theta and the window are built in)."""
        pin_scale_and_prior(model, scale, prior)

    def constrain(self, model, problem: DesignProblem, window: Window) -> None:
        """Bounds, dynamics, the field (`constrain_balanced` or `constrain_modal`), FIM states, separations."""
        import pyomo.environ as pyo

        vehicles = problem.designed
        pos = list(vehicles[0].dynamics.position_indices)
        later = [t for t in model.t if t != 0.0]
        self.k_of = {t: k for k, t in enumerate(self.tau)}
        duration = float(window.duration)
        model.scale = pyo.Var(initialize=1.0)
        model.prior = pyo.Var(model.R, initialize=0.0)

        bound_vehicles(model, vehicles)  # each vehicle its own region and control bounds
        for n in model.N:
            for i in model.P:
                model.g[n, i, 0.0].fix(0.0)
        self.designed_index = {v.name: j for j, v in enumerate(vehicles)}
        source = self.source_expressions(model, pos)
        if self.formulation == "balanced":
            self.constrain_balanced(model, source, duration)
        else:
            self.constrain_modal(model, source, pos, duration)

        model.dynamics = dynamics_constraint(model, vehicles, duration)
        model.fim_states = fim_constraint(model, [v.sigma for v in self.sensor_vehicles], duration)  # eq. 35

        # keep-out discs and minimum distances at the collocation points (the polish keeps them exactly)
        if problem.keep_out:
            discs = range(len(problem.keep_out))
            model.keep_out = pyo.Constraint(model.J, discs, later, rule=lambda mdl, j, d, t: sum(
                (mdl.s[j, k, t] - problem.keep_out[d][0][i]) ** 2 for i, k in enumerate(pos))
                >= problem.keep_out[d][1] ** 2)
        self.region_rows = region_constraint(model, vehicles, self.tau, duration, self.options.region_margin)
        pairs = [(a, b, radius, None) if isinstance(b, int) else (a, None, radius, b.path.position(self.times))
                 for a, b, radius, _ in problem.separations()]
        if pairs:
            def distance_rule(mdl, p, t):
                a, b, radius, other = pairs[p]
                if b is not None:
                    return sum((mdl.s[a, k, t] - mdl.s[b, k, t]) ** 2 for k in pos) >= radius**2
                at = other[self.k_of[t]]
                return sum((mdl.s[a, k, t] - float(at[i])) ** 2 for i, k in enumerate(pos)) >= radius**2

            model.distance = pyo.Constraint(range(len(pairs)), model.t, rule=distance_rule)

    def source_expressions(self, model, pos):
        """source(j, t): the list of the kept source coordinates of designed actuator j at collocation time t."""
        import pyomo.environ as pyo

        actuators = [self.designed_index[v.name] for v in self.actuator_vehicles if v.designed]
        self.designed_actuators = actuators
        fits = {self.designed_index[v.name]: self.source_fits[v.name] for v in self.actuator_vehicles if v.designed}
        model.source_xi = pyo.Expression(actuators, [0, 1], model.t,
                                         rule=lambda mdl, j, a, t: fits[j].reference(mdl.s[j, pos[a], t], a))
        mode_cache, source_cache = {}, {}

        def mode_rule(mdl, j, t, q):
            if (j, t) not in mode_cache:
                mode_cache[j, t] = fits[j].mode_expressions(mdl.source_xi[j, 0, t], 0)
            return mode_cache[j, t][q]

        model.source_modes = pyo.Expression([(j, t, q) for j in actuators for t in model.t for q in range(fits[j].rank)],
                                            rule=mode_rule)

        def source(j, t):
            if (j, t) not in source_cache:
                modes = [model.source_modes[j, t, q] for q in range(fits[j].rank)]
                source_cache[j, t] = fits[j].field_expressions(modes, model.source_xi[j, 1, t], 0)
            return source_cache[j, t]

        return source

    def constrain_balanced(self, model, source, duration: float) -> None:
        """The balanced states W = w / c_w (`response.BalancedResponse`), collocated, and the given sensors' readings."""
        import pyomo.environ as pyo

        for q in model.B:
            model.W[q, 0.0].fix(0.0)
        a, c_w = self.response.a, self.c_w
        known, actuators = self.known_forcing, self.designed_actuators
        coupling = a * c_w[None, :] / c_w[:, None]

        def state_rule(mdl, q, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            forcing = float(known[self.k_of[t], q]) + sum(source(j, t)[q] for j in actuators)
            return mdl.dW[q, t] == duration * (sum(float(coupling[q, p]) * mdl.W[p, t] for p in mdl.B)
                                               + (1.0 / c_w[q]) * forcing)

        model.balanced_state = pyo.Constraint(model.B, model.t, rule=state_rule)
        readout = [rows * c_w[None, None, :] for rows in self.response.readout]  # (K, m, q) per sensor

        def reading_rule(mdl, n, i, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            row = readout[n][self.k_of[t], i]
            return mdl.g[n, i, t] == sum(float(row[q]) * mdl.W[q, t] for q in mdl.B)

        model.reading = pyo.Constraint(model.N, model.P, model.t, rule=reading_rule)

    def constrain_modal(self, model, source, pos, duration: float) -> None:
        """The collocated modal states (module docstring) and the sensors reading them."""
        import pyomo.environ as pyo

        for r in model.M:
            model.Y[r, 0.0].fix(0.0)
            for i in model.P:
                model.G[i, r, 0.0].fix(0.0)
        lam, couplings = self.modal.eigenvalues, self.modal.couplings
        c_y, c_g = self.c_y, self.c_g
        known, actuators = self.known_forcing, self.designed_actuators
        later = [t for t in model.t if t != 0.0]

        def state_rule(mdl, r, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            forcing = float(known[self.k_of[t], r]) + sum(source(j, t)[r] for j in actuators)
            return mdl.dY[r, t] == duration * (float(lam[r]) * mdl.Y[r, t] + (1.0 / c_y) * forcing)

        def sensitivity_rule(mdl, i, r, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            row = couplings[i, r] * (c_y / c_g[i])
            return mdl.dG[i, r, t] == duration * (float(lam[r]) * mdl.G[i, r, t]
                                                  + sum(float(row[q]) * mdl.Y[q, t] for q in mdl.M))

        model.modal_state = pyo.Constraint(model.M, model.t, rule=state_rule)
        model.modal_sensitivity = pyo.Constraint(model.P, model.M, model.t, rule=sensitivity_rule)

        sensors = self.sensor_vehicles
        designed = {n: self.designed_index[v.name] for n, v in enumerate(sensors) if v.designed}
        if designed:
            fit = self.mode_fit
            model.sensor_xi = pyo.Expression(list(designed.values()), [0, 1], later,
                                             rule=lambda mdl, j, a, t: fit.reference(mdl.s[j, pos[a], t], a))
            mode_cache, psi_cache = {}, {}

            def mode_rule(mdl, j, t, q):
                if (j, t) not in mode_cache:
                    mode_cache[j, t] = fit.mode_expressions(mdl.sensor_xi[j, 0, t], 0)
                return mode_cache[j, t][q]

            model.sensor_modes = pyo.Expression([(j, t, q) for j in designed.values() for t in later
                                                 for q in range(fit.rank)], rule=mode_rule)

            def psi_rule(mdl, j, t, r):
                if (j, t) not in psi_cache:
                    modes = [mdl.sensor_modes[j, t, q] for q in range(fit.rank)]
                    psi_cache[j, t] = fit.field_expressions(modes, mdl.sensor_xi[j, 1, t], 0)
                return psi_cache[j, t][r]

            model.psi = pyo.Expression(list(designed.values()), later, model.M, rule=psi_rule)

        def reading_rule(mdl, n, i, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            if n in designed:
                expr = sum(mdl.psi[designed[n], t, r] * mdl.G[i, r, t] for r in mdl.M)
            else:
                values = self.given_modes[sensors[n].name][self.k_of[t]]
                expr = sum(float(values[r]) * mdl.G[i, r, t] for r in mdl.M)
            return mdl.g[n, i, t] == float(c_g[i]) * expr

        model.reading = pyo.Constraint(model.N, model.P, model.t, rule=reading_rule)

    # -- guesses -------------------------------------------------------------------

    def forcing_along(self, states) -> np.ndarray:
        """The modal forcing f = V^T F (K, r) with the designed actuators at the given states' positions."""
        vehicles = self.problem.designed
        pos = list(vehicles[0].dynamics.position_indices)
        forcing = self.known_full.copy()
        for v in self.actuator_vehicles:
            if v.designed:
                x = states[self.designed_index_of(v.name)][:, pos]
                forcing += self.modal.source_projection(v.actuator, x)
        return forcing

    def designed_index_of(self, name: str) -> int:
        return [v.name for v in self.problem.designed].index(name)

    def field_guess(self, states, refine: int = 8) -> dict:
        """Forcing, modal states and sensor readings g (N, K, m) at the collocation times along guessed paths."""
        problem = self.problem
        vehicles = problem.designed
        pos = list(vehicles[0].dynamics.position_indices)
        forcing = self.forcing_along(states)
        if self.formulation == "balanced":
            w = self.response.simulate(self.times, forcing)
            return {"forcing": forcing, "w": w, "g": self.response.readings(w)}
        # states: Crank-Nicolson on a grid `refine` times finer than the collocation spacing
        paths = {v.name: Path(self.times, states[j][:, pos]) for j, v in enumerate(vehicles)}
        actuators = [v.input(paths.get(v.name)) for v in self.actuator_vehicles]
        steps = max(self.options.nfe * self.options.ncp * refine, 2)
        times, y_hat, g_hat = self.modal.simulate(actuators, float(self.times[-1]), steps)
        y = np.array([np.interp(self.times, times, y_hat[:, r]) for r in range(y_hat.shape[1])]).T
        g_hat = np.moveaxis(np.array([[np.interp(self.times, times, g_hat[:, i, r]) for r in range(g_hat.shape[2])]
                                      for i in range(g_hat.shape[1])]), 2, 0)  # (K, m, r)
        readings = []
        for v in self.sensor_vehicles:
            psi = (self.modal.mode_values(states[self.designed_index_of(v.name)][:, pos]) if v.designed
                   else self.given_modes[v.name])
            readings.append(np.einsum("kr,kir->ki", psi, g_hat))
        return {"forcing": forcing, "y_hat": y, "g_hat": g_hat, "g": np.array(readings)}

    def reader_sigmas(self) -> list[float]:
        return [v.sigma for v in self.sensor_vehicles]

    def guess_field(self, states, times) -> dict:
        return self.field_guess(states)

    def apply_guess(self, model, states, controls, guess: dict, r_scaled: np.ndarray) -> None:
        """The shared variables' start (`apply_trajectory_guess`), then the modal or balanced states."""
        apply_trajectory_guess(model, self.tau, states, controls, guess["g"], r_scaled)
        for k, t in enumerate(self.tau):
            if t == 0.0:
                continue
            if self.formulation == "balanced":
                for q in model.B:
                    model.W[q, t].set_value(float(guess["w"][k, q] / self.c_w[q]))
            else:
                for r in model.M:
                    model.Y[r, t].set_value(float(guess["y_hat"][k, r] / self.c_y))
                    for i in model.P:
                        model.G[i, r, t].set_value(float(guess["g_hat"][k, i, r] / self.c_g[i]))

    # -- make_step (the template of PyomoDaePlanner) ---------------------------------------

    def prepare_step(self, theta, window: Window) -> dict:
        """The reduced model is built for one theta and window: a new one rebuilds the NLP."""
        if window.t0 != 0.0:
            raise InputError("window", "the pyomo_modal planner plans from t = 0 (its reduced model starts at rest)")
        if self.built_for == (theta.tobytes(), window):
            return {}
        log.info("theta or the window changed: rebuilding the modal NLP")
        clock = time.perf_counter()
        self.build(theta, window)
        return {"rebuild": time.perf_counter() - clock}

    def make_step(self, theta, window: Window, start_state=None, prior_fim=None, warm=None) -> Plan:
        """One plan (the template of PyomoDaePlanner); a warm start that is a local optimum already
        (`Guess.polish_only`, the global phase's) is polished at full fidelity as it is, without the modal NLP,
        whose model error (`reduced_model`, percent) could only move it off."""
        if not (getattr(warm, "polish_only", False) and self.polisher is not None):
            return super().make_step(theta, window, start_state, prior_fim, warm)
        theta = np.asarray(self.problem.theta if theta is None else theta, dtype=float)
        final = self.polisher.make_step(theta, window, start_state, prior_fim, warm=warm)
        stage = {"polished": True, "from": "the warm start as given (a local optimum of the global phase; "
                                          "no modal NLP solve)"}
        self.best_polished = min(self.best_polished, final.value_hifi)
        return replace(final, timings={f"polish_{k}": v for k, v in final.timings.items()},
                       info={**final.info, "pyomo_modal": stage})

    def finish_step(self, plan: Plan, theta, window: Window, start_state, prior_fim, warm) -> Plan:
        """The NLP's plan polished at full fidelity (when near the best polished so far), and an exact warm start
        polished as it is too."""
        if self.polisher is None:
            return plan
        final = plan
        if plan.value_hifi > self.best_polished + self.options.polish_margin:
            log.info(f"not polished: Psi {plan.value_hifi:.5g} at high fidelity, more than polish_margin "
                     f"{self.options.polish_margin:g} above the best polished plan so far ({self.best_polished:.5g})")
            plan = final = dataclasses.replace(plan, info={**plan.info, "pyomo_modal": {"polished": False}})
        else:
            final = self.polished(plan, theta, window, start_state, prior_fim)
        if getattr(warm, "exact", False):  # a full-fidelity design to start from: polish it as it is, too
            direct = self.polished(plan, theta, window, start_state, prior_fim, start=warm)
            if direct.optimal and (not final.optimal or direct.value_hifi < final.value_hifi):
                final = direct
        if final is not plan:
            self.best_polished = min(self.best_polished, final.value_hifi)
        return final

    def polished(self, plan: Plan, theta, window, start_state, prior_fim, start=None) -> Plan:
        """The NLP's plan polished at full fidelity (or `start`, polished instead, the NLP's plan beside it); the
        NLP's own numbers kept in info["pyomo_modal"]."""
        final = self.polisher.make_step(theta, window, start_state, prior_fim, warm=plan if start is None else start)
        stage = {"polished": True, "status": plan.status, "iterations": plan.iterations, "optimal": plan.optimal,
                 "psi_nlp": plan.value_model, "psi_hifi": plan.value_hifi,
                 "from": "the NLP's plan" if start is None else "the warm start as given (exact)"}
        info = {**final.info, "pyomo_modal": stage,
                **{k: v for k, v in plan.info.items() if k in ("reduced_model", "nlp_size", "collocation", "fits",
                                                               "solver")}}
        timings = dict(plan.timings)
        for key, value in final.timings.items():
            timings[f"polish_{key}"] = value
        status = final.status if plan.optimal else f"{final.status} (modal NLP: {plan.status})"
        return replace(final, status=status, iterations=plan.iterations + final.iterations, timings=timings, info=info)

    def read_plan(self, model, window, times, theta, scale, prior, result) -> Plan:
        import pyomo.environ as pyo

        problem = self.problem
        vehicles = problem.designed
        pos = list(vehicles[0].dynamics.position_indices)
        tau, times = self.tau, self.times
        states = [np.array([[pyo.value(model.s[j, q, t]) for q in model.S] for t in tau]) for j in model.J]
        controls = [np.array([[pyo.value(model.u[j, q, t]) for q in model.U] for t in tau]) for j in model.J]
        g_nlp = np.array([[[pyo.value(model.g[n, i, t]) for i in model.P] for t in tau] for n in model.N])
        r_final = np.array([pyo.value(model.r[q, 1.0]) for q in model.R])
        fim_model = scale * smat(r_final) + prior
        positions = np.array([s[:, pos] for s in states])
        lo = np.array([v.region.lower for v in vehicles])[:, None, :]
        hi = np.array([v.region.upper for v in vehicles])[:, None, :]
        if np.any(positions < lo - 1e-6) or np.any(positions > hi + 1e-6):
            raise SolverError(f"the solver returned positions outside the region by more than 1e-6 ({result.status})")
        positions = np.clip(positions, lo, hi)
        along, region_report, status, optimal = checked_in_regions(vehicles, times, positions, result)
        check = problem.recheck(along, theta, window, prior)
        info = {"region": region_report,
                "nlp_size": {"variables": result.n_variables, "constraints": result.n_constraints},
                "collocation": {"scheme": self.options.scheme, "nfe": self.options.nfe, "ncp": self.options.ncp,
                                "points": int(times.size)},
                "fits": dict(self.fit_report),
                "reduced_model": self.reduced_model_error(check, positions, g_nlp, fim_model),
                "solver": self.options.solver}
        return Plan(window=window, times=times, names=problem.names, roles=tuple(v.role for v in vehicles),
                    states=tuple(states), controls=tuple(controls), positions=positions, theta=theta,
                    criterion=problem.criterion.name, status=status, optimal=optimal,
                    iterations=result.iterations, fim_model=fim_model, fim_hifi=check.fim,
                    criteria_model=problem.criteria_values(fim_model), criteria_hifi=check.criteria,
                    timings={}, info=info)

    def reduced_model_error(self, check, positions, g_nlp, fim_model) -> dict:
        """The reduced model against the full PDE along the plan's paths (module docstring).

        modal_g_error: the modal model stepped like the full model (its Crank-Nicolson and nt) against the full
        g at the sensors, max error / max |g| per parameter (the truncation alone); nlp_g_error: the NLP's g at
        the collocation points against the full g there (truncation, balancing, collocation, fits);
        fim_error: |M_nlp - M_hifi|_F / |M_hifi|_F.
        """
        problem, solution = self.problem, check.solution
        sensors, actuators = problem.fleet_along(Trajectories(self.times, positions))
        t_full, _, g_hat = self.modal.simulate(actuators, float(solution.times[-1]), solution.times.size - 1)
        m = g_nlp.shape[2]
        modal_err, nlp_err, scale = np.zeros(m), np.zeros(m), np.zeros(m)
        for n, sensor in enumerate(sensors):
            x_full = sensor.path.position(t_full)
            exact = solution.evaluate(x_full, t_full).g
            approx = np.einsum("kr,kir->ki", self.modal.mode_values(x_full), g_hat)
            scale = np.maximum(scale, np.abs(exact).max(axis=0))
            modal_err = np.maximum(modal_err, np.abs(approx - exact).max(axis=0))
            exact_c = solution.evaluate(sensor.path.position(self.times), self.times).g
            nlp_err = np.maximum(nlp_err, np.abs(g_nlp[n] - exact_c).max(axis=0))
        scale = np.where(scale > 0, scale, 1.0)
        out = {"formulation": self.formulation, "modes": self.modal.modes,
               "modal_g_error": float((modal_err / scale).max()), "nlp_g_error": float((nlp_err / scale).max()),
               "fim_error": float(np.linalg.norm(fim_model - check.fim) / np.linalg.norm(check.fim)),
               "modal_g_error_per_parameter": (modal_err / scale).round(6).tolist(),
               "nlp_g_error_per_parameter": (nlp_err / scale).round(6).tolist()}
        if self.response is not None:
            out["balanced_states"] = self.response.order
            out["balanced_error_bound"] = self.response.error_bound
        return out
