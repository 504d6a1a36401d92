"""The stationary-sensor baseline: approximate design on a candidate grid, then rounding.

For every candidate point x_k of a grid over the admissible region, M_k is the
FIM (eq. 8, sigma = 1) of one stationary sensor there. A design of N
stationary sensors with precisions p_j = 1/sigma_j^2 at points k(j) has the FIM

    M = sum_j p_j M_{k(j)} + M_prior.

Its convex relaxation (Kiefer's approximate design) replaces the assignment by
weights u_k >= 0 with sum_k u_k = 1 and

    M(u) = P sum_k u_k M_k + M_prior,      P = sum_j p_j,

which contains every assignment of the N sensors (u_k = the share of the total
precision at point k), so its optimum bounds the best stationary design: the
criterion of the relaxed optimum is <= that of any N stationary sensors on the
grid. With equal sigmas, w = N u are "sensor counts" (reported as `weight`).
The criterion enters through its convex form (`oed.core.criteria.ConvexForm`, declared as
`Criterion.convex`): log det (D), -trace M^-1 (A) and lambda_min (E) are concave in u;
a criterion without one (Turing's measure) is refused by name. Several sensors may share a point: the
noise is uncorrelated (section 2.2), so two sensors at one point simply double
its information (cf. Fig. 2b); `max_per_point` caps it.

Rounding: Pukelsheim & Rieder's efficient apportionment of N w over the support
(w_k > 1e-3 N), then (option `polish`) a steepest-descent exchange: one sensor
at a time moves to the candidate that lowers the criterion most, until none
does; then (option `refine`) a local gradient method moves the points off the
grid (L-BFGS-B in the region, SLSQP with keep-out discs), with the exact
gradient of the criterion through the spatial derivatives of g. The design
returned is the refined one (the rounded one with `refine = false`); its criterion is re-evaluated
with the high-fidelity FIM (eq. 8 through the real solution) like any other
planner's. `Plan.optimal` is the conic solver's word on the relaxation; the
relaxation's bound and the rounding loss are in ``plan.info["relaxation"]``.

In a region that is not a box (a polygon domain with holes, obstacles) the candidates are the grid's
points inside it, and the off-grid refinement keeps every sensor inside by the rows
signed_distance(x_j) >= 0 (the domain's exact distance and its gradient); a refined point that still
lies outside keeps the design on the grid. Keep-out discs (eq. 14) remove the candidates inside them; a minimum distance
(eq. 16) is refused, since the relaxation lets sensors share a point. Static
sensors never move, so the vehicle model is not used (a sensor at rest
is admissible for every vehicle whose zero control holds it still).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from oed.core.fim import static_fim_and_gradient, trapezoid_weights
from oed.core.geometry import Domain, Window
from oed.core.problem import DesignProblem, Trajectories
from oed.design.planner import Plan, Planner
from oed.cases.validate import integer
from oed.errors import InputError, SolverError

log = logging.getLogger("oed")
WHERE = "design.planner"

SUPPORT_TOL = 1e-3  # support of the rounding: w_k > SUPPORT_TOL * N (Pukelsheim & Rieder)
REPORT_TOL = 1e-6  # weights w_k > REPORT_TOL * N are listed in info["relaxation"]["support"]
DEFAULT_SOLVER = "CLARABEL"
FALLBACK_SOLVER = "SCS"
MAX_CANDIDATES = 201  # per axis: 40,401 candidate FIMs, one weight each in the relaxation (13 s, 330 MB at nx = 10)


@dataclass
class StaticSetting:
    """What the baseline needs of a problem at one plan: the solution, region, sensors, criterion, window."""

    solution: object
    region: Domain  # a box, or a polygon with holes (`oed.core.geometry.Domain`)
    sigmas: np.ndarray
    criterion: object
    keep_out: tuple
    window: Window


@dataclass
class StaticOptions:
    candidates: int = 21  # candidate points per axis of the grid over the admissible region
    solver: str = DEFAULT_SOLVER  # a cvxpy solver with exponential and PSD cones
    max_per_point: int | None = None  # at most this many sensors at one point (default: no cap)
    polish: bool = True  # exchange polish of the rounded design
    refine: bool = True  # then move the points off the grid by a local gradient method

    def __post_init__(self):
        integer(self.candidates, f"{WHERE}.candidates", 2, MAX_CANDIDATES,
                note=f"points per axis; {MAX_CANDIDATES}^2 candidates are already finer than any practical PDE "
                     f"grid, and the off-grid refinement moves the points anyway")
        if self.max_per_point is not None:
            integer(self.max_per_point, f"{WHERE}.max_per_point", low=1, note="or absent: no cap")
        for name in ("polish", "refine"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"{WHERE}.{name}", f"must be true or false, got {getattr(self, name)!r}")
        if not isinstance(self.solver, str) or not self.solver:
            raise InputError(f"{WHERE}.solver", f"must be a cvxpy solver name, got {self.solver!r}")


class StaticConvexPlanner(Planner):
    """Stationary sensors by convex relaxation on a candidate grid, rounded to N points."""

    Options = StaticOptions
    descends_from_starts = False  # the convex relaxation needs no start; a global phase's paths would move them
    keeps_paths_in_nonconvex_regions = True  # candidates inside the region, signed-distance rows in the refinement

    def __init__(self, registry=None, **options):
        self.options = StaticOptions(**options)  # names and types checked by Registry.create, ranges by it
        self._solver = None  # resolved on first use: checking a case must not import cvxpy
        self.problem = None

    @property
    def solver(self) -> str | None:
        if self._solver is None:
            self._solver = self._resolve_solver(self.options.solver)
        return self._solver[0]

    @property
    def solver_note(self) -> str:
        self.solver  # noqa: B018 -- resolves it
        return self._solver[1]

    def unavailable_reason(self) -> str | None:
        """Why the chosen cvxpy solver cannot run here (None if it can); `oed run` asks before any work."""
        if self.solver is not None:
            return None
        import cvxpy as cp  # deferred (all cvxpy imports here): only the convex solve needs it

        return f"cvxpy solver {self.options.solver!r} is not installed; installed: {', '.join(cp.installed_solvers())}"

    @staticmethod
    def _resolve_solver(name: str) -> tuple[str | None, str]:
        import cvxpy as cp

        installed = cp.installed_solvers()
        upper = name.upper()
        if upper in installed:
            return upper, ""
        if upper == DEFAULT_SOLVER and FALLBACK_SOLVER in installed:
            return FALLBACK_SOLVER, f"{DEFAULT_SOLVER} is not installed; using {FALLBACK_SOLVER}"
        return None, ""

    def _say(self, message: str) -> None:
        log.info(message)

    # -- candidates -----------------------------------------------------------------

    def candidate_points(self, problem: StaticSetting) -> np.ndarray:
        """The grid of `candidates` points per axis over the admissible region, (K, d), first axis slowest.

        Points strictly inside a keep-out disc (eq. 14: |x - c| < r) are left out.
        """
        lo, hi = np.array(problem.region.lower, float), np.array(problem.region.upper, float)
        axes = [np.linspace(lo[i], hi[i], self.options.candidates) for i in range(lo.size)]
        points = np.column_stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")])
        points = np.clip(np.round(points, 12), lo, hi)  # 0.3, not 0.30000000000000004
        if not problem.region.is_convex_box():
            points = points[problem.region.contains(points, 0.0)]
            if len(points) == 0:
                raise InputError("design.planner.candidates", f"no point of the {self.options.candidates} x "
                                 f"{self.options.candidates} grid lies in the region {problem.region}: use more")
        for centre, radius in getattr(problem, "keep_out", ()):
            points = points[np.linalg.norm(points - np.asarray(centre, float), axis=1) >= radius]
        if len(points) == 0:
            raise InputError("design.keep_out", "no candidate point of the grid lies outside the keep-out discs")
        return points

    @staticmethod
    def candidate_fims(solution, points: np.ndarray, batch: int = 60000, window: Window | None = None) -> np.ndarray:
        """M_k = int g(x_k, t) g(x_k, t)^T dt for every point, (K, m, m): eq. 8 with sigma = 1.

        One `solution.evaluate` per block of times covers all points (at most
        `batch` evaluations a call); the time rule is the trapezoid on the
        solution's nodes, as in `oed.core.fim.fisher_information`.
        """
        t = np.asarray(solution.times if window is None else window.nodes(solution.times), float)
        weights = trapezoid_weights(t)
        k, m = len(points), len(solution.parameter_names)
        out = np.zeros((k, m, m))
        per = max(1, batch // max(k, 1))
        for start in range(0, t.size, per):
            ts = t[start:start + per]
            g = solution.evaluate(np.tile(points, (ts.size, 1)), np.repeat(ts, k)).g.reshape(ts.size, k, m)
            out += np.einsum("t,tki,tkj->kij", weights[start:start + per], g, g)
        return (out + out.transpose(0, 2, 1)) / 2

    # -- the run --------------------------------------------------------------------

    def setup(self, problem: DesignProblem) -> None:
        """Checks only: nothing is built before a plan."""
        criterion = problem.criterion
        if criterion.convex is None:
            offered = sorted(name for name, c in (problem.criteria or {}).items() if c.convex is not None)
            raise InputError("design.criterion", f"static_convex needs a criterion with a convex form "
                             f"(Criterion.convex); '{criterion.name}' has none"
                             + (f" (criteria with one: {', '.join(offered)})" if offered else ""))
        designed = problem.designed
        if any(v.role != "sensor" for v in designed) or problem.moves_the_source:
            raise InputError("design.optimize", "static_convex places sensors only: optimize = [\"sensors\"]")
        if any(v.fixed_start for v in designed):
            raise InputError("design.initial_positions", "static_convex chooses the sensor locations: set "
                             "initial_positions = \"free\" (with \"fixed\" nothing is left to choose; "
                             "`oed evaluate` gives that design)")
        if problem.distances.sensors > 0:
            raise InputError("design.min_distance", "static_convex cannot keep sensors apart (several may share a "
                             "point); use 0")
        if any(v.region != designed[0].region for v in designed):
            raise InputError("design.region", "static_convex needs one admissible region for all sensors")
        self.problem = problem

    def make_step(self, theta, window: Window, start_state=None, prior_fim=None, warm=None) -> Plan:
        """Relax, solve, round, refine over the window; stationary sensors have no start to keep."""
        if self.problem is None:
            raise SolverError("the planner is not set up: call setup(problem) first")
        if start_state is not None:
            raise InputError("design.planner", "static_convex places stationary sensors; it cannot re-plan from "
                             "given vehicle states")
        full = self.problem
        theta = full.theta if theta is None else np.asarray(theta, float)
        clock = time.perf_counter()
        solves = full.stats["pde_solves"]
        solution = full.solve(theta)
        timings = {"pde": time.perf_counter() - clock if full.stats["pde_solves"] > solves else 0.0}
        designed = full.designed
        problem = StaticSetting(solution, designed[0].region, np.array([v.sigma for v in designed]), full.criterion,
                                full.keep_out, window)
        m = len(solution.parameter_names)
        prior = np.zeros((m, m)) if prior_fim is None else np.asarray(prior_fim, float)
        if self.solver_note:
            self._say(self.solver_note)
        points, fims = self._candidates(problem, timings)
        relaxed = self._relaxed(problem, fims, prior, timings)
        idx, rounding = self._rounded(problem, fims, prior, relaxed, timings)
        located, refined = self._refined(problem, points[idx], prior, rounding["psi_grid"], timings)

        clock = time.perf_counter()
        times = np.array([window.t0, window.tf])
        positions = np.repeat(located[:, None, :], 2, axis=1)
        check = full.recheck(Trajectories(times, positions), theta, window, prior)
        timings["hifi_check"] = time.perf_counter() - clock
        crit = full.criterion.name
        psi = check.criteria[crit]
        fim_grid = prior + np.einsum("j,jab->ab", 1.0 / problem.sigmas**2, fims[idx])
        fim_check = float(np.abs(check.fim - fim_grid).max() / np.abs(check.fim).max())
        if refined is not None and refined["max_move"] > 0:  # the check compares the grid design, which has moved
            fim_check = None
        report = self._report(problem, points, relaxed, rounding, refined, psi, fim_check)
        self._say(f"final design: Psi_{crit} {_fmt(psi)} (high fidelity)")
        n = len(designed)
        states = tuple(positions[j].copy() for j in range(n))
        return Plan(window=window, times=times, names=full.names, roles=tuple(v.role for v in designed),
                    states=states, controls=tuple(np.zeros((2, 0)) for _ in range(n)), positions=positions,
                    theta=theta, criterion=crit, status=relaxed["status"], optimal=relaxed["status"] == "optimal",
                    iterations=relaxed["iterations"], fim_model=relaxed["fim"], fim_hifi=check.fim,
                    criteria_model=full.criteria_values(relaxed["fim"]), criteria_hifi=check.criteria,
                    timings=timings, info={"relaxation": report})

    # -- the stages of a plan: candidates, relaxation, rounding, refinement, report --------------------

    def _candidates(self, problem: StaticSetting, timings: dict) -> tuple[np.ndarray, np.ndarray]:
        """The candidate points and their FIMs (eq. 8, sigma = 1)."""
        opts = self.options
        clock = time.perf_counter()
        points = self.candidate_points(problem)
        fims = self.candidate_fims(problem.solution, points, window=problem.window)
        timings["candidate_fims"] = time.perf_counter() - clock
        k, n = len(points), len(problem.sigmas)
        if opts.max_per_point is not None and n > opts.max_per_point * k:
            raise InputError(f"{WHERE}.max_per_point",
                             f"{n} sensors do not fit on {k} candidate points with at most {opts.max_per_point} each")
        if not float(np.mean(np.trace(fims, axis1=1, axis2=2))) > 0:
            raise SolverError("static_convex: no candidate point carries any information (all M_k = 0)")
        self._say(f"{k} candidate points ({opts.candidates} per axis), FIMs in {timings['candidate_fims']:.2f} s")
        return points, fims

    def _relaxed(self, problem: StaticSetting, fims: np.ndarray, prior: np.ndarray, timings: dict) -> dict:
        """The approximate design: weights u over the candidates (sum 1), its FIM and Psi, the solver's word."""
        criterion, opts = problem.criterion, self.options
        prec = 1.0 / problem.sigmas**2
        total, n, m = float(prec.sum()), len(prec), fims.shape[1]
        # scaled so that the relaxed FIM has mean eigenvalue ~1: X = M(u) / scale
        scale = total * float(np.mean(np.trace(fims, axis1=1, axis2=2))) / m
        unit = fims * (total / scale)
        cap = None
        if opts.max_per_point is not None:  # at most c sensors at a point: u_k <= (c largest precisions) / P
            cap = float(np.sort(prec)[::-1][:opts.max_per_point].sum()) / total
        clock = time.perf_counter()
        u, status, iterations, solved, solver, retry_note = self.relax(criterion.convex, unit, prior / scale, cap)
        timings["convex_solve"] = time.perf_counter() - clock
        fim = total * np.einsum("k,kij->ij", u, fims) + prior
        psi = float(criterion.values(fim[None])[0])
        self._say(f"relaxation ({solver}): {status}, {iterations} iterations, Psi_{criterion.name} {psi:.6g}, "
                  f"{int(np.sum(n * u > SUPPORT_TOL * n))} support points, {timings['convex_solve']:.2f} s")
        equivalence = equivalence_check(criterion.convex, unit, u, prior / scale, solved, cap)
        return {"u": u, "fim": fim, "psi": psi, "status": status, "iterations": iterations, "solver": solver,
                "note": "; ".join(x for x in (self.solver_note, retry_note) if x), "cap": cap,
                "equivalence": equivalence}

    def _rounded(self, problem: StaticSetting, fims: np.ndarray, prior: np.ndarray, relaxed: dict, timings: dict):
        """(sensor -> candidate index, report): efficient apportionment, then the exchange polish."""
        criterion, opts = problem.criterion, self.options
        prec = 1.0 / problem.sigmas**2
        n = len(prec)
        clock = time.perf_counter()
        counts = efficient_rounding(n * relaxed["u"], n, opts.max_per_point)
        idx = _assign(counts, relaxed["u"], prec)
        psi_apportioned = float(criterion.values((prior + np.einsum("j,jab->ab", prec, fims[idx]))[None])[0])
        moves = 0
        if opts.polish:
            idx, moves = exchange_polish(criterion, fims, prior, prec, idx, opts.max_per_point)
        timings["rounding"] = time.perf_counter() - clock
        psi_grid = float(criterion.values((prior + np.einsum("j,jab->ab", prec, fims[idx]))[None])[0])
        m = fims.shape[1]
        efficiency = _efficiency(criterion, relaxed["psi"], psi_grid, m)
        self._say(f"rounded to {n} sensors ({moves} polish moves): Psi_{criterion.name} {_fmt(psi_apportioned)} "
                  f"apportioned, {_fmt(psi_grid)} polished; loss {_fmt(psi_grid - relaxed['psi'])}, "
                  f"efficiency {_fmt(efficiency)}")
        return idx, {"psi_apportioned": psi_apportioned, "psi_grid": psi_grid, "moves": moves,
                     "efficiency": efficiency}

    def _refined(self, problem: StaticSetting, located: np.ndarray, prior: np.ndarray, psi_grid: float,
                 timings: dict):
        """(points, report or None): the rounded points moved off the grid by a local gradient method."""
        opts, crit = self.options, problem.criterion.name
        if not opts.refine:
            return located, None
        if opts.max_per_point is not None:
            refined = {"method": "none", "success": True, "iterations": 0, "psi_grid": psi_grid,
                       "psi_refined": psi_grid, "max_move": 0.0,
                       "message": "skipped: max_per_point limits sensors per grid point, which moving off the "
                                  "grid cannot keep"}
            self._say(f"off-grid refinement {refined['message']}")
            return located, refined
        clock = time.perf_counter()
        located, refined = refine_off_grid(problem, located, prior)
        timings["refine"] = time.perf_counter() - clock
        self._say(f"off-grid refinement ({refined['method']}): {refined['message']}, {refined['iterations']} "
                  f"iterations, Psi_{crit} {_fmt(refined['psi_grid'])} -> {_fmt(refined['psi_refined'])}")
        return located, refined

    def _report(self, problem: StaticSetting, points: np.ndarray, relaxed: dict, rounding: dict, refined,
                psi: float, fim_check) -> dict:
        """What plan.info["relaxation"] says of the relaxation, the rounding and the refinement."""
        n = len(problem.sigmas)
        w = n * relaxed["u"]
        listed = np.flatnonzero(w > REPORT_TOL * n)
        listed = listed[np.argsort(-w[listed])]
        report = {
            "criterion": problem.criterion.name,
            "psi_relaxed": relaxed["psi"],
            "psi_apportioned": rounding["psi_apportioned"],
            "psi_design": psi,
            "rounding_loss": rounding["psi_grid"] - relaxed["psi"],  # on the grid, after polish
            "efficiency": rounding["efficiency"],
            "support": [{"point": [round(float(c), 10) for c in points[i]], "weight": float(w[i])} for i in listed],
            "equivalence": relaxed["equivalence"],
            "solver": relaxed["solver"],
            "status": relaxed["status"],
            "iterations": relaxed["iterations"],
            "candidates": int(len(points)),
            "grid_per_axis": self.options.candidates,
            "max_per_point": self.options.max_per_point,
            "polish_moves": rounding["moves"],
            "fim_check": fim_check,  # rounded design: candidate-grid FIM vs high-fidelity re-evaluation
            "refine": refined,
            "note": "weights are sensor counts (sum N, relaxed); `optimal` is the conic solver's word on the "
                    "relaxation; psi_relaxed bounds every stationary design on the grid (the off-grid "
                    "refinement may go below it)",
        }
        if relaxed["note"]:
            report["solver_note"] = relaxed["note"]
        return report

    def relax(self, form, unit: np.ndarray, prior: np.ndarray, cap: float | None):
        """Solve the scaled relaxation over the simplex: X(u) = sum_k u_k unit_k + prior, with the criterion's
        convex form (`oed.core.criteria.ConvexForm`) as objective.

        Returns (u, cvxpy status, iterations, the form's constraints as solved (their duals set), solver used,
        note).
        """
        import cvxpy as cp

        k, m = unit.shape[0], unit.shape[1]
        u = cp.Variable(k, nonneg=True)
        flat = cp.reshape(unit.reshape(k, m * m).T @ u, (m, m), order="C") + prior
        # symmetric by construction (an extra symmetric variable tied by X == flat made Clarabel stall)
        x = (flat + flat.T) / 2
        constraints = [cp.sum(u) == 1]
        if cap is not None:
            constraints.append(u <= cap)
        objective, own = form.program(x, cp)
        problem = cp.Problem(objective, constraints + own)
        solver, note = self.solver, ""
        try:
            problem.solve(solver=solver)
        except cp.error.SolverError as exc:
            if solver == FALLBACK_SOLVER or FALLBACK_SOLVER not in cp.installed_solvers():
                raise SolverError(f"static_convex: cvxpy solver {solver} failed: {exc}") from None
            note = f"{solver} failed ({exc}); retried with {FALLBACK_SOLVER}"
            self._say(note)
            solver = FALLBACK_SOLVER
            try:
                problem.solve(solver=solver)
            except cp.error.SolverError as exc2:
                raise SolverError(f"static_convex: cvxpy solvers failed: {note}; {exc2}") from None
        status = str(problem.status)
        if u.value is None or status not in ("optimal", "optimal_inaccurate"):
            raise SolverError(f"static_convex: the relaxation was not solved (cvxpy status: {status})")
        stats = problem.solver_stats
        iterations = int(stats.num_iters) if stats is not None and stats.num_iters is not None else -1
        weights = np.clip(np.asarray(u.value, float), 0.0, None)
        if cap is not None:
            weights = np.minimum(weights, cap)
        weights /= weights.sum()
        return weights, status, iterations, own, solver, note


