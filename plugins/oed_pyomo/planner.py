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

import logging
import math
import dataclasses
import sys
import time
from dataclasses import dataclass

import numpy as np

import oed.core.fim
import oed.io.cache
from oed.core.criteria import Criterion
from oed.core.fim import lower_triangle_indices, smat, svec
from oed.core.geometry import Window
from oed.core.problem import DesignProblem, Trajectories
from oed.design.planner import Plan, Planner, default_guesses, resample
from oed.errors import InputError, SolverError
from oed_pyomo import regions
from oed_pyomo.surrogate import ChebyshevField

log = logging.getLogger("oed")

SCHEMES = ("LAGRANGE-RADAU", "LAGRANGE-LEGENDRE")
WHERE = "design.planner"


# Sane sizes, checked before anything is built: the NLP and its setup time grow linearly with the
# collocation points nfe x ncp (about 0.08 s each for Fig. 2a); Radau with ncp points is of order
# 2 ncp - 1, so more than 10 gain nothing in double precision; the surrogate degrees searched go to 40.
SIZE_BOUNDS = {"nfe": (1, 500), "ncp": (1, 10), "starts": (1, 1000), "max_iter": (1, 100_000),
               "degree": (0, 64), "rank": (0, 65)}
MAX_COLLOCATION_POINTS = 1000
CACHE_WORDS = {"off": "cache off", "built": "built; kept in the NLP cache",
               "memory": "reused from this process's NLP cache, checked against the model",
               "disk": "from the NLP file in the user cache, checked against the model",
               "none": "the solver writes the model at every solve"}


