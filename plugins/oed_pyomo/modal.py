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

import dataclasses
import logging
import math
import time
from dataclasses import asdict, replace

import numpy as np

from oed.core.fim import smat
from oed.core.geometry import Window
from oed.core.problem import DesignProblem
from oed.design.planner import Plan, default_guesses, resample, with_stacked_actuators
from oed.errors import InputError, SolverError
from oed_pyomo.modal_error import reduced_model_error
from oed_pyomo.modal_nlp import ModalNLP
from oed_pyomo.options import WHERE, ModalOptions
from oed_pyomo.planner import PyomoDaePlanner, plan_details
from oed_pyomo.regions import checked_in_regions
from oed_pyomo.response import BalancedResponse
from oed_pyomo.surrogate import fit_vector_field
from oed_pyomo.trajectory import (collocate, collocation_points, criterion_objective, cumulative_fim, fim_scale,
                                  pin_scale_and_prior, require_nlp_form, trajectory_model)

log = logging.getLogger("oed")



class PyomoModalPlanner(ModalNLP, PyomoDaePlanner):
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
        if not problem.model.offers_modal_model:
            raise InputError("design.planner", f"model '{problem.model.name}' offers no modal reduced model "
                             "(PDEModel.modal_model); use the reduced_space planner")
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
        tau = self.tau = collocation_points(self.options.nfe, self.options.ncp, self.options.scheme)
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
        self.reference_scale = fim_scale(smat(r[-1]), prior0)
        criterion_objective(model, problem.criterion, (smat(r[-1]) + prior0) / self.reference_scale)

    def discretize(self, problem: DesignProblem):
        import pyomo.dae as dae  # deferred: only an NLP needs Pyomo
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

    def reader_sigmas(self) -> list[float]:
        return [v.sigma for v in self.sensor_vehicles]

    def guess_field(self, states, times) -> dict:
        return self.field_guess(states)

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
        return replace(final, status=status, iterations=plan.iterations + final.iterations, timings=timings, info=info,
                       details=plan_details(info))

    def read_plan(self, model, window, times, theta, scale, prior, result) -> Plan:
        import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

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
                "reduced_model": reduced_model_error(self, check, positions, g_nlp, fim_model),
                "solver": self.options.solver}
        return Plan(window=window, times=times, names=problem.names, roles=tuple(v.role for v in vehicles),
                    states=tuple(states), controls=tuple(controls), positions=positions, theta=theta,
                    criterion=problem.criterion.name, status=status, optimal=optimal,
                    iterations=result.iterations, fim_model=fim_model, fim_hifi=check.fim,
                    criteria_model=problem.criteria_values(fim_model), criteria_hifi=check.criteria,
                    timings={}, info=info, details=plan_details(info))
