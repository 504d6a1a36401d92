"""One-shot design: every starting point of a planner solved, the best kept, the result saved.

`optimize(problem, planner)` is the multi-start driver behind `oed run`: it
sets the planner up once, calls `make_step` from each of its
`initial_guesses()` over the problem's window, and returns a `DesignResult`
with the best optimal plan by its criterion at high fidelity, a report of
every start, the time split and the planner's details. It stops between
starts when `should_stop()` says so (Ctrl-C), keeping what finished.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Callable

import numpy as np

from oed.certificate import Certificate
from oed.core.fim_error import FIMError, meet_tolerance_for, plan_error
from oed.core.problem import DesignProblem, Trajectories
from oed.design.landscape import group_optima
from oed.design.planner import Plan, Planner, one_actuator_problem, stacked_guess
from oed.design.search import Landscape, SearchOptions, global_phase
from oed.design.search_models import velocity_controlled
from oed.errors import InputError, Interrupted, SolverError
from oed.io import storage

log = logging.getLogger("oed")

STACKED = object()  # the placeholder of the start made from the one-actuator design (`optimize`)


@dataclass
class DesignResult:
    """The outcome of a design run: the best plan, every start's report, timings and details."""

    plan: Plan
    starts: list["StartReport"] = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    interrupted: bool = False
    given: dict = field(default_factory=dict)  # paths of the vehicles that were not designed, for plots
    landscape: Landscape | None = None  # what the global phase found (`oed.design.search`), if it ran
    error: FIMError | None = None  # the estimated error of the plan's high-fidelity FIM and criteria
    certificate: Certificate | None = None  # the lower bound beside the design (`oed.certify`), if asked for
    robust: dict | None = None  # [design.robust]: the design and the nominal one scored on the samples (oed.design.robust)

    # the plan's main fields, for convenience
    @property
    def criterion(self) -> str:
        return self.plan.criterion

    @property
    def status(self) -> str:
        return self.plan.status

    @property
    def optimal(self) -> bool:
        return self.plan.optimal

    @property
    def criteria_hifi(self) -> dict:
        return self.plan.criteria_hifi

    @property
    def criteria_nlp(self) -> dict:
        return self.plan.criteria_model

    @property
    def value_hifi(self) -> float:
        return self.plan.value_hifi

    def positions_of(self, role: str) -> dict[str, np.ndarray]:
        return {n: self.plan.positions[j] for j, (n, r) in enumerate(zip(self.plan.names, self.plan.roles)) if r == role}

    def to_dict(self) -> dict:
        plan = self.plan
        trajectories = {"times": plan.times.tolist(),
                        "sensors": {n: p.tolist() for n, p in self.positions_of("sensor").items()}}
        actuators = {n: p.tolist() for n, p in self.positions_of("actuator").items()}
        if actuators:
            trajectories["actuators"] = actuators
        out = {
            "criterion": plan.criterion,
            "status": plan.status,
            "optimal": plan.optimal,
            "iterations": plan.iterations,
            "interrupted": self.interrupted,
            "window": [plan.window.t0, plan.window.tf],
            "theta": plan.theta.tolist(),
            "criteria_hifi": plan.criteria_hifi,
            "criteria_nlp": plan.criteria_model,
            "projected_gradient_norm": plan.info.get("projected_gradient_norm"),
            "fim_hifi": plan.fim_hifi.tolist(),
            "fim_nlp": plan.fim_model.tolist(),
            "trajectories": trajectories,
            "given": self.given,
            "shared_trajectories": [{"vehicles": [a, b], "sensors": [a, b], "max_gap": gap}
                                    for a, b, gap in plan.coinciding()],
            "starts": [r.to_dict() for r in self.starts],
            "landscape": None if self.landscape is None else self.landscape.to_dict(),
            "error": None if self.error is None else self.error.to_dict(),
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
            "info": {**plan.info, **self.info},
        }
        if self.certificate is not None:
            out["certificate"] = self.certificate.to_dict()
        if self.robust is not None:
            out["robust"] = self.robust
        return out

    def save(self, folder: str | FilePath, stem: str = "design") -> dict[str, FilePath]:
        """design.json and design.npz in `folder`, written atomically together (`oed.io.storage.write_group`)."""
        folder = FilePath(folder)
        plan = self.plan
        _, arrays = plan.to_record()
        arrays["fim_nlp"] = arrays.pop("fim_model")  # design.npz's name of it
        arrays.update(names=np.array(plan.names), roles=np.array(plan.roles))
        if len({s.shape for s in plan.states}) == 1 and plan.states:  # one vehicle type: the old layout too
            arrays["states"] = np.array(plan.states)
            arrays["controls"] = np.array(plan.controls)
        if self.certificate is not None:
            arrays.update(self.certificate.arrays())
        paths = {"json": folder / f"{stem}.json", "npz": folder / f"{stem}.npz"}
        # one group: a failed write leaves neither file of this result (nor half of one)
        storage.write_group({paths["json"]: storage.json_bytes(self.to_dict()),
                             paths["npz"]: storage.npz_bytes(**arrays)})
        return paths


