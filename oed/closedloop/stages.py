"""The stages of the online loop (section 5.2, Fig. 1), each a small object with one `step`, in the manner of
do-mpc's simulator, estimator and controller:

    measure   `Measuring.step(t0, t1, plan)`        the true system sampled along the plan the vehicles follow
    estimate  `Estimating.step(data, segment)`      theta from all data so far; its PDE solve goes to the planner
    re-plan   `Replanning.step(request, segment)`   the rest of the horizon for theta, from where the vehicles
                                                    will be, with the information so far as prior

and the plans the vehicles follow (`Schedule`). The loop (`oed.closedloop.loop.Loop`) runs them in turn. Each
step writes what it did into the segment's record (`oed.closedloop.records.Segment`): its seconds by stage,
its PDE solves, its solver's word. The estimator's last PDE solve at theta_hat is the planner's (put into the
design problem's cache: one solve per estimate, not two). A failed estimate keeps the previous one, a failed
re-plan the previous plan; both are noted in the segment.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from oed.closedloop.basin import BasinRule, problem_from
from oed.closedloop.estimator import Estimate, Estimator
from oed.closedloop.measurements import Measurements, sample_information
from oed.closedloop.records import EstimateRecord, PlanRecord, Segment
from oed.closedloop.robust_replan import RobustReplanning, describe as describe_robust
from oed.closedloop.simulator import Simulator
from oed.closedloop.strategy import TIME_TOLERANCE
from oed.core.fim import fisher_information
from oed.core.fleet import Sensor
from oed.core.geometry import Window
from oed.errors import SolverError

if TYPE_CHECKING:
    from oed.core.problem import DesignProblem
    from oed.design.planner import Plan, Planner
    from oed.design.search import SearchOptions

log = logging.getLogger("oed")

__all__ = ["Estimating", "Measuring", "Replan", "Replanning", "Schedule", "information_so_far", "planning_sensors",
           "sampling_sensors"]


class Schedule:
    """The plans made so far and when each acts: (acts from, plan index, made at), in the order adopted."""

    def __init__(self, plans: Sequence["Plan"] = (), acting: Sequence[tuple[float, int, float]] = (),
                 last_made: int | None = None):
        self.plans: list[Plan] = list(plans)
        self.acting: list[tuple[float, int, float]] = [(float(a), int(i), float(m)) for a, i, m in acting]
        self.last_made: Plan | None = None if last_made is None else self.plans[last_made]

    def adopt(self, plan: "Plan", begins: float, made_at: float) -> None:
        self.plans.append(plan)
        self.acting.append((begins, len(self.plans) - 1, made_at))
        self.last_made = plan

    def active(self, t: float) -> "Plan":
        """The plan the vehicles follow from t on: the latest one acting by t."""
        acting = [i for begins, i, _ in self.acting if begins <= t + TIME_TOLERANCE]
        return self.plans[acting[-1]]

    def made_at(self, plan: "Plan") -> float:
        return next(made for _, i, made in self.acting if self.plans[i] is plan)

    def warm_from(self, active: "Plan") -> "Plan":
        """The plan a re-plan starts from: the last one made (adopted), else the active one."""
        return self.last_made if self.last_made is not None else active


def sampling_sensors(problem: "DesignProblem", plan: "Plan", sigmas: Sequence[float]) -> list[Sensor]:
    """The fleet along `plan` with the sensors' own sigmas: what the true system is measured with."""
    sensors, _ = problem.fleet_along(plan.trajectories)
    return [Sensor(s.path, sigma, s.name) for s, sigma in zip(sensors, sigmas)]


def planning_sensors(problem: "DesignProblem", plan: "Plan") -> list[Sensor]:
    """The fleet along `plan` with the planning sigmas (sigma times `OnlineSettings.planning_scale`,
    sqrt(dt)): eq. 8 counts samples."""
    return problem.fleet_along(plan.trajectories)[0]