# -- rounding ---------------------------------------------------------------------------

def refine_off_grid(problem: StaticSetting, points: np.ndarray, prior: np.ndarray):
    """Move N stationary sensors off the grid to a local optimum of the criterion.

    The criterion of M(x) + prior and its exact gradient (chain rule through
    `oed.core.fim.static_fim_and_gradient`) go to L-BFGS-B within the region, or to
    SLSQP when keep-out discs add |x_j - c|^2 >= r^2. Returns the points and a
    report; the points are kept if the local method makes things worse.
    """
    from scipy.optimize import minimize  # deferred: scipy.optimize takes about a second to import

    criterion = problem.criterion
    n, d = points.shape
    lo, hi = np.array(problem.region.lower), np.array(problem.region.upper)

    z0 = points.ravel().astype(float)
    fim0 = static_fim_and_gradient(problem.solution, points, problem.sigmas, problem.window)[0] + prior
    # a ridge far below the design's information keeps trial points of the line search
    # where M is singular (e.g. on the Dirichlet boundary) finite and informative
    ridge = 1e-9 * float(np.trace(fim0)) / len(fim0) * np.eye(len(fim0))

    walled = not problem.region.is_convex_box()

    def value_and_gradient(z, ridge=ridge):
        x = z.reshape(n, d)
        if walled:  # a line search's trial point may leave the region, where a model may have no field: read
            x = problem.region.nearest_inside(x, margin=1e-9)  # it at the nearest point inside (the rows push back)
        fim, dfim = static_fim_and_gradient(problem.solution, x, problem.sigmas, problem.window)
        fim = fim + prior + ridge
        return float(criterion.value(fim)), np.einsum("ab,jkab->jk", criterion.gradient(fim), dfim).ravel()

    psi_grid = float(criterion.value(fim0))
    bounds = [(lo[k], hi[k]) for _ in range(n) for k in range(d)]
    keep_out = tuple(getattr(problem, "keep_out", ()))
    region = problem.region
    if keep_out or walled:
        constraints = [{"type": "ineq", "fun": lambda z, j=j, c=np.asarray(c, float), r=r:
                        float(np.sum((z.reshape(n, d)[j] - c) ** 2) - r**2)}
                       for j in range(n) for c, r in keep_out]
        if walled:  # every sensor inside the region: its signed distance, exact with its gradient
            def inside(z):
                return region.signed_distance(z.reshape(n, d))

            def inside_jacobian(z):
                grad = region.signed_distance_gradient(z.reshape(n, d))
                jac = np.zeros((n, n * d))
                for j in range(n):
                    jac[j, j * d:(j + 1) * d] = grad[j]
                return jac

            constraints.append({"type": "ineq", "fun": inside, "jac": inside_jacobian})
        result = minimize(value_and_gradient, z0, jac=True, method="SLSQP", bounds=bounds,
                          constraints=constraints, options={"maxiter": 200, "ftol": 1e-12})
    else:
        result = minimize(value_and_gradient, z0, jac=True, method="L-BFGS-B", bounds=bounds,
                          options={"maxiter": 200, "gtol": 1e-9})
    z = np.clip(result.x, np.tile(lo, n), np.tile(hi, n))
    outside = False
    if walled:  # SLSQP meets its rows to its tolerance: a point that far outside goes to the nearest inside
        outside = not bool(np.all(region.contains(z.reshape(n, d), 1e-6)))
        z = region.nearest_inside(z.reshape(n, d)).ravel()
    psi = value_and_gradient(z, ridge=0.0)[0]
    kept = psi <= psi_grid and not outside  # a point SLSQP left outside the region keeps the grid's design
    report = {
        "method": "SLSQP" if keep_out or walled else "L-BFGS-B",
        "success": bool(result.success),
        "message": str(result.message),
        "iterations": int(result.nit),
        "psi_grid": psi_grid,
        "psi_refined": psi if kept else psi_grid,
        "max_move": float(np.abs(z - z0).max()) if kept else 0.0,
    }
    if outside:
        report["message"] += " (a refined point lay outside the region: the grid's design kept)"
    return (z.reshape(n, d) if kept else points), report