@dataclass
class PyomoOptions:
    nfe: int = 20  # finite elements
    ncp: int = 3  # collocation points per element
    scheme: str = "LAGRANGE-RADAU"
    surrogate_tolerance: float = 2e-3  # relative error of the (compressed) Chebyshev fit of g
    degree: int = 0  # fixed surrogate degree (0: the lowest meeting the tolerance)
    rank: int = 0  # fixed surrogate rank (0: the lowest meeting the tolerance at that degree)
    starts: int = 4  # multi-start: the given start (at rest) plus random ones
    seed: int = 0
    solver: str = "casadi-ipopt"
    max_iter: int = 1000
    tol: float = 1e-6  # Ipopt's KKT tolerance; the surrogate's own error is ~1e-3
    cache: bool = True  # reuse an NLP of the same structure built before (in this process or the user cache)
    # distance kept from the outside of a region that is not a box at every collocation point (regions.py);
    # negative: half the longest way a vehicle can go between two collocation points (its speed bound)
    region_margin: float = -1.0

    def __post_init__(self):
        for name, (low, high) in SIZE_BOUNDS.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise InputError(f"{WHERE}.{name}", f"must be an integer in [{low}, {high}], got {value!r}")
        if self.nfe * self.ncp > MAX_COLLOCATION_POINTS:
            raise InputError(f"{WHERE}.nfe", f"nfe x ncp = {self.nfe} x {self.ncp} collocation points, more than "
                             f"{MAX_COLLOCATION_POINTS}: the NLP grows with them (Fig. 2a's with 60 takes 5 s to "
                             f"set up, 180 take 15 s); use fewer elements or points")
        if self.scheme not in SCHEMES:
            raise InputError(f"{WHERE}.scheme", f"must be one of {', '.join(SCHEMES)}, got {self.scheme!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise InputError(f"{WHERE}.seed", f"must be an integer >= 0, got {self.seed!r}")
        if not isinstance(self.cache, bool):
            raise InputError(f"{WHERE}.cache", f"must be true or false, got {self.cache!r}")
        if not 0 < self.tol < 1:
            raise InputError(f"{WHERE}.tol", f"must lie in (0, 1), got {self.tol}")
        if not 0 < self.surrogate_tolerance < 1:
            raise InputError(f"{WHERE}.surrogate_tolerance", f"must lie in (0, 1), got {self.surrogate_tolerance}")
        check_region_margin(self.region_margin)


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
        scale = self.reference_scale = self.fim_scale(smat(r[-1]), prior0)
        self.set_objective(model, problem, (smat(r[-1]) + prior0) / scale)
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
                "code": oed.io.cache.source_digest(sys.modules[__name__], oed.core.fim, regions,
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

        n, rank = self.degree + 1, self.rank
        later = [k for k, t in enumerate(self.tau) if t > 0.0]  # Radau never uses tau = 0, and g(x, 0) = 0
        m = len(model.P)
        model.cu = pyo.Var(later, range(n), range(rank), initialize=0.0)
        model.cw = pyo.Var(later, range(m), range(n), range(rank), initialize=0.0)
        model.duration = pyo.Var(initialize=1.0)
        model.scale = pyo.Var(initialize=1.0)
        model.prior = pyo.Var(model.R, initialize=0.0)
        self.later = later

    def set_parameters(self, model, window: Window, scale: float, prior: np.ndarray) -> None:
        """The NLP parameters of a plan: the step's surrogate coefficients (power form), T, scale, prior."""
        u, w = self.field.power_form()
        for k in self.later:
            for a in range(self.degree + 1):
                for r in range(self.rank):
                    pin(model.cu[k, a, r], u[k, a, r])
                    for i in model.P:
                        pin(model.cw[k, i, a, r], w[k, i, a, r])
        pin(model.duration, window.duration)
        pin_scale_and_prior(model, scale, prior)

    def constrain(self, model, problem: DesignProblem, field: ChebyshevField) -> None:
        """Bounds, dynamics (eq. 11), FIM states (eq. 35), region and distances (eqs. 13-16)."""
        import pyomo.environ as pyo

        vehicles = problem.designed
        region = vehicles[0].region  # one region for all (`check`)
        pos = vehicles[0].dynamics.position_indices
        bound_vehicles(model, vehicles)
        self.region_bounds = (np.array(region.lower), np.array(region.upper))

        t_index = {t: k for k, t in enumerate(self.tau)}
        cache = {}  # each rule builds all components of a (sensor, time) at once

        def coefficients_u(k, r):
            return [model.cu[k, a, r] for a in range(self.degree + 1)]

        def coefficients_w(k, i, r):
            return [model.cw[k, i, a, r] for a in range(self.degree + 1)]

        def modes_rule(mdl, j, t, r):
            k = t_index[t]
            return _horner(coefficients_u(k, r), mdl.field_xi[j, 0, t])

        # Named expressions are written once and shared (the NL writer copies out anything
        # else): the reference coordinates, and the modes u_r(xi_1) used by all m components of g.
        later = [t for t in model.t if t != 0.0]
        model.field_xi = pyo.Expression(model.J, [0, 1], later,
                                        rule=lambda mdl, j, a, t: field.reference(mdl.s[j, pos[a], t], a))
        model.field_modes = pyo.Expression(model.J, later, range(self.rank), rule=modes_rule)

        def field_rule(mdl, j, i, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            k = t_index[t]
            if ("g", j, t) not in cache:
                xi2 = mdl.field_xi[j, 1, t]
                cache["g", j, t] = [sum(mdl.field_modes[j, t, r] * _horner(coefficients_w(k, c, r), xi2)
                                        for r in range(self.rank)) for c in mdl.P]
            return mdl.g[j, i, t] == cache["g", j, t][i]

        model.field = pyo.Constraint(model.J, model.P, model.t, rule=field_rule)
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

    def set_objective(self, model, problem: DesignProblem, fim_guess_scaled: np.ndarray) -> None:
        """Psi of M / scale = Smat(r(1)) + prior / scale (eqs. 36, 39).

        The criterion sees M in units of `scale` (entries of order one whatever
        the sigmas), which changes Psi by a constant or a positive factor (D, A,
        E) or not at all (Turing), never the optimal trajectories.
        """
        import pyomo.environ as pyo

        m = len(model.P)
        rows, cols = lower_triangle_indices(m)
        fim = [[None] * m for _ in range(m)]
        for q in range(len(rows)):
            a, b = int(rows[q]), int(cols[q])
            fim[a][b] = fim[b][a] = model.r[q, 1.0] + model.prior[q]
        model.criterion = pyo.Block()  # auxiliary variables of the criterion's smooth form
        expr = problem.criterion.nlp_objective(fim, model.criterion, fim_guess_scaled + 1e-8 * np.eye(m))
        model.objective = pyo.Objective(expr=expr, sense=pyo.minimize)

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
        warm, states, controls = self.guess_states(problem, window, start_state, warm, times)
        guess = self.guess_field(states, times)
        r = cumulative_fim(guess["g"], self.reader_sigmas(), times)
        # r in units of the guess's mean eigenvalue, never far below the first plan's (a start that sees nothing)
        scale = max(self.fim_scale(smat(r[-1]), prior), 1e-3 * self.reference_scale)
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

    @staticmethod
    def guess_states(problem, window, start_state, warm, times):
        """(warm, states, controls): the guess (the planner's first if None) at `times`, from where the vehicles
        are when `start_state` is given."""
        if warm is None:
            warm = default_guesses(problem, 1, window=window, starts=start_state)[0]
        states, controls = resample(warm, times)
        if start_state is not None:  # the plan starts where the vehicles are
            for j, s0 in enumerate(start_state):
                states[j][0] = np.asarray(s0, dtype=float)
        for j, v in enumerate(problem.designed):  # in a region that is not a box: a start inside, halts at its walls
            if not v.region.is_convex_box():
                pos = list(v.dynamics.position_indices)
                if not v.region.contains(states[j][:1, pos], 0.0)[0]:  # a free start drawn in the bounding box
                    states[j][0, pos] = v.region.nearest_inside(states[j][:1, pos], margin=1e-9)[0]
                states[j][:, pos] = v.region.hold_inside(states[j][:, pos])
        return warm, states, controls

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

    @staticmethod
    def fim_scale(fim_guess: np.ndarray, prior: np.ndarray) -> float:
        m = fim_guess.shape[0]
        return max(float(np.trace(fim_guess + prior)) / m, 1e-12)

    def apply_guess(self, model, states, controls, guess: dict, r_scaled) -> None:
        """The NLP's start: the vehicles' states and controls, the readings g and the FIM states r."""
        apply_trajectory_guess(model, self.tau, states, controls, guess["g"], r_scaled)

    # -- the plan --------------------------------------------------------------------

    def read_plan(self, model, window, times, theta, scale, prior, result) -> Plan:
        import pyomo.environ as pyo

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
                    timings={}, info=info)


def check_region_margin(value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{WHERE}.region_margin", f"must be a length >= 0 (or negative for the automatic margin, "
                         f"half the longest way between two collocation points), got {value!r}")


# the right-hand side of a start's region rows when the start is pinned (the rows then say nothing): below any
# log-sum-exp inside the bounding box, whose half-plane values are at least minus its diameter
REGION_ROW_OFF = 1e6


def region_constraint(model, vehicles, tau: np.ndarray, duration: float, margin_option: float) -> list:
    """The log-sum-exp rows that keep each vehicle whose region is not a box outside every convex piece of its
    complement (regions.py) at every collocation point; a free start is held by the same rows through the pinned
    `region_start_margin[j]` (the margin, or -REGION_ROW_OFF where the start is given). Returns each vehicle's
    `RegionRows` (none for a box: its bounds suffice)."""
    import pyomo.environ as pyo

    rows = []
    for v in vehicles:
        if v.region.is_convex_box():
            rows.append(regions.RegionRows((), 1.0, 0.0))
        else:
            margin = regions.collocation_margin(v, tau, duration, margin_option, WHERE)
            rows.append(regions.RegionRows.of(v.region, margin))
    walled = [j for j, r in enumerate(rows) if r.pieces]
    if not walled:
        return rows
    pos = vehicles[0].dynamics.position_indices
    index = [(j, k) for j in walled for k in range(len(rows[j].pieces))]
    model.region_start_margin = pyo.Var(walled, initialize=0.0)
    for j in walled:
        pin(model.region_start_margin[j], -REGION_ROW_OFF)

    def rule(mdl, j, k, t):
        point = [mdl.s[j, c, t] for c in pos]
        lse = rows[j].expression(k, point)
        if t == 0.0:
            return lse >= mdl.region_start_margin[j] + (rows[j].bound(k) - rows[j].margin)
        return lse >= rows[j].bound(k)

    model.region = pyo.Constraint(index, model.t, rule=rule)
    return rows


def checked_in_regions(vehicles, times, positions, result):
    """(trajectories to re-check, the region report, status, optimal) of a plan's positions: a plan whose path
    leaves a region between (or at) its collocation points is reported in its status and not optimal, and is
    re-checked along the nearest points inside (the model may have no field outside its domain)."""
    report = regions.check_plan(vehicles, times, positions)
    if report["segments_inside"]:
        return Trajectories(times, positions), report, result.status, result.optimal
    dense, inside = regions.retracted(vehicles, times, positions)
    report["rechecked_along"] = "the nearest points inside"
    status = (f"{result.status}; the path of {', '.join(report['vehicles_outside'])} leaves its region by up to "
              f"{-report['min_distance_dense']:.2e} between collocation points (re-checked along the nearest points "
              f"inside)")
    return Trajectories(dense, inside), report, status, False


def require_nlp_form(criterion: Criterion, planner: str) -> None:
    """The Pyomo.dae planners' objective is the criterion's smooth NLP form, which a criterion declares."""
    if not criterion.nlp_form:
        kind = type(criterion)
        raise InputError("design.criterion", f"criterion '{criterion.name}' ({kind.__module__}.{kind.__qualname__}) "
                         f"does not declare a smooth NLP form (nlp_form = True, with nlp_objective and "
                         f"nlp_initialize), which the {planner} planner optimizes; use the reduced_space planner")


def pin(var, value) -> None:
    """Fix an NLP parameter by lb = ub; after the NL import its column moves into CasADi's parameters `p`."""
    value = float(value)
    var.set_value(value, skip_validation=True)
    var.setlb(value)
    var.setub(value)


def pin_scale_and_prior(model, scale: float, prior: np.ndarray) -> None:
    """The parameters every trajectory NLP shares: the FIM's scale and the prior in its units."""
    pin(model.scale, scale)
    for q, value in enumerate(svec(prior / scale)):
        pin(model.prior[q], value)


def cumulative_fim(g: np.ndarray, sigmas, times: np.ndarray) -> np.ndarray:
    """FIM states r (K, m(m+1)/2) of readings g (N, K, m) with noise `sigmas` at `times`: the trapezoid rule
    of eq. 35, r(t0) = 0; what the NLP's r starts from."""
    m = g.shape[2]
    rows, cols = lower_triangle_indices(m)
    rate = sum(g[n][:, rows] * g[n][:, cols] / float(sigma) ** 2 for n, sigma in enumerate(sigmas))
    return np.concatenate([np.zeros((1, len(rows))),
                           np.cumsum((rate[1:] + rate[:-1]) / 2 * np.diff(times)[:, None], axis=0)])


def apply_trajectory_guess(model, tau, states, controls, g, r_scaled) -> None:
    """Start values of the variables every trajectory NLP shares (`trajectory_model`); fixed ones are kept."""
    for j in model.J:
        for k, t in enumerate(tau):
            for q in model.S:
                if not model.s[j, q, t].fixed:
                    model.s[j, q, t].set_value(float(states[j][k, q]), skip_validation=True)
            for q in model.U:
                model.u[j, q, t].set_value(float(controls[j][k, q]), skip_validation=True)
    for k, t in enumerate(tau):
        if t == 0.0:  # g(0) and r(0) are in no constraint (r(0) = 0 is fixed)
            continue
        for n in model.N:
            for i in model.P:
                model.g[n, i, t].set_value(float(g[n, k, i]))
        for q in model.R:
            if not model.r[q, t].fixed:
                model.r[q, t].set_value(float(r_scaled[k, q]))


def trajectory_model(problem: DesignProblem, name: str, readers: int):
    """The variables every trajectory NLP shares, on tau in [0, 1]: the designed vehicles' states s and
    controls u (eq. 11), the sensitivities g read by `readers` sensors, and the FIM states r (eq. 35)."""
    import pyomo.dae as dae
    import pyomo.environ as pyo

    vehicle = problem.designed[0].dynamics
    m = len(problem.parameter_names)
    model = pyo.ConcreteModel(name)
    model.t = dae.ContinuousSet(bounds=(0.0, 1.0))
    model.J = pyo.RangeSet(0, len(problem.designed) - 1)
    model.S = pyo.RangeSet(0, len(vehicle.state_names) - 1)
    model.U = pyo.RangeSet(0, len(vehicle.control_names) - 1)
    model.P = pyo.RangeSet(0, m - 1)
    model.R = pyo.RangeSet(0, m * (m + 1) // 2 - 1)
    model.N = pyo.RangeSet(0, readers - 1)
    model.s = pyo.Var(model.J, model.S, model.t)
    model.u = pyo.Var(model.J, model.U, model.t)
    model.g = pyo.Var(model.N, model.P, model.t, initialize=0.0)
    model.r = pyo.Var(model.R, model.t, initialize=0.0)
    model.ds = dae.DerivativeVar(model.s, wrt=model.t)
    model.dr = dae.DerivativeVar(model.r, wrt=model.t)
    return model


def collocate(model, nfe: int, ncp: int, scheme: str) -> np.ndarray:
    """pyomo.dae collocation of `model` (controls piecewise constant: one value per element); the tau grid."""
    import pyomo.environ as pyo

    discretizer = pyo.TransformationFactory("dae.collocation")
    discretizer.apply_to(model, nfe=nfe, ncp=ncp, scheme=scheme)
    discretizer.reduce_collocation_points(model, var=model.u, ncp=1, contset=model.t)
    return np.array(sorted(model.t))


def bound_vehicles(model, vehicles) -> None:
    """Each vehicle's state bounds (its region on its position), control bounds and initial conditions,
    and r(0) = 0."""
    for j, v in enumerate(vehicles):
        pos = v.dynamics.position_indices
        lo, hi = np.array(v.region.lower), np.array(v.region.upper)
        sb, cb = v.dynamics.state_bounds, v.dynamics.control_bounds
        for t in model.t:
            for k in model.S:
                low, up = sb.lower[k], sb.upper[k]
                if k in pos:
                    low, up = max(low, lo[pos.index(k)]), min(up, hi[pos.index(k)])
                model.s[j, k, t].setlb(None if math.isinf(low) else low)
                model.s[j, k, t].setub(None if math.isinf(up) else up)
            for k in model.U:
                model.u[j, k, t].setlb(cb.lower[k])
                model.u[j, k, t].setub(cb.upper[k])
        for k, value in v.dynamics.initial_conditions.items():
            model.s[j, k, 0.0].fix(value)
    for q in model.R:
        model.r[q, 0.0].fix(0.0)


def dynamics_constraint(model, vehicles, duration):
    """ds_j/dtau = T f(s_j, u_j) (eq. 11 on tau = t / T); `duration` T a number or an NLP parameter."""
    import pyomo.environ as pyo

    def rule(mdl, j, k, t):
        if t == 0.0:
            return pyo.Constraint.Skip
        rhs = vehicles[j].dynamics.rhs([mdl.s[j, q, t] for q in mdl.S], [mdl.u[j, q, t] for q in mdl.U], pyo)
        return mdl.ds[j, k, t] == duration * rhs[k]

    return pyo.Constraint(model.J, model.S, model.t, rule=rule)


def fim_constraint(model, sigmas, duration):
    """eq. 35 in units of `scale`: scale dr/dtau = T svec(sum_n g_n g_n^T / sigma_n^2) over the readers n."""
    import pyomo.environ as pyo

    rows, cols = lower_triangle_indices(len(model.P))
    weights = [1.0 / float(sigma) ** 2 for sigma in sigmas]

    def rule(mdl, q, t):
        if t == 0.0:
            return pyo.Constraint.Skip
        a, b = int(rows[q]), int(cols[q])
        return mdl.scale * mdl.dr[q, t] == duration * sum(weights[n] * mdl.g[n, a, t] * mdl.g[n, b, t]
                                                          for n in mdl.N)

    return pyo.Constraint(model.R, model.t, rule=rule)


def _horner(coefficients, z):
    expr = coefficients[-1]
    for c in coefficients[-2::-1]:
        expr = expr * z + c
    return expr