def information_so_far(estimate: Estimate | None, data: Measurements, theta: np.ndarray, solution) -> np.ndarray:
    """The FIM of all samples so far at theta (the next plan's prior): the estimator's own J^T J when its
    last estimate is at theta and saw every sample, else `sample_information` of them at `solution`."""
    if (estimate is not None and estimate.information is not None and estimate.n_data == len(data)
            and np.array_equal(estimate.theta_hat, theta)):
        return estimate.information
    return sample_information(solution, data)


@dataclass
class Measuring:
    """The true system's stage: samples along the plan the vehicles follow, with the sensors' own sigmas."""

    simulator: Simulator
    problem: "DesignProblem"
    sigmas: tuple[float, ...]

    def step(self, t0: float, t1: float, plan: "Plan") -> Measurements:
        return self.simulator.make_step(t0, t1, sampling_sensors(self.problem, plan, self.sigmas))


@dataclass
class Estimating:
    """The estimator's stage (step 3 of section 5.2): theta from all data so far; `given` samples were given
    to the estimator already. Its solve at theta_hat goes into the design problem's cache, for the planner."""

    estimator: Estimator
    problem: "DesignProblem"
    given: int = 0

    def step(self, data: Measurements, segment: Segment) -> Estimate:
        clock = time.perf_counter()
        estimate = self.estimator.make_step(data.after(self.given))
        wall = time.perf_counter() - clock
        self.given = len(data)
        if estimate.solution is not None:
            self.problem.remember(estimate.solution)  # one solve at theta_hat serves estimator and planner
        segment.seconds.update(estimate=round(wall, 4), pde=round(estimate.pde_seconds, 4),
                               least_squares=round(wall - estimate.pde_seconds, 4))
        segment.pde_solves["estimator"] = estimate.solves
        segment.estimate = EstimateRecord.of(estimate)
        if not estimate.success:
            segment.notes.append(f"t = {segment.t:g}: the estimate failed ({estimate.status}: {estimate.message}); "
                                 f"keeping theta_hat = {_fmt(estimate.theta_hat)}")
        return estimate


@dataclass(frozen=True)
class Replan:
    """What a re-plan at `made_at` (boundary `index`) starts from: the theta it plans for, the window
    [begins, tf], the plan the vehicles follow (`active`, made at `active_made_at`) and the one to start from (`warm`), the data so far
    and the last estimate (its information is the prior), and the estimate the last global phase ran at."""

    index: int  # t is boundaries[index]
    made_at: float
    begins: float
    horizon: float
    theta: np.ndarray
    active: "Plan"
    active_made_at: float
    warm: "Plan"
    data: Measurements
    estimate: Estimate | None
    last_global: np.ndarray | None


