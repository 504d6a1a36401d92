"""The online experiment's loop (section 5.2, Fig. 1): plan -> measure -> estimate -> re-plan.

`Loop(experiment)` runs a strategy (`oed.closedloop.strategy.Strategy`: for which theta it plans, when it
estimates, whether it re-plans and by which basin rule) through the stages of `oed.closedloop.stages`, one
segment per `make_step()`: at each segment boundary t_k it measures along the active plan, re-estimates theta
from all data so far, and re-plans the rest [t_k, tf] for the theta the strategy plans for, from where the
vehicles are, with the information gathered so far (at that theta) as prior. The loop owns the plans
(`Schedule`), the checkpoint (`checkpoint() -> LoopState`, `Loop.restore(experiment, state)`) and the result
(`result() -> OnlineResult`), `oed.closedloop.state`.

What is new against the paper, besides the exact Jacobian and the NLP built once: the estimator's last PDE
solve at theta_hat is the planner's (one solve per estimate, not two), and latency: with ``latency = 1`` a
plan computed from the data up to t_k takes effect at t_k+1, planned from where the vehicles will be then,
with the information of [t_k, t_k+1] they will gather on the way (along the plan they follow) in the prior.
A failed estimate keeps the previous one, a failed re-plan the previous plan; both are recorded in the
segment's notes and logged, never silent.

The first plan, over [0, tf] before any data, is the design `oed run` makes of the case's problem (at the
planning sigma): `oed.design.optimize` with the case's global phase (`[design.search]`; `enabled = false` or
`oed online --no-search`: the planner's own starts), its landscape kept in `Loop.first_record` and the
checkpoint, so a resumed run never makes it again. A re-plan may change basin by the strategy's basin rule
(`oed.closedloop.basin`). With `[design.robust]` the first plan for theta^0 is `oed run`'s robust design
(`oed.design.robust.optimize`), and with `[online] replan_robust = true` each re-plan is robust over the
estimate's normal (`oed.closedloop.robust_replan`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import statistics
import time
from typing import TYPE_CHECKING

import numpy as np

from oed.closedloop.basin import BasinOptions, BasinRule, relative_change  # noqa: F401 (their old home)
from oed.closedloop.measurements import Measurements, sample_information
from oed.closedloop.records import PlanRecord, Segment
from oed.closedloop.robust_replan import RobustReplanning, first_plan_is_robust
from oed.closedloop.stages import Estimating, Measuring, Replan, Replanning, Schedule
from oed.closedloop.state import ActedPlan, LoopState, OnlineResult
from oed.closedloop.strategy import TIME_TOLERANCE, Moment
from oed.core.geometry import Window
from oed.design import multistart  # as a module: a test stands in for its driver
from oed.design import robust as robust_design
from oed.design.planner import Plan
from oed._moved import moved_name
from oed.errors import SolverError

if TYPE_CHECKING:
    from oed.closedloop.experiment import Experiment

log = logging.getLogger("oed")

__all__ = ["BasinOptions", "Loop", "TIME_TOLERANCE", "relative_change"]

PATH_SAMPLES = 11  # points per segment of the executed paths in the results


class Loop:
    """The online loop of an `Experiment` and its strategy: `setup()` (or `Loop.restore`), then `make_step()`
    until `done`; `checkpoint()` and `result()` at any time."""

    def __init__(self, experiment: Experiment, state: LoopState | None = None):
        self.experiment, self.strategy = experiment, experiment.strategy
        self.settings, self.problem, self.planner = experiment.settings, experiment.problem, experiment.planner
        self.boundaries, self.horizon = experiment.settings.boundaries, experiment.horizon
        policy = self.strategy.basin_rule
        self.measuring = Measuring(experiment.simulator, self.problem, experiment.sigmas)
        self.estimating = Estimating(experiment.estimator, self.problem, 0 if state is None else state.given)
        robust = (RobustReplanning.of(self.problem, self.settings.replan_samples) if self.settings.replan_robust
                  else None)
        search_policy = policy or BasinOptions()  # a robust re-plan's global phase: the basin policy's starts, grid
        self.replanning = Replanning(self.planner, self.problem, None if policy is None else
                                     BasinRule(policy, self.settings.replan_search, self.problem), robust,
                                     lambda index: search_policy.search_options(self.settings.replan_search, index))
        if state is None:
            state = LoopState((), Measurements.empty(self.problem.model.domain.dim), 0, None, (), (), None, None,
                              {}, None)
        self.segments: list[Segment] = list(state.segments)
        self.data = state.data
        self.schedule = Schedule(state.plans, state.acting, state.last_made)
        self.warm_is_last = False  # whether the planner's last plan is `schedule.last_made` (its multipliers apply)
        self.first_record: PlanRecord | None = state.first_plan  # the first plan's record, its landscape too
        self.setup_seconds: dict = dict(state.setup_seconds)

    @property
    def estimator(self):
        return self.experiment.estimator

    @property
    def done(self) -> bool:
        return len(self.segments) >= len(self.boundaries) - 1

    def moment(self, t: float) -> Moment:
        """What the strategy may look at, at time t."""
        return Moment(t, self.horizon, self.estimator.theta, np.asarray(self.problem.theta, dtype=float),
                      np.asarray(self.settings.theta_true, dtype=float))

    # -- one segment ---------------------------------------------------------------------------------

    def make_step(self) -> Segment:
        """One segment (t0, t]: measure along the active plan, estimate and re-plan as the strategy decides."""
        k = len(self.segments)
        t0, t = self.boundaries[k], self.boundaries[k + 1]
        clock = time.perf_counter()
        new = self.measuring.step(t0, t, self.schedule.active(t0))  # measure
        self.data = self.data + new
        segment = Segment(k, t0, t, len(new), len(self.data), [], None, seconds={
            "measure": round(time.perf_counter() - clock, 4)})
        cpu = time.process_time()
        if self.strategy.estimates_at(self.moment(t)):
            self.estimating.step(self.data, segment)  # estimate
        if self.strategy.replans and t < self.horizon - TIME_TOLERANCE:
            self.replan(segment)  # re-plan
        seconds = segment.seconds
        seconds["total"] = round(seconds.get("estimate", 0.0) + seconds.get("replan", 0.0), 4)
        seconds["cpu"] = round(time.process_time() - cpu, 4)  # well below total: the core was shared
        estimate = self.estimator.estimate
        segment.theta_hat = self.estimator.theta.tolist()
        segment.covariance = None if estimate is None or estimate.covariance is None else estimate.covariance.tolist()
        self.segments.append(segment)
        for note in segment.notes:
            log.warning(note)
        return segment

    def replan(self, segment: Segment) -> Plan | None:
        """The re-plan at the segment's end, for the strategy's theta, acting `latency` segments later; the
        vehicles adopt it when optimal."""
        t, k = segment.t, segment.index + 1  # t is boundaries[k]
        begins = self.boundaries[min(k + self.settings.latency, len(self.boundaries) - 1)]
        if begins >= self.horizon - TIME_TOLERANCE:
            return None
        active = self.schedule.active(t)
        request = Replan(k, t, begins, self.horizon, self.strategy.plan_theta(self.moment(t)), active,
                         self.schedule.made_at(active), self.schedule.warm_from(active), self.data,
                         self.estimator.estimate, self.last_global_theta())
        plan = self.replanning.step(request, segment)
        adopted = plan is not None and plan.optimal
        if adopted:
            self.schedule.adopt(plan, begins, t)
        self.warm_is_last = adopted and not plan.as_found  # a robust re-plan's optimum is not the planner's
        return plan

    def last_global_theta(self) -> np.ndarray | None:
        """The estimate the last global phase ran at: the last re-plan's whose basin rule ran one, else the first
        plan's when it had one; None when none ran. Read from the records, so a resumed run sees the same."""
        for segment in reversed(self.segments):
            record = segment.plan
            if record is not None and record.basin is not None and record.basin.global_psi is not None:
                return np.asarray(record.theta, dtype=float)
        first = self.first_record
        if first is not None and first.landscape is not None:
            return np.asarray(first.theta, dtype=float)
        return None

    # -- before the first segment ------------------------------------------------------------------------

    def setup(self) -> None:
        """The truth, the planner's NLP, and the first plan over [0, tf] (before the experiment starts)."""
        clock = time.perf_counter()
        self.experiment.simulator.setup()
        truth = time.perf_counter() - clock
        clock = time.perf_counter()
        self.planner.setup(self.problem)
        built = time.perf_counter() - clock
        self.estimator.setup()
        clock = time.perf_counter()
        plan, timings = self.first_plan()
        self.schedule.adopt(plan, 0.0, 0.0)
        self.setup_seconds = {"truth": round(truth, 3), "planner_setup": round(built, 3),
                              "first_plan": round(time.perf_counter() - clock, 3)}
        if "global_phase" in timings:
            self.setup_seconds["global_phase"] = round(timings["global_phase"], 3)

    def first_plan(self) -> tuple[Plan, dict]:
        """The plan over [0, tf] before any data, for the strategy's theta: the design `oed run` makes of the
        case's problem (at the planning sigma), by the same driver, `oed.design.optimize`, with the
        experiment's global phase (`Experiment.search`: the case's [design.search]; None, the planner's own
        starts). Its seed is the global phase's own, not the noise's: every noise seed starts from the same
        plan. Returns the plan and the driver's timings; `first_record` keeps its record (landscape included)."""
        theta = self.strategy.plan_theta(self.moment(0.0))
        problem = self.problem.at(theta, Window(0.0, self.horizon))
        made: list[Plan] = []  # the plans the planner made, in order: is the adopted one its last?
        driver = multistart.optimize
        if first_plan_is_robust(self.problem, theta):  # [design.robust]: `oed run`'s robust design
            problem, driver = dataclasses.replace(problem, robust=self.problem.robust), robust_design.optimize
        result = driver(problem, self.planner, is_set_up=True, search=self.experiment.search,
                        on_start=lambda plan, report: made.append(plan))
        plan = result.plan
        if not plan.optimal:
            raise SolverError(f"the first plan failed ({plan.status} after {plan.iterations} iterations): an online "
                              f"experiment needs one to start")
        # the planner's multipliers belong to the last plan it made; a global-phase optimum taken as found
        # (`oed.design.as_found`) is not the planner's
        self.warm_is_last = bool(made) and plan is made[-1] and not plan.as_found
        self.first_record = PlanRecord(
            made_at=0.0, window=(plan.window.t0, plan.window.tf), theta=tuple(plan.theta.tolist()),
            status=plan.status, optimal=plan.optimal, iterations=plan.iterations, adopted=True,
            criterion=plan.criterion, criterion_hifi=plan.criteria_hifi.get(plan.criterion),
            criterion_model=plan.criteria_model.get(plan.criterion), landscape=result.landscape,
            polish=result.polish, robust=result.robust)
        if result.landscape is None:
            log.info(f"first plan: the planner's own starts ({len(result.starts)}), no global phase")
        return plan, result.timings

    # -- checkpoint and restore --------------------------------------------------------------------------

    def checkpoint(self) -> LoopState:
        """All that `restore` needs to continue as if never stopped."""
        schedule = self.schedule
        last = None if schedule.last_made is None else schedule.plans.index(schedule.last_made)
        warm = self.planner.warm_state() if self.warm_is_last else None
        return LoopState(tuple(self.segments), self.data, self.estimating.given, self.estimator.estimate,
                         tuple(schedule.plans), tuple(schedule.acting), last, warm or None, dict(self.setup_seconds),
                         self.first_record)

    @classmethod
    def restore(cls, experiment: Experiment, state: LoopState) -> "Loop":
        """Instead of `setup`: continue from a checkpoint, the same truth and noise, the planner rebuilt and warm
        as it was, the estimator with its data and last estimate, so the rest of the run is the uninterrupted
        run's."""
        loop = cls(experiment, state)
        experiment.simulator.setup()
        experiment.simulator.resume_at(loop.boundaries[len(loop.segments)])
        loop.planner.setup(loop.problem)
        if state.warm and loop.schedule.last_made is not None:
            loop.planner.restore_warm_state(loop.schedule.last_made, state.warm)
            loop.warm_is_last = True
        experiment.estimator.setup()
        experiment.estimator.restore(loop.data.first(state.given), state.estimate)
        if experiment.estimator.estimate is not None:
            loop.problem.remember(experiment.estimator.estimate.solution)
        return loop

    # -- the result ----------------------------------------------------------------------------------------

    def result(self) -> OnlineResult:
        """The run so far: its summary and arrays (`OnlineResult`)."""
        theta_true = np.asarray(self.settings.theta_true, dtype=float)
        estimate, theta_hat = self.estimator.estimate, self.estimator.theta
        covariance = None if estimate is None or estimate.covariance is None else np.asarray(estimate.covariance)
        truth_solution = self.problem.solve(theta_true)
        fim_true = sample_information(truth_solution, self.data)
        last = next((s.estimate for s in reversed(self.segments) if s.estimate is not None), None)
        sign, logdet = np.linalg.slogdet(fim_true)
        simulated = self.experiment.simulator.solution
        return OnlineResult(
            strategy=self.strategy.name, theta_true=theta_true.tolist(), theta0=self.problem.theta.tolist(),
            theta_hat=theta_hat.tolist(), covariance=None if covariance is None else covariance.tolist(),
            standard_errors=None if covariance is None else np.sqrt(np.diag(covariance)).tolist(),
            error=(theta_hat - theta_true).tolist(), final_estimate=last, samples=len(self.data),
            sigma=list(self.experiment.sigmas), sample_every=self.settings.sample_every,
            replan_times=list(self.settings.replan_times), latency=self.settings.latency, seed=self.settings.seed,
            criterion=self.problem.criterion.name, fim_true=fim_true.tolist(),
            criteria_hifi=self.problem.criteria_values(fim_true),
            log10_det_fim_true=logdet / math.log(10) if sign > 0 else None,
            plans=tuple(ActedPlan.of(self.schedule.plans[i], begins, made)
                        for begins, i, made in self.schedule.acting),
            first_plan=self.first_record, segments=tuple(self.segments), timing=self.timing(),
            discretization={"design": truth_solution.discretization.describe(), "truth": _describe(simulated)},
            arrays=self.result_arrays(theta_true, fim_true))

    def timing(self) -> dict:
        """The setup's seconds and the medians over the segments that estimated or re-planned, by stage."""
        timed = [s.seconds for s in self.segments if "estimate" in s.seconds or "replan" in s.seconds]
        stages = sorted({k for s in timed for k in s if k not in ("measure", "total")})
        return {"setup": self.setup_seconds,
                "median_segment_seconds": statistics.median(s["total"] for s in timed) if timed else None,
                "median_seconds": {k: statistics.median(s.get(k, 0.0) for s in timed) for k in stages}}

    def result_arrays(self, theta_true: np.ndarray, fim_true: np.ndarray) -> dict[str, np.ndarray]:
        """online.npz: the samples, the model at theta_hat at them, the executed paths, the estimates over time."""
        estimate = self.estimator.estimate
        model_solution = estimate.solution if estimate is not None else self.problem.solve(self.problem.theta)
        times, positions, which = self.executed_paths()
        estimates = [(0.0, self.problem.theta, None)] + [(s.t, np.array(s.theta_hat), s.covariance)
                                                        for s in self.segments if s.estimate is not None]
        m, first = theta_true.size, self.schedule.plans[0]
        return {**self.data.arrays("data_"),
                "model_values": model_solution.evaluate(self.data.positions, self.data.times).y
                if len(self.data) else np.zeros(0),
                "path_times": times, "path_positions": positions, "path_segment": which,
                "names": np.array(self.problem.names),
                "estimate_times": np.array([e[0] for e in estimates]),
                "estimate_theta": np.array([e[1] for e in estimates]).reshape(-1, m),
                "estimate_covariance": np.array([np.full((m, m), np.nan) if e[2] is None else np.array(e[2])
                                                 for e in estimates]).reshape(-1, m, m),
                "theta_true": theta_true, "fim_true": fim_true,
                "first_plan_times": first.times, "first_plan_positions": first.positions}

    def executed_paths(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The designed vehicles' positions along the plans they followed: times (K,), (N, K, d), segment (K,)."""
        times, positions, which = [], [], []
        n, d = len(self.problem.names), self.problem.model.domain.dim
        if not self.segments:
            return np.zeros(0), np.zeros((n, 0, d)), np.zeros(0, dtype=int)
        for k, (t0, t1) in enumerate(zip(self.boundaries[:len(self.segments)], self.boundaries[1:])):
            plan = self.schedule.active(t0)
            t = np.linspace(t0, t1, PATH_SAMPLES)
            times.append(t)
            positions.append(np.stack([plan.path(name).position(t) for name in plan.names]))
            which.append(np.full(t.size, k))
        return np.concatenate(times), np.concatenate(positions, axis=1), np.concatenate(which)


def _describe(solution) -> str | None:
    discretization = getattr(solution, "discretization", None)
    return discretization.describe() if discretization is not None else None


def __getattr__(name: str):
    """The names that moved on from here (`oed._moved.MOVED_NAMES`), with a warning naming their new place."""
    return moved_name(__name__, name)
