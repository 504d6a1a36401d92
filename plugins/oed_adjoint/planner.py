"""The reduced-space planner: path knots as variables, Psi and its exact gradient from the full PDE.

Every designed vehicle (sensor or actuator) is a piecewise-linear path through
K + 1 knots on the window (`feasible.FeasibleSet`: speed rows, region bounds,
fixed starts, minimum distances and keep-out discs, all exact for the
continuous path). The objective is the criterion of the high-fidelity FIM,

    Psi(z) = Psi( M(sensors(z), PDE solution driven by actuators(z)) + prior ),

one PDE solve per new actuator position (`DesignProblem.solve`, cached), and
its gradient is `oed.core.gradients.criterion_gradient`: the spatial derivatives of
the solution for the sensors' knots and the discrete adjoint (about 0.7 of a
forward solve) for the actuators' knots, the exact derivative of the computed
Psi. The NLP is solved by SLSQP (scipy; quasi-Newton on the Lagrangian, the
constraints' Jacobians exact) or by Ipopt (CasADi; the objective as a
`casadi.Callback`, limited-memory Hessian).

So the planner's own model *is* the high-fidelity model: `criteria_model` and
`criteria_hifi` agree, and every plan reports its projected-gradient norm
(`FeasibleSet.projected_gradient_norm`) at that fidelity, with the constraints
checked densely in time. Started from another planner's plan (`warm`), it
polishes that plan; from `initial_guesses()` it is a multi-start of its own.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import minimize

from oed.core.validate import choice, format_bytes, integer, memory_limit
from oed.core.fim import fisher_information, quadrature_nodes
from oed.core.geometry import Path, Window
from oed.core.gradients import criterion_gradient
from oed.core.problem import DesignProblem, Trajectories, criteria_values
from oed.core.robust import epigraph_minimize, needs_epigraph
from oed.design.planner import Guess, Plan, Planner, default_guesses, with_stacked_actuators
from oed.design.search import knots_memory
from oed.errors import InputError, SolverError
from oed_adjoint.feasible import FEASIBILITY_TOLERANCE, FeasibleSet, check_vehicles
from oed_adjoint.ipopt import solve_with_ipopt
from oed_adjoint.robust import RobustObjective

log = logging.getLogger("oed")

WHERE = "design.planner"
SOLVERS = ("slsqp", "ipopt")


@dataclass
class ReducedSpaceOptions:
    segments: int = 20  # K: intervals of constant control per vehicle on the window
    subdivisions: int = 4  # separation rows on each interval subdivided this many times
    solver: str = "slsqp"  # "slsqp" (scipy) or "ipopt" (CasADi, limited-memory Hessian)
    max_iter: int = 200
    tol: float = 1e-8  # SLSQP: change of Psi; Ipopt: its tol
    starts: int = 4  # multi-start when used on its own: as the pyomo_dae planner's starts
    seed: int = 0
    active_tolerance: float = 1e-6  # slack below which a constraint counts as active (projected gradient)

    def __post_init__(self):
        for name, low in (("segments", 1), ("subdivisions", 1), ("max_iter", 1), ("starts", 1)):
            integer(getattr(self, name), f"{WHERE}.{name}", low=low)
        integer(self.seed, f"{WHERE}.seed", low=0)
        choice(self.solver, f"{WHERE}.solver", SOLVERS)
        for name in ("tol", "active_tolerance"):
            if not 0 < getattr(self, name) < 1:
                raise InputError(f"{WHERE}.{name}", f"must lie in (0, 1), got {getattr(self, name)}")


class Objective:
    """Psi(z) and its exact gradient, one PDE solve per distinct actuator position, values cached."""

    def __init__(self, problem: DesignProblem, feasible: FeasibleSet, theta, window: Window, prior):
        self.problem, self.feasible = problem, feasible
        self.theta, self.window, self.prior = np.asarray(theta, dtype=float), window, prior
        self.counts = {"values": 0, "gradients": 0, "pde_solves": 0}
        self.seconds = {"pde": 0.0, "adjoint": 0.0, "fim": 0.0}
        designed = {v.name: j for j, v in enumerate(problem.designed)}
        sensors = [v for v in problem.vehicles if v.role == "sensor"]
        actuators = [v for v in problem.vehicles if v.role == "actuator"]
        # where each designed vehicle's gradient comes from: ("sensor" | "actuator", index in the fleet lists)
        self.source = [None] * len(designed)
        for i, v in enumerate(sensors):
            if v.designed:
                self.source[designed[v.name]] = ("sensor", i)
        for i, v in enumerate(actuators):
            if v.designed:
                self.source[designed[v.name]] = ("actuator", i)
        # sensors whose region is not a box: SLSQP's trial points may leave it, where the model has no field
        self.walled_sensors = {j: self.source[j][1] for j in feasible.walls if self.source[j][0] == "sensor"}
        self._key = None
        self._state = None

    def _fleet(self, z):
        trajectories = Trajectories(self.feasible.times, self.feasible.positions(z))
        return self.problem.fleet_along(trajectories)

    def _evaluate(self, z):
        key = np.asarray(z, dtype=float).tobytes()
        if key == self._key:
            return self._state
        sensors, actuators = self._fleet(z)
        solves = self.problem.stats["pde_solves"]
        clock = time.perf_counter()
        solution = self.problem.solve(self.theta, actuators)
        self.seconds["pde"] += time.perf_counter() - clock
        self.counts["pde_solves"] += self.problem.stats["pde_solves"] - solves
        retracted = self._retract(sensors, solution)
        clock = time.perf_counter()
        fim = fisher_information(solution, sensors, self.window)
        if self.prior is not None:
            fim = fim + self.prior
        self.seconds["fim"] += time.perf_counter() - clock
        criterion = self.problem.criterion
        value = criteria_values(fim, {criterion.name: criterion})[criterion.name]  # None: singular or not finite
        value = math.inf if value is None else value
        self._key, self._state = key, {"solution": solution, "sensors": sensors, "value": value, "gradient": None,
                                       "retracted": retracted}
        self.counts["values"] += 1
        return self._state

    def _retract(self, sensors, solution) -> dict:
        """A sensor whose path leaves its region (an infeasible trial point of the solver) is read at the FIM's
        time nodes moved to the nearest points inside, so Psi stays defined and continuous there; returns the
        interpolation weights W (nodes, K+1) of each such sensor, whose path gradient is pulled back as W^T g
        (the projection's own derivative left out: exact wherever the path is inside, as at every feasible z)."""
        retracted = {}
        for j, i in self.walled_sensors.items():
            region = self.problem.designed[j].region
            nodes = quadrature_nodes(solution, self.window)
            at = sensors[i].path.position(nodes)
            if np.all(region.contains(at, 0.0)):
                continue
            sensors[i] = sensors[i].moved(Path(nodes, region.nearest_inside(at, margin=1e-9)))
            retracted[j] = Path(self.feasible.times, np.zeros((self.feasible.n_knots, 1))).interpolation_weights(nodes)
        return retracted

    def value(self, z) -> float:
        return self._evaluate(z)["value"]

    def gradient(self, z) -> np.ndarray:
        state = self._evaluate(z)
        if state["gradient"] is None:
            clock = time.perf_counter()
            if not math.isfinite(state["value"]):
                raise SolverError("Psi is not finite at this design (singular FIM): no gradient")
            result = criterion_gradient(state["solution"], state["sensors"], self.problem.criterion, self.prior,
                                        self.window)
            out = np.zeros((self.feasible.n_vehicles, self.feasible.n_knots, self.feasible.dim))
            for j, (role, i) in enumerate(self.source):
                g = (result.sensors if role == "sensor" else result.actuators)[i]
                out[j] = state["retracted"][j].T @ g if j in state["retracted"] else g
            state["gradient"] = out.ravel()
            self.seconds["adjoint"] += time.perf_counter() - clock
            self.counts["gradients"] += 1
        return state["gradient"]


class ReducedSpacePlanner(Planner):
    """Knots of every designed vehicle, exact Psi and gradient from the PDE and its adjoint, SLSQP or Ipopt."""

    keeps_paths_in_nonconvex_regions = True  # signed-distance rows on the knots and along every segment (feasible.py)
    plans_robust = True  # [design.robust]: the aggregate over per-sample objectives (robust.py)
    Options = ReducedSpaceOptions

    def __init__(self, registry=None, **options):
        self.options = ReducedSpaceOptions(**options)  # names and types checked by Registry.create, ranges by it
        self.registry = registry
        self.problem = None
        self.setup_timings = {}

    def unavailable_reason(self) -> str | None:
        if self.options.solver == "ipopt":
            try:  # deferred: only solver 'ipopt' needs CasADi
                import casadi  # noqa: F401
            except ImportError:
                return "solver 'ipopt' needs the Python package casadi (pip install casadi)"
        return None

    def _check_segments(self, problem: DesignProblem) -> None:
        """Refuse, naming design.planner.segments, a control grid whose dense speed rows (R = N K d rows of
        V = N (K+1) d knots, `FeasibleSet`) and, with SLSQP, its workspace exceed the memory limit
        (`oed.design.search.knots_memory`, the same rows), before any is built."""
        n, d, k = len(problem.designed), problem.model.domain.dim, self.options.segments
        need = knots_memory(n, d, k) if self.options.solver == "slsqp" else 16 * (n * k * d) * (n * (k + 1) * d)
        limit, source = memory_limit()
        if need > limit:
            raise InputError(f"{WHERE}.segments", f"{k} segments of {n} vehicle(s) need about {format_bytes(need)} of "
                             f"dense constraint rows ({self.options.solver}), more than the memory limit of "
                             f"{format_bytes(limit)} ({source}); use fewer segments")

    def setup(self, problem: DesignProblem) -> None:
        if not problem.designed:
            raise InputError("design.optimize", "nothing to design: no vehicle of the fleet is designed")
        check_vehicles(problem, "reduced_space")
        self._check_segments(problem)
        walled = [v for v in problem.designed if not v.region.is_convex_box()]
        if walled and self.options.solver != "slsqp":
            raise InputError(f"{WHERE}.solver", f"the region of {walled[0].name} is not a box; solver "
                             f"{self.options.solver!r} keeps paths in a box only: use solver = \"slsqp\", whose "
                             "signed-distance rows keep them inside any polygon region")
        robust = problem.robust
        if robust is not None and needs_epigraph(robust.aggregate, 1) and self.options.solver != "slsqp":
            raise InputError(f"{WHERE}.solver", f"the robust aggregate {robust.aggregate.describe()} is not smooth and "
                             "is planned in its exact epigraph form, which only solver = \"slsqp\" takes here")
        if problem.moves_the_source and not problem.model.offers_pullback:
            raise InputError("design.optimize", f"model '{problem.model.name}' does not offer the capability "
                             "'offers_pullback' (Solution.pullback to its actuators' paths), which the reduced_space "
                             "planner needs to move them")
        self.problem = problem

    def sibling(self) -> "ReducedSpacePlanner":
        return ReducedSpacePlanner(self.registry, **asdict(self.options))

    def initial_guesses(self) -> list:
        """`starts` default guesses, the last with the actuators stacked (`oed.design.planner.with_stacked_actuators`)."""
        return with_stacked_actuators(self.problem, default_guesses(self.problem, self.options.starts,
                                                                    self.options.seed))

    # -- one plan ----------------------------------------------------------------

    def feasible_set(self, window: Window, fixed: np.ndarray, starts: np.ndarray) -> FeasibleSet:
        return FeasibleSet(self.problem, window, self.options.segments, self.options.subdivisions, fixed, starts)

    def initial_point(self, feasible: FeasibleSet, warm, window: Window, start_state) -> np.ndarray:
        """Knots from a `Guess` or a `Plan` (resampled at the knot times), into the box."""
        if warm is None:
            warm = default_guesses(self.problem, 1, window=window, starts=start_state)[0]
        if isinstance(warm, Plan):
            positions = np.array([Path(warm.times, warm.positions[j]).position(feasible.times)
                                  for j in range(len(warm.names))])
        elif isinstance(warm, Guess):
            positions = []
            for j, v in enumerate(self.problem.designed):
                pos = list(v.dynamics.position_indices)
                positions.append(Path(warm.times, warm.states[j][:, pos]).position(feasible.times))
            positions = np.array(positions)
        else:
            raise InputError("warm", f"must be a Guess or a Plan, got {type(warm).__name__}")
        z = feasible.project_into_box(feasible.flatten(positions))
        return feasible.admissible(z) if feasible.walls else z

    def make_step(self, theta, window: Window, start_state=None, prior_fim=None, warm=None) -> Plan:
        problem, opts = self.problem, self.options
        if problem is None:
            raise SolverError("the planner is not set up: call setup(problem) first")
        clock = time.perf_counter()
        theta = np.asarray(problem.theta if theta is None else theta, dtype=float)
        prior = problem.prior_fim if prior_fim is None else np.asarray(prior_fim, dtype=float)
        vehicles = problem.designed
        d = problem.model.domain.dim
        later = window.t0 > problem.window.t0
        if start_state is not None:
            starts = np.array([np.asarray(s, dtype=float)[list(v.dynamics.position_indices)]
                               for s, v in zip(start_state, vehicles)])
            fixed = np.ones(len(vehicles), dtype=bool)
        else:
            starts = np.array([v.start(window.t0) for v in vehicles]).reshape(len(vehicles), d)
            fixed = np.array([v.fixed_start or later for v in vehicles])
        feasible = self.feasible_set(window, fixed, starts)
        z0 = self.initial_point(feasible, warm, window, start_state)
        if fixed.any():  # a warm plan of another planner may start a hair away from a pinned start
            z0 = np.where(feasible.free(), z0, feasible.lower)
        if problem.robust is not None:  # the aggregate over the planning samples; theta is theirs
            objective = RobustObjective(problem, feasible, window, prior, Objective)
        else:
            objective = Objective(problem, feasible, theta, window, prior)
        psi0 = objective.value(z0)
        if not math.isfinite(psi0):
            raise SolverError(f"Psi_{problem.criterion.name} is not finite at the starting point (singular FIM)")
        solve = self._slsqp if opts.solver == "slsqp" else self._ipopt
        z, status, optimal, iterations = solve(objective, feasible, z0)
        solver_seconds = time.perf_counter() - clock
        value = objective.value(z)
        grad = objective.gradient(z)
        kkt = feasible.projected_gradient_norm(z, grad, opts.active_tolerance)
        positions = feasible.positions(z)
        dense = feasible.dense_report(positions)
        check = problem.recheck(Trajectories(feasible.times, positions), theta, window, prior)
        dt = np.diff(feasible.times)
        controls = []
        for j in range(len(vehicles)):
            u = np.diff(positions[j], axis=0) / dt[:, None]
            controls.append(np.vstack([u[:1], u]))  # row k: the control on (t_{k-1}, t_k]; row 0 repeats row 1
        info = {
            "projected_gradient_norm": kkt["projected_gradient_norm"],
            "reduced_space": {"solver": opts.solver, "segments": opts.segments, "variables": int(feasible.size),
                              "free_variables": kkt["free_variables"],
                              "psi_start": psi0, "psi": value,
                              "gradient_norm": kkt["gradient_norm"], "relative_gradient": kkt["relative"],
                              "active_constraints": kkt["active"], **objective.counts,
                              "separation_rows": int(feasible.separation_values(z).size),
                              "region_rows": int(feasible.wall_values(z).size)},
            "constraints": {"feasible": dense["feasible"], "checked_at": dense["samples"],
                            "region_excess": dense["region_excess"], "speed_excess": dense["speed_excess"],
                            "segments_inside": dense["segments_inside"],
                            **{f"min_distance {k}": round(v["min_distance"], 6) for k, v in dense["separations"].items()}},
        }
        if not dense["feasible"]:
            optimal = False
            status = f"{status} (constraints violated at high fidelity)"
        timings = {"pde": objective.seconds["pde"], "adjoint": objective.seconds["adjoint"],
                   "solver": solver_seconds - objective.seconds["pde"] - objective.seconds["adjoint"],
                   "hifi_check": check.seconds}
        return Plan(window=window, times=feasible.times, names=problem.names, roles=tuple(v.role for v in vehicles),
                    states=tuple(positions), controls=tuple(controls), positions=positions, theta=theta,
                    criterion=problem.criterion.name, status=status, optimal=optimal, iterations=iterations,
                    fim_model=check.fim, fim_hifi=check.fim, criteria_model=check.criteria,
                    criteria_hifi=check.criteria, timings=timings, info=info)

    # -- the NLP solvers ------------------------------------------------------------

    def _slsqp(self, objective: Objective, feasible: FeasibleSet, z0: np.ndarray):
        """SLSQP on the knots. Where it stops outside its own rows (its linearized constraints can turn
        incompatible near a degenerate vertex, which depends on the rounding of the QP, so on the CPU's BLAS
        kernels), feasibility is restored: the nearest point that satisfies every row, from which SLSQP goes on
        with the iterations left. A plan that still breaks a row is reported so (`make_step`)."""
        opts = self.options
        robust = objective if getattr(objective, "epigraph", False) else None
        result = self._slsqp_run(objective.value, objective.gradient, feasible, z0, opts.max_iter, robust)
        z, iterations = self._clean(feasible, result.x), int(result.nit)
        status = "Solve_Succeeded" if result.success else f"SLSQP: {result.message}"
        if feasible.violation(z) > FEASIBILITY_TOLERANCE:
            outside = feasible.violation(z)
            nearest = self._slsqp_run(lambda y: 0.5 * float((y - z) @ (y - z)), lambda y: y - z, feasible, z,
                                      opts.max_iter)
            restored = self._clean(feasible, nearest.x)
            if feasible.violation(restored) <= FEASIBILITY_TOLERANCE:
                left = max(opts.max_iter - iterations, 1)
                again = self._slsqp_run(objective.value, objective.gradient, feasible, restored, left, robust)
                polished = self._clean(feasible, again.x)
                iterations += int(again.nit)
                if feasible.violation(polished) <= FEASIBILITY_TOLERANCE:
                    z, result = polished, again
                    status = "Solve_Succeeded" if again.success else f"SLSQP: {again.message}"
                else:
                    z, status = restored, f"SLSQP: {again.message}"
                log.info("  SLSQP stopped %.3g outside its constraints (%s); restored feasibility and went on: %s",
                         outside, result.message, status)
                status += f" (after restoring feasibility: {outside:.3g} outside)"
        return z, status, bool(result.success) and status.startswith("Solve_Succeeded"), iterations

    @staticmethod
    def _clean(feasible: FeasibleSet, z: np.ndarray) -> np.ndarray:
        z = np.clip(z, feasible.lower, feasible.upper)
        free = feasible.free()
        z[~free] = feasible.lower[~free]
        return z

    def _slsqp_run(self, value, gradient, feasible: FeasibleSet, z0: np.ndarray, max_iter: int, robust=None):
        """SLSQP on `value` within the feasible set, or with `robust` (a `RobustObjective` whose aggregate is not
        smooth) on the aggregate's exact epigraph form over its per-sample values (`epigraph_minimize`)."""
        a, low, high = feasible.speed_rows, feasible.speed_low, feasible.speed_high
        constraints = []
        if a.size:
            constraints.append({"type": "ineq", "fun": lambda z: np.concatenate([a @ z - low, high - a @ z]),
                                "jac": lambda z: np.vstack([a, -a])})
        if feasible.separations:
            constraints.append({"type": "ineq", "fun": feasible.separation_values,
                                "jac": feasible.separation_jacobian})
        if feasible.walls:
            constraints.append({"type": "ineq", "fun": feasible.wall_values, "jac": feasible.wall_jacobian})
        bounds = list(zip(feasible.lower, feasible.upper))
        options = {"maxiter": max_iter, "ftol": self.options.tol}
        if robust is not None:
            return epigraph_minimize(robust.per_sample, z0, robust.weights, robust.aggregate, robust.reference, bounds,
                                     constraints, options)
        # SLSQP wants values and gradients at the same points it tries; both come from one cached solve
        return minimize(value, z0, jac=gradient, method="SLSQP", bounds=bounds, constraints=constraints,
                        options=options)

    def _ipopt(self, objective: Objective, feasible: FeasibleSet, z0: np.ndarray):
        return solve_with_ipopt(objective, feasible, z0, self.options)