@dataclass
class Replanning:
    """The planner's stage (step 1 of section 5.2 again): the rest of the horizon for theta, from where the
    vehicles will be. With latency (``begins`` > ``made_at``) the prior also holds what the vehicles will
    gather until the new plan acts, along the active plan. `basin`: the basin rule (None: always warm)."""

    planner: "Planner"
    problem: "DesignProblem"
    basin: BasinRule | None = None
    #: ``[online] replan_robust``: each re-plan over the estimate's normal (`oed.closedloop.robust_replan`);
    #: `search(index)` is its global phase at re-plan `index` (`BasinOptions.search_options`: the case's
    #: [online.search] with the basin policy's starts, grid and seed)
    robust: RobustReplanning | None = None
    search: "Callable[[int], SearchOptions] | None" = None

    def step(self, request: Replan, segment: Segment) -> "Plan | None":
        """The new plan (None when the planner raised), its record in `segment.plan`; adopting it is the loop's."""
        theta, t, begins = request.theta, request.made_at, request.begins
        clock = time.perf_counter()
        solves = self.problem.stats["pde_solves"]
        solution = self.problem.solve(theta)  # the estimator's, from the cache
        prior = information_so_far(request.estimate, request.data, theta, solution)
        if begins > t:  # latency: what the vehicles will gather until the new plan acts, along the active plan
            prior = prior + fisher_information(solution, planning_sensors(self.problem, request.active),
                                               Window(t, begins))
        prior_seconds = time.perf_counter() - clock
        window, start = Window(begins, request.horizon), request.active.state_at(begins)
        basin, start_from = None, request.warm
        if self.basin is not None:
            basin, start_from = self.basin.step(request.index, theta, window, start, prior, request.warm,
                                                request.last_global)
            segment.seconds["basin"] = round(basin.seconds, 4)
            log.info(f"re-plan at {t:g}: {basin.describe()}")  # not "t = ...:", the segment line's start
        plan, failure = self.plan_from(theta, window, start, prior, start_from)
        if start_from is not request.warm and (plan is None or not plan.optimal):  # the global start failed: warm
            basin = dataclasses.replace(basin, fallback=True)
            plan, failure = self.plan_from(theta, window, start, prior, request.warm)
        robust = None
        if self.robust is not None:
            plan, robust = self.robust_step(request, window, start, prior, solution, plan, segment)
        self.record(segment, request, plan, basin, time.perf_counter() - clock, prior_seconds, solves, robust)
        if plan is None or not plan.optimal:
            why = failure or f"{plan.status} after {plan.iterations} iterations"
            segment.notes.append(f"t = {t:g}: the re-plan failed ({why}); the vehicles keep the plan made at "
                                 f"t = {request.active_made_at:g}")
        return plan

    def robust_step(self, request: Replan, window: Window, start, prior, solution, nominal: "Plan | None",
                    segment: Segment) -> tuple["Plan | None", dict | None]:
        """The robust re-plan over the estimate's normal and its record, or the nominal re-plan and why not."""
        clock = time.perf_counter()
        data_information = information_so_far(request.estimate, request.data, request.theta, solution)
        try:
            plan, record = self.robust.step(problem_from(self.problem, start), request.index, request.theta,
                                            window, prior, data_information, nominal, self.search(request.index))
        except SolverError as exc:
            segment.notes.append(f"t = {request.made_at:g}: no robust re-plan ({exc}); the nominal re-plan")
            return nominal, None
        segment.seconds["robust"] = round(time.perf_counter() - clock, 4)
        log.info(f"re-plan at {request.made_at:g}: {describe_robust(record)}")
        if record.get("note"):
            segment.notes.append(f"t = {request.made_at:g}: {record['note']}")
        return (plan if plan is not None else nominal), record

    def plan_from(self, theta, window: Window, start, prior, warm) -> tuple["Plan | None", str]:
        """The planner's plan from `warm` (a plan or a `Guess`), or None and why when it raised."""
        try:
            return self.planner.make_step(theta, window, start, prior, warm), ""
        except SolverError as exc:
            return None, str(exc)

    def record(self, segment: Segment, request: Replan, plan: "Plan | None", basin, wall: float,
               prior_seconds: float, solves: int, robust: dict | None = None) -> None:
        """The re-plan's seconds by stage (the planner's `oed.design.planner.PlanSeconds`), solves and record."""
        adopted = plan is not None and plan.optimal
        stages = plan.seconds if plan is not None else None
        seconds = segment.seconds
        seconds.update(replan=round(wall, 4), prior=round(prior_seconds, 4),
                       pde=round(seconds.get("pde", 0.0) + (stages.pde if stages else 0.0), 4),
                       refit=round(stages.model_fit if stages else 0.0, 4),
                       ipopt=round(stages.solver if stages else 0.0, 4),
                       nlp_update=round(stages.model_update if stages else 0.0, 4),
                       hifi_check=round(stages.hifi_check if stages else 0.0, 4))
        segment.pde_solves["planner"] = self.problem.stats["pde_solves"] - solves
        segment.plan = PlanRecord(
            made_at=request.made_at, window=(request.begins, request.horizon), theta=tuple(request.theta.tolist()),
            status=plan.status if plan is not None else "error", optimal=adopted,
            iterations=plan.iterations if plan is not None else 0, adopted=adopted,
            criterion=self.problem.criterion.name,
            criterion_hifi=plan.criteria_hifi.get(plan.criterion) if plan is not None else None,
            criterion_model=plan.criteria_model.get(plan.criterion) if plan is not None else None, basin=basin,
            robust=robust)


def _fmt(theta) -> str:
    return "(" + ", ".join(f"{v:.6g}" for v in np.asarray(theta)) + ")"
