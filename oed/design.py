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
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Callable

import numpy as np

from oed import storage
from oed.errors import InputError, Interrupted, SolverError
from oed.planner import Plan, Planner, one_actuator_problem, stacked_guess
from oed.problem import DesignProblem

log = logging.getLogger("oed")

STACKED = object()  # the placeholder of the start made from the one-actuator design (`optimize`)


@dataclass
class DesignResult:
    """The outcome of a design run: the best plan, every start's report, timings and details."""

    plan: Plan
    starts: list[dict] = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    interrupted: bool = False
    given: dict = field(default_factory=dict)  # paths of the vehicles that were not designed, for plots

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
        return {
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
            "starts": self.starts,
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
            "info": {**plan.info, **self.info},
        }

    def save(self, folder: str | FilePath, stem: str = "design") -> dict[str, FilePath]:
        """design.json and design.npz in `folder`, written atomically together (`oed.storage.write_group`)."""
        folder = FilePath(folder)
        plan = self.plan
        _, arrays = plan.to_record()
        arrays["fim_nlp"] = arrays.pop("fim_model")  # design.npz's name of it
        arrays.update(names=np.array(plan.names), roles=np.array(plan.roles))
        if len({s.shape for s in plan.states}) == 1 and plan.states:  # one vehicle type: the old layout too
            arrays["states"] = np.array(plan.states)
            arrays["controls"] = np.array(plan.controls)
        paths = {"json": folder / f"{stem}.json", "npz": folder / f"{stem}.npz"}
        # one group: a failed write leaves neither file of this result (nor half of one)
        storage.write_group({paths["json"]: storage.json_bytes(self.to_dict()),
                             paths["npz"]: storage.npz_bytes(**arrays)})
        return paths


def load_result(folder: str | FilePath, stem: str = "design") -> DesignResult:
    """A result saved by `DesignResult.save` (e.g. by `oed run`), with its arrays."""
    import json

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
    return DesignResult(plan, data.get("starts", []), data.get("timings", {}), data.get("info", {}),
                        data.get("interrupted", False), data.get("given", {}))


def start_report(k: int, plan: Plan) -> dict:
    return {"start": k, "status": plan.status, "optimal": plan.optimal, "iterations": plan.iterations,
            "criterion_nlp": plan.criteria_model.get(plan.criterion),
            "criterion_hifi": plan.criteria_hifi.get(plan.criterion),
            "solver_seconds": round(sum(plan.timings.get(k, 0.0) for k in ("ipopt", "solver")), 3),
            "shared_trajectories": [[a, b] for a, b, _ in plan.coinciding()]}