def efficient_rounding(w: np.ndarray, n: int, cap: int | None = None) -> np.ndarray:
    """Integer counts (sum n) from weights w (sum n): Pukelsheim & Rieder (1992), Biometrika 79, 763-770.

    On the support S (w_k > 1e-3 n, l points): n_k = ceil((n - l/2) w_k / n),
    then decrease where (n_k - 1)/w_k is largest or increase where n_k/w_k is
    smallest until the sum is n. With a cap, excess counts move to the point
    with the smallest n_k/w_k that has room (beyond the support, by weight).
    """
    w = np.asarray(w, float)
    order = np.argsort(-w, kind="stable")
    support = order[w[order] > SUPPORT_TOL * n]
    if support.size == 0:
        support = order[:1]
    share = w[support] / w[support].sum()
    counts = np.maximum(np.ceil((n - support.size / 2) * share), 0).astype(int)
    while counts.sum() > n:  # ties (e.g. all n_k = 1 when l > n): the point with the least weight gives
        live = np.flatnonzero(counts > 0)
        j = max(live, key=lambda i: ((counts[i] - 1) / share[i], counts[i] / share[i]))
        counts[j] -= 1
    while counts.sum() < n:
        counts[int(np.argmin(counts / share))] += 1
    out = np.zeros(w.size, int)
    out[support] = counts
    if cap is not None:
        extra = [i for i in order if out[i] == 0 and i not in set(support.tolist())]
        while np.any(out > cap):
            j = int(np.argmax(out - cap))
            out[j] -= 1
            room = [i for i in support if out[i] < cap]
            if room:
                target = min(room, key=lambda i: (out[i] / max(w[i], 1e-300), -w[i]))
            else:
                target = extra.pop(0)
                support = np.append(support, target)
            out[target] += 1
    return out


