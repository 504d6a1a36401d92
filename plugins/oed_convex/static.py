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

This module is the planner and the stages of one plan; the stages' mathematics are their own modules:
`oed_convex.setting` (options, the setting of a plan, tolerances), `oed_convex.relax` (the conic program and
the equivalence theorem), `oed_convex.rounding` (apportionment, exchange polish), `oed_convex.refine`
(the off-grid refinement).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from oed.core.fim import trapezoid_weights
from oed.core.geometry import Window
from oed.core.problem import DesignProblem, Trajectories
from oed.core.robust import combine
from oed.design.planner import Plan, Planner
from oed.design.robust import sample_values
from oed.errors import InputError, SolverError
from oed_convex.refine import refine_off_grid
from oed_convex.relax import equivalence_check, relaxed_efficiency, solve_relaxation
from oed_convex.robust import robust_criterion, stack
from oed_convex.rounding import assign, efficient_rounding, exchange_polish
from oed_convex.setting import (DEFAULT_SOLVER, FALLBACK_SOLVER, REPORT_TOL, SUPPORT_TOL, WHERE, StaticOptions,
                                StaticSetting)

__all__ = ["StaticConvexPlanner", "StaticOptions", "StaticSetting", "efficient_rounding", "exchange_polish",
           "refine_off_grid"]
log = logging.getLogger("oed")