def optimize(problem: DesignProblem, planner: Planner, *, on_start: Callable[[Plan, dict], None] | None = None,
             should_stop: Callable[[], bool] | None = None, is_set_up: bool = False,
             progress: Callable[[int, int, int], None] | None = None, grow: bool = True,
             only_start: int | None = None) -> DesignResult:
    """Every starting point of the planner solved over the problem's window; the best optimal plan kept.

    With `grow` and two or more actuators that may share a path (`oed.planner.one_actuator_problem`), and a
    planner that offers a `sibling`, one more start comes last: the problem with one actuator is optimized
    (its own multi-start) and every actuator starts on that design. k actuators on one path give
    M = k^2 M_1 (Psi_D lowered by 6 log k), so the planner descends from a design that is already that good
    instead of having to find it (`Guess.exact`).

    `only_start = k` runs start k alone (its report keeps the index k): the starts of one design fanned out
    as separate tasks give, together, what the whole multi-start gives.

    `on_start(plan, report)` is called after each start (e.g. to save it). When
    `should_stop()` turns true, no further start begins; the result is then
    marked interrupted. Raises `Interrupted` if no start finished.
    `progress(optimal, other, total)` is told the counts of finished starts.
    """
    planner.require_available("design.planner")
    clock = time.perf_counter()
    if not is_set_up:
        planner.setup(problem)
    setup_seconds = time.perf_counter() - clock
    guesses = list(planner.initial_guesses())
    single = one_actuator_problem(problem) if grow else None
    sub_planner = planner.sibling() if single is not None else None
    if sub_planner is not None:
        guesses.append(STACKED)  # the last start: the one-actuator design, stacked (made when its turn comes)
    indices, planned = list(range(len(guesses))), len(guesses)
    if only_start is not None:
        if not 0 <= only_start < len(guesses):
            raise InputError("design.only_start", f"must be in [0, {len(guesses) - 1}]: the planner makes "
                             f"{len(guesses)} starts here, got {only_start}")
        guesses, indices = [guesses[only_start]], [only_start]
    if progress is not None:
        progress(0, 0, len(guesses))
    best, reports, interrupted, plans = None, [], False, []
    timings: dict[str, float] = {"setup": setup_seconds, **{f"setup.{k}": v for k, v in planner.setup_timings.items()}}
    for k, warm in zip(indices, guesses):
        if should_stop is not None and should_stop():
            interrupted = True
            break
        grown = warm is STACKED
        if grown:
            try:
                warm = _stacked_start(problem, single, sub_planner, should_stop, timings)
            except Interrupted:  # stopped while planning the one-actuator problem
                interrupted = True
                break
            except SolverError as exc:
                log.warning(f"start {k + 1}/{planned} skipped: the one-actuator problem failed ({exc})")
                continue
        plan = planner.make_step(problem.theta, problem.window, None, problem.prior_fim, warm)
        if should_stop is not None:
            should_stop()  # an `oed.interrupt.StopRequest` raises here after a second Ctrl-C the solver swallowed
        for key, value in plan.timings.items():
            timings[key] = timings.get(key, 0.0) + value
        report = start_report(k, plan)
        if grown:
            report["from"] = "one actuator, stacked"
        reports.append(report)
        plans.append(plan)
        shared = "".join(f", {a} = {b}" for a, b in report["shared_trajectories"])
        log.info(f"start {k + 1}/{planned}: {plan.status}, {plan.iterations} iterations, "
                 f"Psi_{plan.criterion}: model {_fmt(report['criterion_nlp'])}, "
                 f"high fidelity {_fmt(report['criterion_hifi'])}{shared}")
        if on_start is not None:
            on_start(plan, report)
        if progress is not None:
            progress(sum(p.optimal for p in plans), sum(not p.optimal for p in plans), len(guesses))
        if plan.optimal and (best is None or plan.value_hifi < best.value_hifi):
            best = plan
    if should_stop is not None and should_stop():
        interrupted = True
    if best is None and interrupted and plans:  # keep the best finished start, marked as not optimal
        best = min(plans, key=lambda p: p.value_hifi)
    if best is None:
        if interrupted:
            raise Interrupted("interrupted before any start finished")
        statuses = ", ".join(sorted({r["status"] for r in reports}))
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
    values = [r["criterion_hifi"] for r in reports if r["optimal"] and r["criterion_hifi"] is not None]
    timings["pde"] = problem.stats["pde_seconds"]
    optima = distinct_optima([p for p in plans if p.optimal and math.isfinite(p.value_hifi)])
    info = {"spread": {"best": min(values) if values else None, "worst": max(values) if values else None,
                       "optimal_starts": len(values), "starts": len(reports), "planned_starts": len(guesses),
                       "distinct_optima": len(optima), "optima": [round(p.value_hifi, 6) for p in optima]}}
    if interrupted:
        log.warning(f"interrupted: keeping the best of the {len(reports)} finished start(s)")
    return DesignResult(best, reports, timings, info, interrupted, given_paths(problem))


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
    at every time, up to a relabelling of vehicles of the same role (interchangeable actuators)."""
    from itertools import permutations

    def same(a: Plan, b: Plan) -> bool:
        if abs(a.value_hifi - b.value_hifi) > psi_tolerance * max(1.0, abs(b.value_hifi)):
            return False
        t = np.linspace(a.window.t0, a.window.tf, 201)
        pa = np.array([a.path(n).position(t) for n in a.names])
        pb = np.array([b.path(n).position(t) for n in b.names])
        for role in set(a.roles):
            idx = [j for j, r in enumerate(a.roles) if r == role]
            if not any(np.abs(pa[idx] - pb[list(perm)]).max() <= path_tolerance for perm in permutations(idx)):
                return False
        return True

    kept: list[Plan] = []
    for plan in sorted(plans, key=lambda p: p.value_hifi):
        if not any(same(plan, other) for other in kept):
            kept.append(plan)
    return kept


def given_paths(problem: DesignProblem) -> dict:
    out: dict = {}
    for v in problem.vehicles:
        if not v.designed:
            out.setdefault(f"{v.role}s", {})[v.name] = {"times": v.path.times.tolist(), "points": v.path.points.tolist()}
    return out


def _fmt(value) -> str:
    return "n/a" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.5g}"