def load_result(folder: str | FilePath, stem: str = "design") -> DesignResult:
    """A result saved by `DesignResult.save` (e.g. by `oed run`), with its arrays."""
    folder = FilePath(folder)
    try:
        data = json.loads((folder / f"{stem}.json").read_text())
        arrays = np.load(folder / f"{stem}.npz")
    except (OSError, ValueError) as exc:
        raise InputError(str(folder), f"no readable result there ({exc})") from None
    meta = {"window": data["window"], "names": [str(n) for n in arrays["names"]],
            "roles": [str(r) for r in arrays["roles"]], "criterion": data["criterion"], "status": data["status"],
            "optimal": data["optimal"], "iterations": data["iterations"], "criteria_model": data["criteria_nlp"],
            "criteria_hifi": data["criteria_hifi"]}
    plan = Plan.from_record(meta, {**arrays, "fim_model": arrays["fim_nlp"]})
    landscape = data.get("landscape")
    error = data.get("error")
    certificate = None
    if data.get("certificate") is not None:
        certificate = Certificate.from_dict(data["certificate"], arrays)
    return DesignResult(plan, [StartReport.from_dict(r) for r in data.get("starts", [])], data.get("timings", {}),
                        data.get("info", {}), data.get("interrupted", False), data.get("given", {}),
                        None if landscape is None else Landscape.from_dict(landscape),
                        error=None if error is None else FIMError.from_dict(error), certificate=certificate,
                        robust=data.get("robust"))


@dataclass(frozen=True)
class StartReport:
    """One start of a multi-start: the solver's word and the criterion in the planner's model and at high fidelity."""

    start: int
    status: str
    optimal: bool
    iterations: int
    criterion_nlp: float | None
    criterion_hifi: float | None
    solver_seconds: float
    shared_trajectories: tuple[tuple[str, str], ...] = ()
    origin: str = ""  # where the start came from beyond the planner's own guesses (e.g. the global phase)

    @classmethod
    def of(cls, k: int, plan: Plan, origin: str = "") -> "StartReport":
        return cls(k, plan.status, plan.optimal, plan.iterations, plan.criteria_model.get(plan.criterion),
                   plan.criteria_hifi.get(plan.criterion),
                   round(sum(plan.timings.get(key, 0.0) for key in ("ipopt", "solver")), 3),
                   tuple((a, b) for a, b, _ in plan.coinciding()), origin)

    def describe(self, planned: int, criterion: str) -> str:
        shared = "".join(f", {a} = {b}" for a, b in self.shared_trajectories)
        origin = f" [{self.origin}]" if self.origin else ""
        return (f"start {self.start + 1}/{planned}{origin}: {self.status}, {self.iterations} iterations, "
                f"Psi_{criterion}: model {_fmt(self.criterion_nlp)}, high fidelity {_fmt(self.criterion_hifi)}{shared}")

    def to_dict(self) -> dict:
        out = {"start": self.start, "status": self.status, "optimal": self.optimal, "iterations": self.iterations,
               "criterion_nlp": self.criterion_nlp, "criterion_hifi": self.criterion_hifi,
               "solver_seconds": self.solver_seconds, "shared_trajectories": [list(p) for p in self.shared_trajectories]}
        if self.origin:
            out["from"] = self.origin
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "StartReport":
        return cls(int(data["start"]), data["status"], bool(data["optimal"]), int(data["iterations"]),
                   data.get("criterion_nlp"), data.get("criterion_hifi"), float(data.get("solver_seconds", 0.0)),
                   tuple(tuple(p) for p in data.get("shared_trajectories", ())), data.get("from", ""))