def _assign(counts: np.ndarray, u: np.ndarray, prec: np.ndarray) -> np.ndarray:
    """Sensor j -> candidate index: the most precise sensors to the points with most weight per sensor."""
    slots = [(u[k] / c, k) for k in np.flatnonzero(counts) for c in [counts[k]] for _ in range(c)]
    slots.sort(key=lambda s: (-s[0], s[1]))
    idx = np.empty(len(prec), int)
    for (_, k), j in zip(slots, np.argsort(-prec, kind="stable")):
        idx[j] = k
    return idx


def exchange_polish(criterion, fims, prior, prec, idx, cap=None, max_moves=None):
    """Steepest descent over single-sensor moves (and swaps of unequal sensors) on the grid, with the
    criterion's batch values (`Criterion.values`)."""
    idx = np.array(idx)
    n, k = len(idx), len(fims)
    fim = prior + np.einsum("j,jab->ab", prec, fims[idx])
    value = float(criterion.values(fim[None])[0])
    hetero = not np.allclose(prec, prec[0])
    moves = 0
    for _ in range(max_moves or 100 * n):
        best, action = value, None
        counts = np.bincount(idx, minlength=k)
        for j in range(n):
            rest = fim - prec[j] * fims[idx[j]]
            vals = criterion.values(rest[None] + prec[j] * fims)
            if cap is not None:
                room = counts.copy()
                room[idx[j]] -= 1
                vals[room >= cap] = np.inf
            vals[idx[j]] = np.inf
            c = int(np.argmin(vals))
            if _better(vals[c], best):
                best, action = float(vals[c]), ("move", j, c)
        if hetero:
            for a in range(n):
                for b in range(a + 1, n):
                    if idx[a] == idx[b] or prec[a] == prec[b]:
                        continue
                    trial = fim + (prec[a] - prec[b]) * (fims[idx[b]] - fims[idx[a]])
                    v = float(criterion.values(trial[None])[0])
                    if _better(v, best):
                        best, action = v, ("swap", a, b)
        if action is None:
            break
        if action[0] == "move":
            idx[action[1]] = action[2]
        else:
            idx[action[1]], idx[action[2]] = idx[action[2]], idx[action[1]]
        fim = prior + np.einsum("j,jab->ab", prec, fims[idx])
        value = float(criterion.values(fim[None])[0])
        moves += 1
    return idx, moves


