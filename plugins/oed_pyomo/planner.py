"""The Mayer-form sensor-trajectory problem (eqs. 35-43) as a pyomo.dae NLP, built once, re-solved per plan.

Time is normalized: tau in [0, 1] and t = t0 + T tau on the plan's window
[t0, t0 + T]. Variables on the collocation grid: the vehicle states s_j and
controls u_j (piecewise constant on each finite element), the sensitivities
g_j at each sensor, and the FIM states r with

    scale * dr/dtau = T svec( sum_j g_j g_j^T / sigma_j^2 ),   r(0) = 0        (eq. 35)
    ds_j/dtau = T f(s_j, u_j)                                                   (eq. 11)

so that M = scale * Smat(r(1)) + M_prior (eq. 36); `scale` (the first
guess's largest mean FIM eigenvalue) keeps r of order one. The objective is
the criterion of M (eq. 39) in the smooth form its plugin supplies. g_j(t) =
g(x_j(t), t) comes from a Chebyshev surrogate of the high-fidelity solution
fitted at the collocation times and compressed to low rank (`surrogate.py`).
Collocation is Lagrange-Radau by default: with ncp points per element it
integrates r with order 2 ncp - 1 in time.

Everything that changes between plans is an NLP parameter, not part of the
structure: the surrogate's coefficients, T, the scale and the prior (Pyomo
variables with lb = ub, moved into CasADi's parameter vector). Starts are
decision variables whose bounds pin them where they are fixed. So `setup`
writes and differentiates the NLP once, and `make_step` is a PDE solve (or a
cached one), a refit at fixed degree and rank, and a warm-started Ipopt solve.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time

import numpy as np

import oed.core.fim
import oed.io.cache
from oed.core.fim import smat
from oed.core.geometry import Window
from oed.core.problem import DesignProblem
from oed.design.planner import Plan, PlanDetails, Planner, default_guesses, resample
from oed.errors import InputError, SolverError
from oed_pyomo import regions, surrogate, trajectory
from oed_pyomo.options import WHERE, PyomoOptions
from oed_pyomo.regions import REGION_ROW_OFF, checked_in_regions, region_constraint
from oed_pyomo.surrogate import ChebyshevField, declare_coefficients, field_rows, pin_coefficients
from oed_pyomo.trajectory import (apply_trajectory_guess, bound_vehicles, collocate, criterion_objective,
                                  cumulative_fim, dynamics_constraint, fim_constraint, fim_scale, guess_states,
                                  pin, pin_scale_and_prior, require_nlp_form, trajectory_model)

log = logging.getLogger("oed")

CACHE_WORDS = {"off": "cache off", "built": "built; kept in the NLP cache",
               "memory": "reused from this process's NLP cache, checked against the model",
               "disk": "from the NLP file in the user cache, checked against the model",
               "none": "the solver writes the model at every solve"}


class PyomoDaePlanner(Planner):
    """Sensor trajectories by pyomo.dae collocation of eqs. 35-43 (Ipopt), NLP built once per run."""

    Options = PyomoOptions
    #: log-sum-exp rows keep every collocation point outside the convex pieces of the region's complement, with a
    #: margin that keeps the segments between them outside too; every plan is checked segment by segment (regions.py)
    keeps_paths_in_nonconvex_regions = True

    def __init__(self, registry, **options):
        self.options = PyomoOptions(**options)  # names and types checked by Registry.create, ranges by it
        # the entry only: its module (and Pyomo) is imported when the planner is used, not when a case is checked
        self.solver_entry = registry.get("solvers", self.options.solver, f"{WHERE}.solver")
        self.problem = None

    @property
    def prepare(self):
        return self.solver_entry.factory

    def unavailable_reason(self) -> str | None:
        reason = getattr(self.prepare, "unavailable_reason", lambda: None)()
        return f"{self.options.solver!r} cannot run here: {reason}" if reason else None

    def initial_guesses(self) -> list:
        return default_guesses(self.problem, self.options.starts, self.options.seed)

    # -- setup: the NLP, once -----------------------------------------------------

    def setup(self, problem: DesignProblem) -> None:
        self.check(problem)
        self.problem = problem
        opts = self.options
        timings = dict.fromkeys(("model_build", "surrogate_fit", "nl_write", "casadi_build"), 0.0)
        log.info(f"setting up the NLP: {opts.nfe} elements x {opts.ncp} collocation points, "
                 f"{len(problem.designed)} vehicles; then the PDE at theta^0 and its surrogate ...")
        clock = time.perf_counter()
        model, tau = self.discretize(problem)
        timings["model_build"] += time.perf_counter() - clock
        self.model, self.tau = model, tau

        # degree and rank from the first plan's setting; later plans refit at these
        solution = problem.solve(problem.theta)  # (the PDE's time is the problem's, not the surrogate's)
        clock = time.perf_counter()
        times = problem.window.t0 + problem.window.duration * tau
        degrees = {"degrees": (opts.degree,)} if opts.degree else {}
        if opts.degree and opts.rank:
            field = ChebyshevField.fit(solution, times, opts.degree, problem.model.domain)
            if opts.rank < opts.degree + 1:
                field = field.compressed(opts.rank)
            err = field.error(solution)
        else:
            field, err = ChebyshevField.fit_to_tolerance(solution, times, problem.model.domain,
                                                         opts.surrogate_tolerance, **degrees)
        self.degree, self.rank = field.degree, min(field.rank, field.degree + 1)
        timings["surrogate_fit"] += time.perf_counter() - clock
        log.info(f"surrogate: Chebyshev degree {err['degree']}, rank {err['rank']}, max relative error "
                 f"{err['max_rel_error']:.2e} against the high-fidelity sensitivities ({err['check_points']} check "
                 f"points, {times.size} collocation times)")

        clock = time.perf_counter()
        self.declare_parameters(model, field)
        self.constrain(model, problem, field)
        guess = default_guesses(problem, 1)[0]
        self.field = field
        self.set_parameters(model, problem.window, 1.0, np.zeros((len(model.P),) * 2))
        states, controls = resample(guess, times)
        r = cumulative_fim(self.guess_field(states, times)["g"], self.reader_sigmas(), times)
        prior0 = np.zeros((len(model.P),) * 2) if problem.prior_fim is None else problem.prior_fim
        scale = self.reference_scale = fim_scale(smat(r[-1]), prior0)
        criterion_objective(model, problem.criterion, (smat(r[-1]) + prior0) / scale)
        timings["model_build"] += time.perf_counter() - clock

        log.info("building the NLP and its exact derivatives (once for every plan"
                 + (", or reused from the NLP cache" if opts.cache else "") + ") ...")
        parameters = [model.cu, model.cw, model.duration, model.scale, model.prior]
        clock = time.perf_counter()
        self.solver = self.prepare(model, parameters=parameters, options={"max_iter": opts.max_iter, "tol": opts.tol},
                                   tee=False, cache_key=self.structure(problem) if opts.cache else None)
        for key in ("nl_write", "casadi_build", "cache_check"):
            timings[key] = self.solver.timings.get(key, 0.0)
        log.info(f"NLP ready in {time.perf_counter() - clock:.1f} s ({CACHE_WORDS[self.solver.cache]})")
        self.setup_timings = timings
        self.surrogate_error = err
        self._last = None  # (plan, multipliers) of the last solve, for a warm re-plan

    def structure(self, problem: DesignProblem) -> dict:
        """What the NLP's structure and constants depend on beyond its components' sizes (the NLP cache's key):
        the collocation, the surrogate's size, the sigmas, keep-out discs and distances, the criterion and
        vehicle types, and the code that writes them."""
        vehicles = problem.designed
        kinds = [type(problem.criterion), type(vehicles[0].dynamics)]
        return {"planner": type(self).__name__, "nfe": self.options.nfe, "ncp": self.options.ncp,
                "scheme": self.options.scheme, "degree": self.degree, "rank": self.rank,
                "sigmas": [float(v.sigma) for v in vehicles], "keep_out": repr(problem.keep_out),
                "regions": [rows.describe() for rows in self.region_rows],
                "distances": repr(problem.distances), "types": [f"{k.__module__}.{k.__qualname__}" for k in kinds],
                "code": oed.io.cache.source_digest(sys.modules[__name__], oed.core.fim, regions, trajectory, surrogate,
                                                   *(sys.modules[k.__module__] for k in kinds))}

    def check(self, problem: DesignProblem) -> None:
        designed = problem.designed
        if any(v.role == "actuator" for v in designed):
            raise InputError("design.optimize", "the pyomo_dae planner designs sensors for given actuators; to move "
                             "actuators use a planner that carries the source's dependence on them")
        kinds = {type(v.dynamics) for v in designed}
        if len(kinds) > 1 or len({(v.dynamics.state_names, v.dynamics.control_names) for v in designed}) > 1:
            raise InputError("design.vehicle", "the pyomo_dae planner needs one vehicle type for all designed sensors")
        if any(v.region != designed[0].region for v in designed):
            raise InputError("design.region", "the pyomo_dae planner needs one admissible region for all sensors")
        require_nlp_form(problem.criterion, "pyomo_dae")

    def discretize(self, problem: DesignProblem):
        """The variables on the collocation grid of tau in [0, 1]; constraints come in `constrain`."""
        model = trajectory_model(problem, "sensor_trajectories", readers=len(problem.designed))
        return model, collocate(model, self.options.nfe, self.options.ncp, self.options.scheme)

    def declare_parameters(self, model, field: ChebyshevField) -> None:
        """The NLP parameters: surrogate coefficients (power form), T, scale, prior (in units of scale)."""
        import pyomo.environ as pyo  # deferred (all Pyomo imports here): only an NLP needs it

        self.later = declare_coefficients(model, self.tau, self.degree, self.rank)
        model.duration = pyo.Var(initialize=1.0)
        model.scale = pyo.Var(initialize=1.0)
        model.prior = pyo.Var(model.R, initialize=0.0)

    def set_parameters(self, model, window: Window, scale: float, prior: np.ndarray) -> None:
        """The NLP parameters of a plan: the step's surrogate coefficients (power form), T, scale, prior."""
        pin_coefficients(model, self.later, self.field, self.degree, self.rank)
        pin(model.duration, window.duration)
        pin_scale_and_prior(model, scale, prior)

    def constrain(self, model, problem: DesignProblem, field: ChebyshevField) -> None:
        """Bounds, dynamics (eq. 11), FIM states (eq. 35), region and distances (eqs. 13-16)."""
        import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

        vehicles = problem.designed
        region = vehicles[0].region  # one region for all (`check`)
        pos = vehicles[0].dynamics.position_indices
        bound_vehicles(model, vehicles)
        self.region_bounds = (np.array(region.lower), np.array(region.upper))

        field_rows(model, field, self.tau, self.degree, self.rank, pos)
        model.dynamics = dynamics_constraint(model, vehicles, model.duration)
        model.fim_states = fim_constraint(model, [v.sigma for v in vehicles], model.duration)
        if problem.keep_out:  # eq. 14 with b(x) = r^2 - |x - c|^2
            discs = range(len(problem.keep_out))
            model.keep_out = pyo.Constraint(model.J, discs, model.t, rule=lambda mdl, j, d, t: sum(
                (mdl.s[j, k, t] - problem.keep_out[d][0][i]) ** 2 for i, k in enumerate(pos))
                >= problem.keep_out[d][1] ** 2)
        self.region_rows = region_constraint(model, vehicles, self.tau, problem.window.duration,
                                             self.options.region_margin)
        r_min = problem.distances.sensors
        if r_min > 0 and len(vehicles) > 1:  # eq. 16
            n = len(vehicles)
            pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
            model.distance = pyo.Constraint(pairs, model.t, rule=lambda mdl, i, j, t: sum(
                (mdl.s[i, k, t] - mdl.s[j, k, t]) ** 2 for k in pos) >= r_min**2)

    # -- make_step: one plan -----------------------------------------------------------

    def make_step(self, theta, window: Window, start_state=None, prior_fim=None, warm=None) -> Plan:
        """One plan, the same steps for every Pyomo.dae planner: the step's data (`prepare_step`), a guess from
        `warm` and its FIM, the NLP's parameters and start, Ipopt, the plan re-checked at high fidelity
        (`read_plan`), and what the planner does with it (`finish_step`)."""
        problem = self.problem
        if problem is None:
            raise SolverError("the planner is not set up: call setup(problem) first")
        theta = np.asarray(problem.theta if theta is None else theta, dtype=float)
        timings = self.prepare_step(theta, window)
        model = self.model
        m = len(model.P)
        prior = np.zeros((m, m)) if prior_fim is None else np.asarray(prior_fim, dtype=float)
        times = window.t0 + window.duration * self.tau

        clock = time.perf_counter()
        fixed = start_state is not None
        warm, states, controls = guess_states(problem, window, start_state, warm, times)
        guess = self.guess_field(states, times)
        r = cumulative_fim(guess["g"], self.reader_sigmas(), times)
        # r in units of the guess's mean eigenvalue, never far below the first plan's (a start that sees nothing)
        scale = max(fim_scale(smat(r[-1]), prior), 1e-3 * self.reference_scale)
        self.set_parameters(model, window, scale, prior)
        self.pin_starts(model, problem, window, states, fixed)
        self.apply_guess(model, states, controls, guess, r / scale)
        problem.criterion.nlp_initialize(model.criterion, (smat(r[-1]) + prior) / scale + 1e-8 * np.eye(m))
        timings["model_build"] = time.perf_counter() - clock

        result = self.solve_from(warm)
        timings["ipopt"] = result.timings.get("ipopt", 0.0)
        timings["parameter_update"] = result.timings.get("parameter_update", 0.0)

        clock = time.perf_counter()
        plan = self.read_plan(model, window, times, theta, scale, prior, result)
        timings["hifi_check"] = time.perf_counter() - clock
        plan = dataclasses.replace(plan, timings={**plan.timings, **timings})  # a Plan is frozen: a new one
        self._last = (plan, result.warm)
        return self.finish_step(plan, theta, window, start_state, prior_fim, warm)

    def prepare_step(self, theta, window: Window) -> dict:
        """The data of a plan at `theta` over `window` (here: the PDE solution, or a cached one, and the surrogate
        refitted at the set-up's degree and rank); returns its timings."""
        problem = self.problem
        clock = time.perf_counter()
        solves = problem.stats["pde_solves"]
        solution = problem.solve(theta)
        timings = {"pde": time.perf_counter() - clock if problem.stats["pde_solves"] > solves else 0.0}
        clock = time.perf_counter()
        field = ChebyshevField.fit(solution, window.t0 + window.duration * self.tau, self.degree,
                                   problem.model.domain)
        self.field = field.compressed(self.rank) if self.rank < self.degree + 1 else field
        timings["surrogate_fit"] = time.perf_counter() - clock
        return timings

    def finish_step(self, plan: Plan, theta, window: Window, start_state, prior_fim, warm) -> Plan:
        """The plan `make_step` returns (a planner may polish it)."""
        return plan

    def reader_sigmas(self) -> list[float]:
        """The noise sigma of each sensor the NLP reads g at (model.N), in order."""
        return [v.sigma for v in self.problem.designed]

    def guess_field(self, states, times) -> dict:
        """What the NLP's field variables start from along `states`; "g": the readings (N, K, m)."""
        vehicles = self.problem.designed
        pos = list(vehicles[0].dynamics.position_indices)
        g = np.array([self.field.evaluate(states[j][:, pos], np.arange(times.size)) for j in range(len(vehicles))])
        if times[0] == 0.0:
            g[:, 0] = 0.0
        return {"g": g}

    def solve_from(self, warm):
        """Ipopt on the built NLP; with the last plan's multipliers when `warm` is that plan."""
        multipliers = self._last[1] if self._last is not None and warm is self._last[0] else None
        return self.solver.solve(warm=multipliers) if multipliers is not None else self.solver.solve()

    def warm_state(self) -> dict[str, np.ndarray] | None:
        """Ipopt's multipliers after the last plan (lam_x, lam_g), for a checkpoint."""
        if self._last is None or self._last[1] is None:
            return None
        return {"lam_x": np.asarray(self._last[1].lam_x), "lam_g": np.asarray(self._last[1].lam_g)}

    def restore_warm_state(self, plan: Plan, state: dict[str, np.ndarray] | None) -> None:
        from oed_pyomo.nlsolve import WarmStart  # deferred: nlsolve needs Pyomo and CasADi at import

        warm = None if state is None else WarmStart(np.asarray(state["lam_x"], dtype=float),
                                                     np.asarray(state["lam_g"], dtype=float))
        self._last = (plan, warm)

    def pin_starts(self, model, problem, window, states, fixed: bool) -> None:
        """Starts are decision variables: pinned by their bounds where fixed (eqs. 17-18), free in the region
        (each vehicle's own)."""
        vehicles = problem.designed
        pos = list(vehicles[0].dynamics.position_indices)
        for j, v in enumerate(vehicles):
            lo, hi = np.array(v.region.lower), np.array(v.region.upper)
            for k in model.S:
                var = model.s[j, k, 0.0]
                if var.fixed:  # initial conditions of non-position states
                    continue
                pinned = fixed or v.fixed_start or window.t0 > problem.window.t0 or k not in pos
                if pinned:
                    value = float(states[j][0, k])
                    var.setlb(value)
                    var.setub(value)
                    var.set_value(value, skip_validation=True)
                else:
                    i = pos.index(k)
                    var.setlb(float(lo[i]))
                    var.setub(float(hi[i]))
            if hasattr(model, "region_start_margin") and j in model.region_start_margin:
                free = not (fixed or v.fixed_start or window.t0 > problem.window.t0)
                pin(model.region_start_margin[j], self.region_rows[j].margin if free else -REGION_ROW_OFF)

    # -- guesses -----------------------------------------------------------------

    def apply_guess(self, model, states, controls, guess: dict, r_scaled) -> None:
        """The NLP's start: the vehicles' states and controls, the readings g and the FIM states r."""
        apply_trajectory_guess(model, self.tau, states, controls, guess["g"], r_scaled)

    # -- the plan --------------------------------------------------------------------

    def read_plan(self, model, window, times, theta, scale, prior, result) -> Plan:
        import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

        problem = self.problem
        vehicles = problem.designed
        vehicle = vehicles[0].dynamics
        states = [np.array([[pyo.value(model.s[j, q, t]) for q in model.S] for t in self.tau]) for j in model.J]
        controls = [np.array([[pyo.value(model.u[j, q, t]) for q in model.U] for t in self.tau]) for j in model.J]
        r_final = np.array([pyo.value(model.r[q, 1.0]) for q in model.R])
        fim_model = scale * smat(r_final) + prior
        # Ipopt may overstep a bound by its bound_relax_factor (1e-8); keep the re-check inside the region
        lo, hi = self.region_bounds
        positions = np.array([s[:, list(vehicle.position_indices)] for s in states])
        if np.any(positions < lo - 1e-6) or np.any(positions > hi + 1e-6):
            raise SolverError(f"the solver returned positions outside the region by more than 1e-6 ({result.status})")
        positions = np.clip(positions, lo, hi)
        along, region_report, status, optimal = checked_in_regions(vehicles, times, positions, result)
        check = problem.recheck(along, theta, window, prior)
        info = {"region": region_report,
                "nlp_size": {"variables": result.n_variables, "constraints": result.n_constraints},
                "surrogate": {**self.surrogate_error, "degree": self.degree, "rank": self.rank},
                "collocation": {"scheme": self.options.scheme, "nfe": self.options.nfe, "ncp": self.options.ncp,
                                "points": int(times.size)},
                "solver": self.options.solver}
        return Plan(window=window, times=times, names=problem.names, roles=tuple(v.role for v in vehicles),
                    states=tuple(states), controls=tuple(controls), positions=positions, theta=theta,
                    criterion=problem.criterion.name, status=status, optimal=optimal,
                    iterations=result.iterations, fim_model=fim_model, fim_hifi=check.fim,
                    criteria_model=problem.criteria_values(fim_model), criteria_hifi=check.criteria,
                    timings={}, info=info, details=plan_details(info))



#: the entries of a plan's info that `plan_details` tells
TOLD = frozenset({"surrogate", "collocation", "nlp_size", "solver"})


def plan_details(info: dict) -> PlanDetails:
    """The lines of a plan's `PlanDetails` from the entries these planners write into its info: the surrogate of
    g, the collocation, the NLP's size and solver (those present, in that order)."""
    lines = []
    if "surrogate" in info:
        sur = info["surrogate"]
        lines.append(f"surrogate of g: Chebyshev degree {sur['degree']}, rank {sur['rank']}, max relative error "
                     f"{sur['max_rel_error']:.2e} against the PDE solution ({sur['check_points']} check points)")
    if "collocation" in info:
        col = info["collocation"]
        lines.append(f"collocation: {col['scheme']}, {col['nfe']} elements x {col['ncp']} points")
    if "nlp_size" in info:
        lines.append(f"NLP: {info['nlp_size']['variables']} variables, {info['nlp_size']['constraints']} constraints "
                     f"({info.get('solver', '?')})")
    return PlanDetails(tuple(lines), TOLD & set(info))
