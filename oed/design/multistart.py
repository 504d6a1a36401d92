"""One-shot design: every starting point of a planner solved, the best kept, the result saved.

`optimize(problem, planner)` is the multi-start driver behind `oed run`: it
sets the planner up once, calls `make_step` from each of its
`initial_guesses()` over the problem's window, and returns a `DesignResult`
with the best optimal plan by its criterion at high fidelity, a report of
every start, the time split and the planner's details. It stops between
starts when `should_stop()` says so (Ctrl-C), keeping what finished.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from oed.core.fim_error import meet_tolerance_for, plan_error
from oed.core.problem import DesignProblem, Trajectories
from oed.design.landscape import group_optima
from oed.design.planner import Guess, Plan, Planner, one_actuator_problem, stacked_guess
from oed.design.result import DesignResult, Polish, StartReport, _fmt, load_result  # noqa: F401 (importable from here)
from oed.design.search import PhaseStopped, SearchOptions, global_phase, knots_guess
from oed.design.search_models import velocity_controlled
from oed.errors import InputError, Interrupted, SolverError

log = logging.getLogger("oed")

class Stacked:
    """The placeholder of the start made from the one-actuator design (`optimize`), made when its turn comes."""

    def __repr__(self) -> str:
        return "STACKED"


STACKED = Stacked()


@dataclass(frozen=True)
class Start:
    """A start to plan from and where it came from: the planner's own guess (None or a `Guess`, its `warm`
    argument), `STACKED` (planned from the one-actuator design), or an `AsFound` optimum taken as it is."""

    warm: Guess | Stacked | AsFound | None
    origin: str = ""


def optimize(problem: DesignProblem, planner: Planner, *, on_start: Callable[[Plan, StartReport], None] | None = None,
             should_stop: Callable[[], bool] | None = None, is_set_up: bool = False,
             progress: Callable[[int, int, int], None] | None = None, grow: bool = True,
             only_start: int | None = None, search: SearchOptions | None = None, client=None) -> DesignResult:
    """Every starting point of the planner solved over the problem's window; the best optimal plan kept.

    With `search` (`oed.design.search.SearchOptions`), the global phase runs first (`oed.design.search.global_phase`: many
    seeded starts on a cheap model, the landscape of local optima), and the planner polishes its best distinct
    few at full fidelity instead of its own guesses; `client` fans its starts out on Dask. Where the problem has
    no cheap model, the planner's own starts are used (logged). Where the cheap model is the high-fidelity one
    and the knots express the whole problem (`knots_cannot_express` is None: sensor designs of velocity-controlled
    vehicles in box regions, no minimum distance or keep-out disc), the polish is the global phase's own: its
    best optimum converged by SLSQP on the refined control grid (2K segments), re-checked at high fidelity, and
    the planner is never set up (no NLP is built; if SLSQP did not converge there, the planner polishes);
    `result.polish` says which polish ran, and why the planner's.

    Without the global phase, with `grow` and two or more actuators that may share a path
    (`oed.design.planner.one_actuator_problem`), and a planner that offers a `sibling`, one more start comes last: the
    problem with one actuator is optimized (its own multi-start) and every actuator starts on that design.
    k actuators on one path give M = k^2 M_1 (Psi_D lowered by 6 log k), so the planner descends from a design
    that is already that good instead of having to find it (`Guess.exact`).

    `only_start = k` runs start k alone (its report keeps the index k): the starts of one design fanned out
    as separate tasks give, together, what the whole multi-start gives.

    `on_start(plan, report)` is called after each start (e.g. to save it). When `should_stop()` turns true, no further
    start begins (in the global phase: no further local optimization; its best path so far, re-checked, is the result),
    the result marked interrupted; `Interrupted` if nothing finished. `progress(optimal, other, total)`: the counts.
    """
    search = _checked_search(problem, planner, search, is_set_up)
    timings: dict[str, float] = {}
    landscape, starts, polish = None, [], Polish("planner")
    if search is not None:
        try:
            landscape, starts, polish = _search_starts(problem, search, client, timings, should_stop)
        except PhaseStopped as stopped:  # the first Ctrl-C in the global phase: its best path so far is kept
            return _kept_from_phase(problem, stopped)
    if polish.by == "planner":
        timings.update(_set_up(problem, planner, is_set_up))
    if landscape is None:
        starts = _planner_starts(problem, planner, grow)
    planned = len(starts)
    starts, indices = _only(starts, only_start)
    calls = _Callbacks(on_start, should_stop, progress)
    reports, plans, interrupted = _run_starts(problem, planner, starts, indices, planned, calls, timings)
    best = _best(problem, plans, reports, interrupted)
    timings["pde"] = problem.stats["pde_seconds"]
    info = {"spread": _spread(plans, reports, len(starts))}
    if interrupted:
        log.warning(f"interrupted: keeping the best of {len(reports)} finished start(s)")
    return DesignResult(best, reports, timings, info, interrupted, given_paths(problem), landscape,
                        plan_error(problem, best), polish=polish if search is not None else None)


@dataclass(frozen=True)
class _Callbacks:
    """What the caller of `optimize` is told after each start and asked before the next (`optimize`)."""

    on_start: Callable[[Plan, StartReport], None] | None = None
    should_stop: Callable[[], bool] | None = None
    progress: Callable[[int, int, int], None] | None = None

    def stop(self) -> bool:
        return self.should_stop is not None and self.should_stop()


def _checked_search(problem: DesignProblem, planner: Planner, search: SearchOptions | None,
                    is_set_up: bool) -> SearchOptions | None:
    """The refusals before any work (the global phase's included), and the search to run: None where the
    planner solves its problem from no start."""
    planner.require_available("design.planner")
    if problem.robust is not None:
        raise InputError("design.robust", "a robust design runs through `oed run` / oed.optimize "
                         "(oed.design.robust.optimize); this command plans at theta^0 only")
    meet_tolerance_for(problem)  # a model with a tolerance chooses its mesh for the fleet's starts first
    if search is not None and not planner.descends_from_starts:
        log.info(f"global phase skipped: the planner ({type(planner).__name__}) solves its problem from no start")
        search = None
    if not is_set_up:  # refused before any work, the global phase's included
        planner.check_regions(problem)
    return search


def _only(starts: list["Start"], only_start: int | None) -> tuple[list["Start"], list[int]]:
    """The starts to run and their indices: all, or start `only_start` alone (keeping its index)."""
    if only_start is None:
        return starts, list(range(len(starts)))
    if not 0 <= only_start < len(starts):
        raise InputError("design.only_start", f"must be in [0, {len(starts) - 1}]: the planner makes "
                         f"{len(starts)} starts here, got {only_start}")
    return [starts[only_start]], [only_start]


def _run_starts(problem: DesignProblem, planner: Planner, starts: list["Start"], indices: list[int], planned: int,
                calls: _Callbacks, timings: dict) -> tuple[list[StartReport], list[Plan], bool]:
    """Each start planned in turn until `calls.stop()`: (reports, plans, whether interrupted)."""
    if calls.progress is not None:
        calls.progress(0, 0, len(starts))
    reports, plans, interrupted = [], [], False
    for k, start in zip(indices, starts):
        if calls.stop():
            interrupted = True
            break
        try:
            plan = _plan_start(problem, planner, start, calls.should_stop, timings)
        except Interrupted:  # stopped while planning the one-actuator problem
            interrupted = True
            break
        except SolverError as exc:
            if start.warm is not STACKED:
                raise
            log.warning(f"start {k + 1}/{planned} skipped: the one-actuator problem failed ({exc})")
            continue
        report = StartReport.of(k, plan, start.origin)
        reports.append(report)
        plans.append(plan)
        log.info(report.describe(planned, plan.criterion))
        if calls.on_start is not None:
            calls.on_start(plan, report)
        if calls.progress is not None:
            calls.progress(sum(p.optimal for p in plans), sum(not p.optimal for p in plans), len(starts))
    return reports, plans, calls.stop() or interrupted


def _set_up(problem: DesignProblem, planner: Planner, is_set_up: bool) -> dict[str, float]:
    """The planner set up (unless it is), and the seconds it took, by stage."""
    clock = time.perf_counter()
    if not is_set_up:
        planner.setup(problem)
    return {"setup": time.perf_counter() - clock, **{f"setup.{k}": v for k, v in planner.setup_timings.items()}}


def knots_cannot_express(problem: DesignProblem) -> str | None:
    """Why the global phase's knots (piecewise-constant velocities, per-axis speed bounds, box regions) do not
    express every constraint of the problem, or None when they do: then an optimum on the knots is admissible as it
    is and needs no NLP."""
    reason = velocity_controlled(problem)
    if reason:
        return reason
    for v in problem.designed:
        if not v.region.is_convex_box():
            return f"the region of {v.name} is not a box"
    used = [f for f, d in (("design.min_distance", problem.distances.sensors),
                           ("design.actuators.min_distance", problem.distances.actuators),
                           ("design.actuators.min_distance_to_sensors", problem.distances.actuator_sensor)) if d > 0]
    if used:
        return f"a minimum distance ({used[0]})"
    if problem.keep_out:
        return "keep-out discs (design.keep_out)"
    return None


def _kept_from_phase(problem: DesignProblem, stopped: PhaseStopped) -> DesignResult:
    """A run stopped in the global phase: its best path so far, re-checked at high fidelity, not optimal (no start
    file: design.json holds it)."""
    if stopped.best is None:
        raise Interrupted("interrupted in the global phase before any of its starts finished")
    why = f"interrupted after {stopped.finished} local optimizations: the best path so far, not polished"
    plan = as_found(problem, AsFound(knots_guess(*stopped.best[1:]), False, 0, why))
    report = StartReport.of(0, plan, f"the global phase's best path when interrupted (cheap Psi {stopped.best[0]:.5g})")
    return DesignResult(plan, [report], {"pde": problem.stats["pde_seconds"]}, {"spread": _spread([plan], [report], 1)},
                        True, given_paths(problem), None, plan_error(problem, plan))


def _search_starts(problem: DesignProblem, search: SearchOptions, client, timings: dict, should_stop=None):
    """The global phase's landscape, its best distinct optima as starts (None, [] without a cheap model), and the
    polish they need: by the planner, or (an exact cheap model whose knots express the problem) by the global
    phase's refined optimum itself."""
    clock = time.perf_counter()
    phase = global_phase(problem, search, client=client, should_stop=should_stop)
    timings["global_phase"] = time.perf_counter() - clock
    if phase is None:
        return None, [], Polish("planner")
    optima = phase.landscape.optima
    fine = phase.refined_report
    why_not = knots_cannot_express(problem) if phase.exact else "the cheap model is not the high-fidelity one"
    if why_not is None and not fine.converged:
        why_not = f"SLSQP did not converge on the refined grid ({fine.message})"
    if why_not is None:
        polish = Polish("global phase", method="SLSQP on the path knots of the exact model", segments=fine.segments,
                        iterations=fine.iterations, converged=fine.converged, message=fine.message)
        log.info(f"polish: the best optimum converged on {fine.segments} segments (SLSQP, {fine.iterations} "
                 f"iterations: {fine.message}); the cheap model is the high-fidelity one and the knots express "
                 "the whole problem, so no NLP is built")
        starts = [Start(AsFound(phase.refined, fine.converged, fine.iterations, fine.message),
                        f"global optimum 1 converged on {fine.segments} segments, re-checked")]
        # the next distinct optima as found, for the record (the first is the refined one's coarser self)
        starts += [Start(AsFound(g, o.converged), f"global optimum {j + 1} as found, re-checked")
                   for j, (g, o) in enumerate(zip(phase.guesses, optima)) if j > 0]
        return phase.landscape, starts, polish
    starts = [Start(g, f"global optimum {j + 1}, cheap Psi {o.psi:.5g}") for j, (g, o) in enumerate(zip(phase.guesses, optima))]
    if phase.exact:  # the optima themselves are candidates too: the planner's own model may lead it away
        starts += [Start(AsFound(g, o.converged), f"global optimum {j + 1} as found, re-checked")
                   for j, (g, o) in enumerate(zip(phase.guesses, optima))]
    return phase.landscape, starts, Polish("planner", why_not)


def _planner_starts(problem: DesignProblem, planner: Planner, grow: bool) -> list[Start]:
    """The planner's own guesses, and the stacked one-actuator start last where it applies."""
    starts = [Start(g) for g in planner.initial_guesses()]
    single = one_actuator_problem(problem) if grow else None
    if single is not None and planner.sibling() is not None:
        starts.append(Start(STACKED, "one actuator, stacked"))  # made when its turn comes
    return starts


@dataclass(frozen=True)
class AsFound:
    """A global-phase optimum taken as it is (re-checked at high fidelity), not planned from."""

    guess: object  # `oed.design.planner.Guess`
    converged: bool
    iterations: int = 0  # of the SLSQP run that ended on it (0: not recorded)
    message: str = ""  # SLSQP's last word


def as_found(problem: DesignProblem, found: AsFound) -> Plan:
    """The plan of a global-phase optimum of an exact cheap model (sensor designs), re-checked at high fidelity:
    optimal when the cheap model's SLSQP converged on it (a local optimum of the problem on that control grid)."""
    guess = found.guess
    positions = np.array(guess.states)
    check = problem.recheck(Trajectories(guess.times, positions))
    status = "Solve_Succeeded" if found.converged else f"global phase: not converged ({found.message or 'SLSQP'})"
    return Plan(window=problem.window, times=guess.times, names=problem.names,
                roles=tuple(v.role for v in problem.designed), states=tuple(guess.states),
                controls=tuple(guess.controls), positions=positions, theta=problem.theta,
                criterion=problem.criterion.name, status=status, optimal=found.converged, iterations=found.iterations,
                fim_model=check.fim, fim_hifi=check.fim, criteria_model=check.criteria, criteria_hifi=check.criteria,
                timings={"hifi_check": check.seconds}, as_found=True)


def _plan_start(problem: DesignProblem, planner: Planner, start: Start, should_stop, timings: dict) -> Plan:
    """One start planned over the problem's window; its timings added to `timings`."""
    if isinstance(start.warm, AsFound):
        return as_found(problem, start.warm)
    warm = start.warm
    if warm is STACKED:
        warm = _stacked_start(problem, one_actuator_problem(problem), planner.sibling(), should_stop, timings)
    plan = planner.make_step(problem.theta, problem.window, None, problem.prior_fim, warm)
    if should_stop is not None:
        should_stop()  # an `oed.io.interrupt.StopRequest` raises here after a second Ctrl-C the solver swallowed
    for key, value in plan.timings.items():
        timings[key] = timings.get(key, 0.0) + value
    return plan


def _best(problem: DesignProblem, plans: list[Plan], reports: list[StartReport], interrupted: bool) -> Plan:
    """The best optimal plan by its criterion at high fidelity; when interrupted, the best finished one."""
    optimal = [p for p in plans if p.optimal]
    if optimal:
        return min(optimal, key=lambda p: p.value_hifi)
    if interrupted and plans:  # keep the best finished start, marked as not optimal
        return min(plans, key=lambda p: p.value_hifi)
    if interrupted:
        raise Interrupted("interrupted before any start finished")
    statuses = ", ".join(sorted({r.status for r in reports}))
    constrained = [f for f, used in (("design.min_distance", problem.distances.sensors > 0),
                                     ("design.actuators.min_distance", problem.distances.actuators > 0),
                                     ("design.actuators.min_distance_to_sensors",
                                      problem.distances.actuator_sensor > 0),
                                     ("design.keep_out", bool(problem.keep_out))) if used]
    if statuses == "Infeasible_Problem_Detected" and constrained:
        raise InputError(" / ".join(constrained), f"the solver finds no admissible trajectories from any of the "
                         f"{len(reports)} starts: most likely the vehicles cannot keep these constraints in the "
                         f"region")
    raise SolverError(f"no start of {len(reports)} reached a locally optimal solution (statuses: {statuses})")


def _spread(plans: list[Plan], reports: list[StartReport], planned: int) -> dict:
    values = [r.criterion_hifi for r in reports if r.optimal and r.criterion_hifi is not None]
    optima = distinct_optima([p for p in plans if p.optimal and math.isfinite(p.value_hifi)])
    return {"best": min(values) if values else None, "worst": max(values) if values else None,
            "optimal_starts": len(values), "starts": len(reports), "planned_starts": planned,
            "distinct_optima": len(optima), "optima": [round(p.value_hifi, 6) for p in optima]}


def _stacked_start(problem: DesignProblem, single: DesignProblem, sub_planner: Planner,
                   should_stop: Callable[[], bool] | None, timings: dict):
    """The one-actuator problem optimized, its design stacked into a start for `problem`."""
    clock = time.perf_counter()
    try:
        sub = optimize(single, sub_planner, should_stop=should_stop, grow=False)
    finally:
        timings["one_actuator"] = timings.get("one_actuator", 0.0) + time.perf_counter() - clock
    if sub.interrupted:
        raise Interrupted("interrupted while planning the one-actuator problem")
    log.info(f"one actuator: Psi_{sub.plan.criterion} {_fmt(sub.plan.value_hifi)} at high fidelity; the last start "
             f"puts every actuator on its path")
    return stacked_guess(problem, sub.plan)


def distinct_optima(plans: list[Plan], psi_tolerance: float = 1e-4, path_tolerance: float = 0.02) -> list[Plan]:
    """The distinct local optima among plans, best first: two plans are the same optimum when their Psi at high
    fidelity agree within `psi_tolerance` (relative, at least absolute) and their paths within `path_tolerance`
    at 201 times of the window, up to a relabelling of vehicles of the same role (interchangeable actuators):
    `oed.design.landscape.group_optima`."""
    if not plans:
        return []
    t = np.linspace(plans[0].window.t0, plans[0].window.tf, 201)  # the plans of one design share its window
    paths = [np.array([p.path(n).position(t) for n in p.names]) for p in plans]
    groups = group_optima([p.value_hifi for p in plans], paths, plans[0].roles, psi_tolerance, path_tolerance,
                          relative=True)
    return [plans[g[0]] for g in groups]


def given_paths(problem: DesignProblem) -> dict:
    out: dict = {}
    for v in problem.vehicles:
        if not v.designed:
            out.setdefault(f"{v.role}s", {})[v.name] = {"times": v.path.times.tolist(), "points": v.path.points.tolist()}
    return out