def _better(candidate: float, current: float) -> bool:
    if not math.isfinite(candidate):
        return False
    if not math.isfinite(current):
        return True
    return candidate < current - 1e-10 * max(1.0, abs(current))


# -- criteria on batches and optimality checks --------------------------------------------

def equivalence_check(form, unit, u, prior, solved, cap):
    """The equivalence theorem (Kiefer & Wolfowitz; general form): at the optimum

        d_k = trace(G unit_k) <= sum_l u_l d_l   for every point k below the cap,

    with equality on the support; G is the convex form's matrix (X^-1 for D, X^-2 for A, the dual of
    X - t I >= 0 for E). Reported as ratios d_k / sum_l u_l d_l (1 at the optimum).
    """
    x = np.einsum("k,kij->ij", u, unit) + prior
    g = form.equivalence_matrix(x, solved)
    if g is None:
        return {"available": False}
    d = np.einsum("ij,kij->k", g, unit)
    base = float(u @ d)
    ratio = d / base
    free = np.ones(u.size, bool) if cap is None else u < cap * (1 - 1e-6)
    support = u > SUPPORT_TOL
    return {"max_ratio": float(ratio[free].max()) if free.any() else None,
            "support_ratio_min": float(ratio[support].min()), "support_ratio_max": float(ratio[support].max())}


def _efficiency(criterion, psi_relaxed, psi, m):
    """The rounded design's efficiency against the relaxed bound, in (0, 1] (the convex form's measure)."""
    if psi is None or not math.isfinite(psi):
        return 0.0
    return criterion.convex.efficiency(psi_relaxed, psi, m)


def _fmt(value):
    return "n/a" if value is None else f"{value:.5g}"