class StaticConvexPlanner(Planner):
    """Stationary sensors by convex relaxation on a candidate grid, rounded to N points."""

    Options = StaticOptions
    descends_from_starts = False  # the convex relaxation needs no start; a global phase's paths would move them
    keeps_paths_in_nonconvex_regions = True  # candidates inside the region, signed-distance rows in the refinement
    plans_robust = True  # [design.robust]: expected, worst, cvar stay convex in the weights (oed_convex.robust)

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
        import cvxpy as cp  # deferred: only the convex solve needs cvxpy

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
        if problem.robust is not None:  # refused here, before any work (Psi*(theta_k) is checked at the plan)
            if problem.robust.lose:
                robust_criterion(problem, criterion, len(problem.model.parameters))
            if problem.robust.relative and criterion.name != "D":
                robust_criterion(problem, criterion, len(problem.model.parameters))
        self.problem = problem

    def make_step(self, theta, window: Window, start_state=None, prior_fim=None, warm=None) -> Plan:
        """Relax, solve, round, refine over the window; stationary sensors have no start to keep. With
        [design.robust] the aggregate over its samples (`oed_convex.robust`), the plan's theta^0 values beside."""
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
        robust = full.robust is not None
        solutions = tuple(sub.solve(None) for sub in full.sample_problems()) if robust else ()
        timings = {"pde": time.perf_counter() - clock if full.stats["pde_solves"] > solves else 0.0}
        designed = full.designed
        m = len(solution.parameter_names)
        criterion = robust_criterion(full, full.criterion, m) if robust else full.criterion
        problem = StaticSetting(solution, designed[0].region, np.array([v.sigma for v in designed]), criterion,
                                full.keep_out, window, solutions)
        prior = np.zeros((m, m)) if prior_fim is None else np.asarray(prior_fim, float)
        if robust:
            prior = stack([prior] * len(solutions))
        if self.solver_note:
            self._say(self.solver_note)
        points, fims = self._candidates(problem, timings)
        relaxed = self._relaxed(problem, fims, prior, timings)
        idx, rounding = self._rounded(problem, fims, prior, relaxed, timings)
        located, refined = self._refined(problem, points[idx], prior, rounding["psi_grid"], timings)
        return self._plan(problem, theta, window, points, fims, idx, located, prior, relaxed, rounding, refined,
                          timings)

    def _plan(self, problem: StaticSetting, theta, window: Window, points, fims, idx, located, prior, relaxed,
              rounding, refined, timings) -> Plan:
        """The design re-checked at high fidelity (at theta, and over the samples of a robust plan) as a Plan."""
        full, designed = self.problem, self.problem.designed
        clock = time.perf_counter()
        times = np.array([window.t0, window.tf])
        positions = np.repeat(located[:, None, :], 2, axis=1)
        m = len(problem.solution.parameter_names)
        check = full.recheck(Trajectories(times, positions), theta, window, prior[:m, :m])
        crit = full.criterion.name
        psi = check.criteria[crit]
        fim_check = None
        if problem.solutions:  # the design's value is the aggregate over the samples, each at high fidelity
            per_sample = sample_values(full, Trajectories(times, positions))
            psi, _, scores = combine(per_sample, full.robust.draw().weights, full.robust.aggregate,
                                     problem.criterion.reference)
        elif refined is None or refined["max_move"] == 0:  # the grid design's FIM against its re-evaluation
            fim_grid = prior + np.einsum("j,jab->ab", 1.0 / problem.sigmas**2, fims[idx])
            fim_check = float(np.abs(check.fim - fim_grid).max() / np.abs(check.fim).max())
        timings["hifi_check"] = time.perf_counter() - clock
        report = self._report(problem, points, relaxed, rounding, refined, psi, fim_check)
        fim_model, criteria_model = relaxed["fim"], full.criteria_values(relaxed["fim"])
        if problem.solutions:
            report["robust"] = {"aggregate": full.robust.aggregate.describe(), "samples": len(problem.solutions),
                                "relative": full.robust.relative, "per_sample": scores.tolist(),
                                "psi_theta0": check.criteria[crit],
                                "note": "psi_* are the exact aggregate over the samples (the off-grid refinement "
                                        "minimizes worst and cvar in their epigraph form); the plan's FIM and "
                                        "criteria are at theta^0"}
            fim_model, criteria_model = check.fim, check.criteria
        self._say(f"final design: Psi_{crit} {_fmt(psi)} (high fidelity)")
        n = len(designed)
        states = tuple(positions[j].copy() for j in range(n))
        return Plan(window=window, times=times, names=full.names, roles=tuple(v.role for v in designed),
                    states=states, controls=tuple(np.zeros((2, 0)) for _ in range(n)), positions=positions,
                    theta=theta, criterion=crit, status=relaxed["status"], optimal=relaxed["status"] == "optimal",
                    iterations=relaxed["iterations"], fim_model=fim_model, fim_hifi=check.fim,
                    criteria_model=criteria_model, criteria_hifi=check.criteria,
                    timings=timings, info={"relaxation": report})

    # -- the stages of a plan: candidates, relaxation, rounding, refinement, report --------------------

    def _candidates(self, problem: StaticSetting, timings: dict) -> tuple[np.ndarray, np.ndarray]:
        """The candidate points and their FIMs (eq. 8, sigma = 1)."""
        opts = self.options
        clock = time.perf_counter()
        points = self.candidate_points(problem)
        if problem.solutions:  # robust: the samples' candidate FIMs stacked block-diagonally (oed_convex.robust)
            fims = stack([self.candidate_fims(s, points, window=problem.window) for s in problem.solutions])
        else:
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
        idx = assign(counts, relaxed["u"], prec)
        psi_apportioned = float(criterion.values((prior + np.einsum("j,jab->ab", prec, fims[idx]))[None])[0])
        moves = 0
        if opts.polish:
            idx, moves = exchange_polish(criterion, fims, prior, prec, idx, opts.max_per_point)
        timings["rounding"] = time.perf_counter() - clock
        psi_grid = float(criterion.values((prior + np.einsum("j,jab->ab", prec, fims[idx]))[None])[0])
        m = fims.shape[1]
        efficiency = relaxed_efficiency(criterion, relaxed["psi"], psi_grid, m)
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
        """`oed_convex.relax.solve_relaxation` with this planner's solver."""
        return solve_relaxation(form, unit, prior, cap, self.solver, self._say)


def _fmt(value):
    return "n/a" if value is None else f"{value:.5g}"