@dataclass(frozen=True)
class Start:
    """A start to plan from: the planner's `warm` argument (None, a Guess, or `STACKED`) and where it came from."""

    warm: object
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
    `result.info["polish"]` says which polish ran, and why the planner's.

    Without the global phase, with `grow` and two or more actuators that may share a path
    (`oed.design.planner.one_actuator_problem`), and a planner that offers a `sibling`, one more start comes last: the
    problem with one actuator is optimized (its own multi-start) and every actuator starts on that design.
    k actuators on one path give M = k^2 M_1 (Psi_D lowered by 6 log k), so the planner descends from a design
    that is already that good instead of having to find it (`Guess.exact`).

    `only_start = k` runs start k alone (its report keeps the index k): the starts of one design fanned out
    as separate tasks give, together, what the whole multi-start gives.

    `on_start(plan, report)` is called after each start (e.g. to save it). When
    `should_stop()` turns true, no further start begins; the result is then
    marked interrupted. Raises `Interrupted` if no start finished.
    `progress(optimal, other, total)` is told the counts of finished starts.
    """
    planner.require_available("design.planner")
    if problem.robust is not None:
        raise InputError("design.robust", "a robust design runs through `oed run` / oed.optimize "
                         "(oed.design.robust.optimize); this command plans at theta^0 only")
    meet_tolerance_for(problem)  # a model with a tolerance chooses its mesh for the fleet's starts first
    timings: dict[str, float] = {}
    if search is not None and not planner.descends_from_starts:
        log.info(f"global phase skipped: the planner ({type(planner).__name__}) solves its problem from no start")
        search = None
    if not is_set_up:  # refused before any work, the global phase's included
        planner.check_regions(problem)
    landscape, starts, polish = None, [], {"by": "planner"}
    if search is not None:
        landscape, starts, polish = _search_starts(problem, search, client, timings)
    if polish["by"] == "planner":
        timings.update(_set_up(problem, planner, is_set_up))
    if landscape is None:
        starts = _planner_starts(problem, planner, grow)
    indices, planned = list(range(len(starts))), len(starts)
    if only_start is not None:
        if not 0 <= only_start < len(starts):
            raise InputError("design.only_start", f"must be in [0, {len(starts) - 1}]: the planner makes "
                             f"{len(starts)} starts here, got {only_start}")
        starts, indices = [starts[only_start]], [only_start]
    if progress is not None:
        progress(0, 0, len(starts))
    reports, plans, interrupted = [], [], False
    for k, start in zip(indices, starts):
        if should_stop is not None and should_stop():
            interrupted = True
            break
        try:
            plan = _plan_start(problem, planner, start, should_stop, timings)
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
        if on_start is not None:
            on_start(plan, report)
        if progress is not None:
            progress(sum(p.optimal for p in plans), sum(not p.optimal for p in plans), len(starts))
    if should_stop is not None and should_stop():
        interrupted = True
    best = _best(problem, plans, reports, interrupted)
    timings["pde"] = problem.stats["pde_seconds"]
    info = {"spread": _spread(plans, reports, len(starts))}
    if search is not None:
        info["polish"] = polish
    if interrupted:
        log.warning(f"interrupted: keeping the best of {len(reports)} finished start(s)")
    return DesignResult(best, reports, timings, info, interrupted, given_paths(problem), landscape,
                        plan_error(problem, best))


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


def _search_starts(problem: DesignProblem, search: SearchOptions, client, timings: dict):
    """The global phase's landscape, its best distinct optima as starts (None, [] without a cheap model), and the
    polish they need: by the planner, or (an exact cheap model whose knots express the problem) by the global
    phase's refined optimum itself."""
    clock = time.perf_counter()
    phase = global_phase(problem, search, client=client)
    timings["global_phase"] = time.perf_counter() - clock
    if phase is None:
        return None, [], {"by": "planner"}
    optima = phase.landscape.optima
    why_not = knots_cannot_express(problem) if phase.exact else "the cheap model is not the high-fidelity one"
    if why_not is None and not phase.refined_report.get("converged", False):
        why_not = (f"SLSQP did not converge on the refined grid "
                   f"({phase.refined_report.get('message', 'no refined optimum')})")
    if why_not is None:
        fine = phase.refined_report
        polish = {"by": "global phase", "nlp_built": False, "method": "SLSQP on the path knots of the exact model",
                  "segments": fine["segments"], "iterations": fine["iterations"], "converged": fine["converged"],
                  "message": fine["message"]}
        log.info(f"polish: the best optimum converged on {fine['segments']} segments (SLSQP, {fine['iterations']} "
                 f"iterations: {fine['message']}); the cheap model is the high-fidelity one and the knots express "
                 "the whole problem, so no NLP is built")
        starts = [Start(AsFound(phase.refined, fine["converged"], fine["iterations"], fine["message"]),
                        f"global optimum 1 converged on {fine['segments']} segments, re-checked")]
        # the next distinct optima as found, for the record (the first is the refined one's coarser self)
        starts += [Start(AsFound(g, o.converged), f"global optimum {j + 1} as found, re-checked")
                   for j, (g, o) in enumerate(zip(phase.guesses, optima)) if j > 0]
        return phase.landscape, starts, polish
    starts = [Start(g, f"global optimum {j + 1}, cheap Psi {o.psi:.5g}") for j, (g, o) in enumerate(zip(phase.guesses, optima))]
    if phase.exact:  # the optima themselves are candidates too: the planner's own model may lead it away
        starts += [Start(AsFound(g, o.converged), f"global optimum {j + 1} as found, re-checked")
                   for j, (g, o) in enumerate(zip(phase.guesses, optima))]
    return phase.landscape, starts, {"by": "planner", "why": why_not}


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
                timings={"hifi_check": check.seconds}, info={"as_found": "the global phase's optimum (SLSQP on the "
                                                             "knots of the exact cheap model), not re-planned"})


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


def _fmt(value) -> str:
    return "n/a" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.5g}"
