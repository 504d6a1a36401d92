"""The online experiment's loop (section 5.2, Fig. 1): plan -> measure -> estimate -> re-plan.

`Loop` is the core's strategy: at each segment boundary t_k it measures along
the active plan, re-estimates theta from all data so far, and re-plans the rest
[t_k, tf] for the theta it plans for, from where the vehicles are, with the
information gathered so far (at that theta) as prior. A strategy is a subclass
that says for which theta it plans and when it estimates and re-plans
(`plan_theta`, `estimates_at`, `replans`); the plugin `oed_online` holds the
paper's (interlaced) and its two baselines (open loop, oracle).

What is new against the paper, besides the exact Jacobian and the NLP built
once: the estimator's last PDE solve at theta_hat is the planner's (put into
the design problem's cache: one solve per estimate, not two), and latency: with
``latency = 1`` a plan computed from the data up to t_k takes effect at t_k+1,
planned from where the vehicles will be then, with the information of
[t_k, t_k+1] they will gather on the way (along the plan they follow) in the
prior. A failed estimate keeps the previous one, a failed re-plan the previous
plan; both are recorded in the segment's notes and logged, never silent.

The first plan, over [0, tf] before any data, is the design `oed run` makes of the
case's problem (at the planning sigma): `oed.design.optimize` with the case's
global phase (`[design.search]`; `enabled = false` or `oed online --no-search`:
the planner's own starts), its landscape kept in `Loop.first_record` and the
checkpoint, so a resumed run never makes it again.

A warm re-plan stays in the basin of the plan it starts from. A strategy whose
`Options` are `BasinOptions` (the interlaced one) may change basin at each
re-plan by a stated rule: a small cheap global phase (`oed.design.search.global_phase`)
from where the vehicles are, over the rest of the horizon, at the new estimate,
with the information so far as prior; when the warm plan's criterion there (its
rest of the horizon, at high fidelity) is behind the global phase's best by more
than `basin_threshold`, the polish starts from that best instead of the warm
plan. The global phase runs only when the estimate has moved by more than
`basin_trigger` since the last one ran (`relative_change`); otherwise the
re-plan is warm. Each re-plan's `PlanRecord.basin` says what the rule saw and did.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import statistics
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from oed.closedloop.estimator import Estimate
from oed.closedloop.measurements import Measurements, sample_information
from oed.closedloop.strategy import BasinRecord, EstimateRecord, PlanRecord, Segment, Strategy
from oed.core.fim import fisher_information
from oed.core.fleet import Sensor
from oed.core.geometry import Path, Window
from oed.core.problem import Trajectories
from oed.design import multistart, search  # as modules: a test stands in for their functions
from oed.design.planner import Guess, Plan
from oed.errors import InputError, SolverError
from oed.plugins import NoOptions

if TYPE_CHECKING:
    from oed.closedloop.experiment import Experiment
    from oed.core.problem import DesignProblem

log = logging.getLogger("oed")

__all__ = ["BasinOptions", "Loop", "TIME_TOLERANCE", "relative_change"]

TIME_TOLERANCE = 1e-9  # boundaries closer than this are the same time
PATH_SAMPLES = 11  # points per segment of the executed paths in the results
BASIN_RULES = ("global", "warm")
WHERE = "online.strategy"


def relative_change(theta, before) -> float:
    """max_i |theta_i - before_i| / max(|theta_i|, |before_i|) (0 where both are 0): how far an estimate moved."""
    theta, before = np.asarray(theta, dtype=float), np.asarray(before, dtype=float)
    scale = np.maximum(np.abs(theta), np.abs(before))
    change = np.abs(theta - before)
    return float(np.max(np.where(scale > 0, change / np.where(scale > 0, scale, 1.0), 0.0), initial=0.0))


@dataclass(frozen=True)
class BasinOptions:
    """How a re-plan may change basin: the options of a strategy that re-plans ([online.strategy] table).

    `basin = "global"` (the default): at every re-plan a cheap global phase runs from where the vehicles are,
    over the rest of the horizon, at the new estimate, with the information so far as prior; when the plan
    the re-plan would start from (the last one made) has a criterion, over its rest of the horizon at the new
    estimate at high fidelity, higher than the global phase's best by more than `basin_threshold` (in units of
    the criterion: for Psi_D = -log det M, 0.01 is det M 1% larger), the polish starts from that best, else
    warm as before. Where the problem has no cheap model (`oed.design.search_models`), the re-plan is warm (logged).
    `basin = "warm"`: always warm (the paper's scheme).

    A re-plan runs the global phase only when the estimate has moved by more than `basin_trigger` since the
    last one ran (the first plan's, or a re-plan's): max over the components of |theta_i - theta'_i| /
    max(|theta_i|, |theta'_i|); 0: at every re-plan. An estimate that hardly moved leaves the landscape, and so
    the best basin, where the last global phase found it; the warm re-plan then costs a tenth.

    The global phase is kept small online, so that a re-plan stays fast: `basin_starts` seeded starts (the
    offline default is 200) on `basin_segments` intervals of constant control, 15 SLSQP iterations each, the
    best 2 groups converged, no basin hopping (`oed.design.search.SearchOptions`); the seed is
    `basin_seed` plus the re-plan's index, so a run is reproducible and a resumed run the same.
    """

    basin: str = "global"
    basin_threshold: float = 0.01
    basin_starts: int = 12
    basin_segments: int = 10
    basin_seed: int = 0
    basin_trigger: float = 0.01

    def __post_init__(self):
        if self.basin not in BASIN_RULES:
            raise InputError(f"{WHERE}.basin", f"must be one of {', '.join(repr(r) for r in BASIN_RULES)} (a "
                             f"global phase at every re-plan may change basin; always warm), got {self.basin!r}")
        threshold = self.basin_threshold
        if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not 0 <= threshold < math.inf:
            raise InputError(f"{WHERE}.basin_threshold", f"must be a number >= 0 (in units of the criterion: "
                             f"0.01 in Psi_D is 1% in det M), got {threshold!r}")
        trigger = self.basin_trigger
        if isinstance(trigger, bool) or not isinstance(trigger, (int, float)) or not 0 <= trigger < math.inf:
            raise InputError(f"{WHERE}.basin_trigger", f"must be a number >= 0 (the estimate's relative change "
                             f"since the last global phase; 0: one at every re-plan), got {trigger!r}")
        for name, low, high in (("basin_starts", 1, 10_000), ("basin_segments", 1, 1000), ("basin_seed", 0, 2**31)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise InputError(f"{WHERE}.{name}", f"must be an integer in [{low}, {high}], got {value!r}")

    def search_options(self, index: int):
        """The global phase of re-plan `index` (small: see the class docstring)."""
        return search.SearchOptions(starts=self.basin_starts, seed=self.basin_seed + index,
                                    segments=self.basin_segments, iterations=15, converge=2, hop_from=0, hops=0,
                                    polish=1)


class Loop(Strategy):
    """The loop shared by every strategy; a strategy says for which theta it plans and when it estimates and
    re-plans (`plan_theta`, `estimates_at`, `replans`)."""

    Options = NoOptions  # a strategy that re-plans may declare `BasinOptions` (its [online.strategy] table)

    replans = True

    def __init__(self, **options):
        self.options = self.Options(**options)

    @property
    def basin_rule(self) -> BasinOptions | None:
        """The basin rule's options, when the strategy has one and it may change basin (None: always warm)."""
        options = getattr(self, "options", None)
        return options if isinstance(options, BasinOptions) and options.basin != "warm" else None

    def plan_theta(self) -> np.ndarray:
        """The theta the next plan is made for."""
        return self.estimator.theta

    def estimates_at(self, t: float) -> bool:
        return True

    # -- one segment: the loop ------------------------------------------------------------------

    def make_step(self) -> Segment:
        k = len(self._segments)
        t0, t = self.boundaries[k], self.boundaries[k + 1]
        clock = time.perf_counter()
        new = self.simulator.make_step(t0, t, self.sampling_sensors(self.active_plan(t0)))  # measure
        self.data = self.data + new
        segment = Segment(k, t0, t, len(new), len(self.data), [], None, seconds={
            "measure": round(time.perf_counter() - clock, 4)})
        cpu = time.process_time()
        if self.estimates_at(t):
            self.estimate(segment)  # estimate
        if self.replans and t < self.horizon - TIME_TOLERANCE:
            self.replan(segment)  # re-plan
        seconds = segment.seconds
        seconds["total"] = round(seconds.get("estimate", 0.0) + seconds.get("replan", 0.0), 4)
        seconds["cpu"] = round(time.process_time() - cpu, 4)  # well below total: the core was shared
        estimate = self.estimator.estimate
        segment.theta_hat = self.estimator.theta.tolist()
        segment.covariance = None if estimate is None or estimate.covariance is None else estimate.covariance.tolist()
        self._segments.append(segment)
        for note in segment.notes:
            log.warning(note)
        return segment

    def estimate(self, segment: Segment) -> Estimate:
        """Step 3 of section 5.2: theta from all data so far; its solve at theta_hat goes to the planner."""
        clock = time.perf_counter()
        estimate = self.estimator.make_step(self.data.after(self.given))
        wall = time.perf_counter() - clock
        self.given = len(self.data)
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

    def replan(self, segment: Segment) -> Plan | None:
        """Step 1 of section 5.2 again: the rest of the horizon for theta, from where the vehicles will be."""
        t = segment.t
        k = segment.index + 1  # t is boundaries[k]
        begins = self.boundaries[min(k + self.settings.latency, len(self.boundaries) - 1)]
        if begins >= self.horizon - TIME_TOLERANCE:
            return None
        theta = self.plan_theta()
        active = self.active_plan(t)
        clock = time.perf_counter()
        solves = self.problem.stats["pde_solves"]
        solution = self.problem.solve(theta)  # the estimator's, from the cache
        prior = self.information_so_far(theta, solution)
        if begins > t:  # latency: what the vehicles will gather until the new plan acts, along the active plan
            prior = prior + fisher_information(solution, self.planning_sensors(active), Window(t, begins))
        prior_seconds = time.perf_counter() - clock
        warm = self.last_made if self.last_made is not None else active
        window, start = Window(begins, self.horizon), active.state_at(begins)
        basin, start_from = None, warm
        if self.basin_rule is not None:
            basin, start_from = self.basin_start(k, theta, window, start, prior, warm)
            segment.seconds["basin"] = round(basin.seconds, 4)
            log.info(f"re-plan at {t:g}: {basin.describe()}")  # not "t = ...:", the segment line's start
        plan, failure = self.plan_from(theta, window, start, prior, start_from)
        if start_from is not warm and (plan is None or not plan.optimal):  # the global start failed: warm
            basin = dataclasses.replace(basin, fallback=True)
            plan, failure = self.plan_from(theta, window, start, prior, warm)
        wall = time.perf_counter() - clock
        adopted = plan is not None and plan.optimal
        if adopted:
            self.adopt(plan, begins, t)
        self.warm_is_last = adopted
        timings = plan.timings if plan is not None else {}
        segment.seconds.update(
            replan=round(wall, 4), prior=round(prior_seconds, 4),
            pde=round(segment.seconds.get("pde", 0.0) + timings.get("pde", 0.0), 4),
            refit=round(timings.get("surrogate_fit", 0.0), 4), ipopt=round(timings.get("ipopt", 0.0), 4),
            nlp_update=round(timings.get("model_build", 0.0) + timings.get("parameter_update", 0.0), 4),
            hifi_check=round(timings.get("hifi_check", 0.0), 4))
        segment.pde_solves["planner"] = self.problem.stats["pde_solves"] - solves
        segment.plan = PlanRecord(
            made_at=t, window=(begins, self.horizon), theta=tuple(theta.tolist()),
            status=plan.status if plan is not None else "error", optimal=adopted,
            iterations=plan.iterations if plan is not None else 0, adopted=adopted,
            criterion=self.problem.criterion.name,
            criterion_hifi=plan.criteria_hifi.get(plan.criterion) if plan is not None else None,
            criterion_model=plan.criteria_model.get(plan.criterion) if plan is not None else None, basin=basin)
        if not adopted:
            why = failure or f"{plan.status} after {plan.iterations} iterations"
            segment.notes.append(f"t = {t:g}: the re-plan failed ({why}); the vehicles keep the plan made at "
                                 f"t = {self.made_at(active):g}")
        return plan

    def plan_from(self, theta, window: Window, start, prior, warm) -> tuple[Plan | None, str]:
        """The planner's plan from `warm` (a plan or a `Guess`), or None and why when it raised."""
        try:
            return self.planner.make_step(theta, window, start, prior, warm), ""
        except SolverError as exc:
            return None, str(exc)

    def basin_start(self, index: int, theta: np.ndarray, window: Window, start, prior: np.ndarray,
                    warm: Plan) -> tuple[BasinRecord, "Plan | Guess"]:
        """The basin rule (`BasinOptions`): (its record, the start of the polish: `warm`, or the best of a fresh
        cheap global phase when `warm` is behind it by more than the threshold)."""
        options = self.basin_rule
        clock = time.perf_counter()
        criterion = self.problem.criterion.name
        warm_psi = self.problem.recheck(warm.trajectories, theta, window, prior).criteria.get(criterion)

        def kept(note: str) -> tuple[BasinRecord, Plan]:
            return BasinRecord(options.basin, options.basin_threshold, warm_psi, None, None, False,
                               seconds=time.perf_counter() - clock, note=note), warm

        last = self.last_global_theta()
        if last is not None:
            moved = relative_change(theta, last)
            if moved <= options.basin_trigger:
                return kept(f"the estimate moved by {moved:.2g} since the last global phase (basin_trigger = "
                            f"{options.basin_trigger:g}): the warm re-plan")
        try:
            here = self.problem_from(start)
        except InputError as exc:  # e.g. the vehicles closer than a minimum distance allows, to rounding
            return kept(f"the vehicles' positions make no design problem: {exc}")
        try:
            phase = search.global_phase(here, options.search_options(index), theta=theta, window=window, prior=prior)
        except (SolverError, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:  # the warm re-plan, noted
            return kept(f"the global phase failed ({type(exc).__name__}: {exc})")
        if phase is None or not phase.landscape.optima:
            return kept("no cheap model of this problem" if phase is None else "the global phase found no optimum")
        best = phase.landscape.optima[0]
        if phase.exact:  # the cheap model is the high-fidelity one (sensor designs)
            global_psi = best.psi
        else:
            global_psi = self.problem.recheck(Trajectories(best.times, best.knots), theta, window,
                                              prior).criteria.get(criterion)
        if global_psi is None:
            return kept("the global phase's best is singular at high fidelity")
        gap = math.inf if warm_psi is None else warm_psi - global_psi  # a singular warm plan is behind any
        changed = gap > options.basin_threshold
        record = BasinRecord(options.basin, options.basin_threshold, warm_psi, global_psi,
                             gap if math.isfinite(gap) else None, changed, phase.landscape.starts,
                             len(phase.landscape.optima), time.perf_counter() - clock)
        return record, (phase.guesses[0] if changed else warm)

    def last_global_theta(self) -> np.ndarray | None:
        """The estimate the last global phase ran at: the last re-plan's whose basin rule ran one, else the first
        plan's when it had one; None when none ran. Read from the records, so a resumed run sees the same."""
        for segment in reversed(self._segments):
            record = segment.plan
            if record is not None and record.basin is not None and record.basin.global_psi is not None:
                return np.asarray(record.theta, dtype=float)
        first = self.first_record
        if first is not None and first.landscape is not None:
            return np.asarray(first.theta, dtype=float)
        return None

    def problem_from(self, start) -> "DesignProblem":
        """The design problem with every designed vehicle starting at its state `start` (a re-plan's start)."""
        vehicles, designed = [], iter(start)
        for v in self.problem.vehicles:
            if v.designed:
                state = np.asarray(next(designed), dtype=float)
                position = state[list(v.dynamics.position_indices)]
                v = dataclasses.replace(v, path=Path.static(position))
            vehicles.append(v)
        return self.problem.with_vehicles(vehicles, share_solutions=True)  # the estimator's solve serves it

    def information_so_far(self, theta: np.ndarray, solution) -> np.ndarray:
        """The FIM of all samples so far at theta (the next plan's prior): the estimator's own J^T J when its
        last estimate is at theta and saw every sample, else `sample_information` of them at `solution`."""
        estimate = self.estimator.estimate
        if (estimate is not None and estimate.information is not None and estimate.n_data == len(self.data)
                and np.array_equal(estimate.theta_hat, theta)):
            return estimate.information
        return sample_information(solution, self.data)

    # -- lifecycle -----------------------------------------------------------------------------

    def bind(self, experiment: Experiment) -> None:
        self.experiment = experiment
        self.settings = experiment.settings
        self.problem, self.planner = experiment.problem, experiment.planner
        self.simulator, self.estimator = experiment.simulator, experiment.estimator
        self.boundaries = experiment.settings.boundaries
        self.horizon = experiment.horizon
        self.data = Measurements.empty(self.problem.model.domain.dim)
        self.given = 0  # samples given to the estimator so far
        self._segments: list[Segment] = []
        self.plans: list[Plan] = []
        self.schedule: list[tuple[float, int, float]] = []  # (acts from, plan index, made at)
        self.last_made: Plan | None = None
        self.warm_is_last = False  # whether the planner's last plan is `last_made` (its multipliers apply)
        self.first_record: PlanRecord | None = None  # the first plan's record, its global phase's landscape too
        self.setup_seconds: dict = {}

    def setup(self, experiment: Experiment) -> None:
        """The truth, the planner's NLP, and the first plan over [0, tf] (before the experiment starts)."""
        self.bind(experiment)
        clock = time.perf_counter()
        self.simulator.setup()
        truth = time.perf_counter() - clock
        clock = time.perf_counter()
        self.planner.setup(self.problem)
        built = time.perf_counter() - clock
        self.estimator.setup()
        clock = time.perf_counter()
        plan, timings = self.first_plan()
        self.adopt(plan, 0.0, 0.0)
        self.setup_seconds = {"truth": round(truth, 3), "planner_setup": round(built, 3),
                              "first_plan": round(time.perf_counter() - clock, 3)}
        if "global_phase" in timings:
            self.setup_seconds["global_phase"] = round(timings["global_phase"], 3)

    def first_plan(self) -> tuple[Plan, dict]:
        """The plan over [0, tf] before any data, for `plan_theta()`: the design `oed run` makes of the case's
        problem (at the planning sigma), by the same driver, `oed.design.optimize`, with the experiment's
        global phase (`Experiment.search`: the case's [design.search]; None, the planner's own starts). Its
        seed is the global phase's own, not the noise's: every noise seed starts from the same plan. Returns
        the plan and the driver's timings; `first_record` keeps its record (landscape included)."""
        problem = self.problem.at(self.plan_theta(), Window(0.0, self.horizon))
        made: list[Plan] = []  # the plans the planner made, in order: is the adopted one its last?
        result = multistart.optimize(problem, self.planner, is_set_up=True, search=self.experiment.search,
                                     on_start=lambda plan, report: made.append(plan))
        plan = result.plan
        if not plan.optimal:
            raise SolverError(f"the first plan failed ({plan.status} after {plan.iterations} iterations): an online "
                              f"experiment needs one to start")
        # the planner's multipliers belong to the last plan it made; a global-phase optimum taken as found
        # (`oed.design.as_found`) is not the planner's
        self.warm_is_last = bool(made) and plan is made[-1] and "as_found" not in plan.info
        self.first_record = PlanRecord(
            made_at=0.0, window=(plan.window.t0, plan.window.tf), theta=tuple(plan.theta.tolist()),
            status=plan.status, optimal=plan.optimal, iterations=plan.iterations, adopted=True,
            criterion=plan.criterion, criterion_hifi=plan.criteria_hifi.get(plan.criterion),
            criterion_model=plan.criteria_model.get(plan.criterion), landscape=result.landscape,
            polish=result.info.get("polish"))
        if result.landscape is None:
            log.info(f"first plan: the planner's own starts ({len(result.starts)}), no global phase")
        return plan, result.timings

    @property
    def done(self) -> bool:
        return len(self._segments) >= len(self.boundaries) - 1

    @property
    def segments(self) -> list[Segment]:
        return list(self._segments)

    # -- the plans -------------------------------------------------------------------------------

    def adopt(self, plan: Plan, begins: float, made_at: float) -> None:
        self.plans.append(plan)
        self.schedule.append((begins, len(self.plans) - 1, made_at))
        self.last_made = plan

    def active_plan(self, t: float) -> Plan:
        """The plan the vehicles follow from t on: the latest one acting by t."""
        acting = [i for begins, i, _ in self.schedule if begins <= t + TIME_TOLERANCE]
        return self.plans[acting[-1]]

    def made_at(self, plan: Plan) -> float:
        return next(made for _, i, made in self.schedule if self.plans[i] is plan)

    def sampling_sensors(self, plan: Plan) -> list[Sensor]:
        """The fleet along `plan` with the sensors' own sigmas: what the true system is measured with."""
        sensors, _ = self.problem.fleet_along(plan.trajectories)
        return [Sensor(s.path, sigma, s.name) for s, sigma in zip(sensors, self.experiment.sigmas)]

    def planning_sensors(self, plan: Plan) -> list[Sensor]:
        """The fleet along `plan` with the planning sigmas (sigma times `OnlineSettings.planning_scale`,
        sqrt(dt)): eq. 8 counts samples."""
        return self.problem.fleet_along(plan.trajectories)[0]

    # -- checkpoint and restore ------------------------------------------------------------------

    def checkpoint(self) -> tuple[dict, dict[str, np.ndarray]]:
        estimate = self.estimator.estimate
        arrays = dict(self.data.arrays("data_"))
        plans = []
        for i, plan in enumerate(self.plans):
            meta, plan_arrays = plan.to_record(f"plan{i}_")
            plans.append(meta)
            arrays.update(plan_arrays)
        warm = self.planner.warm_state() if self.warm_is_last else None
        for key, value in (warm or {}).items():
            arrays[f"warm_{key}"] = value
        state = {"segments": [s.to_dict() for s in self._segments], "given": self.given,
                 "estimate": None if estimate is None else estimate.to_dict(),
                 "plans": plans, "schedule": [list(s) for s in self.schedule],
                 "last_made": None if self.last_made is None else self.plans.index(self.last_made),
                 "warm": sorted(warm) if warm else None, "setup_seconds": self.setup_seconds,
                 "first_plan": None if self.first_record is None else self.first_record.to_dict()}
        return state, arrays

    def restore(self, experiment: Experiment, state: dict, arrays: dict[str, np.ndarray]) -> None:
        """Continue from a checkpoint: the same truth and noise, the planner rebuilt and warm as it was, the
        estimator with its data and last estimate, so the rest of the run is the uninterrupted run's."""
        self.bind(experiment)
        self._segments = [Segment.from_dict(s) for s in state["segments"]]
        self.data = Measurements.from_arrays(arrays, "data_")
        self.given = int(state["given"])
        self.setup_seconds = dict(state.get("setup_seconds", {}))
        first = state.get("first_plan")  # the first plan is never made again: it is in the checkpoint
        self.first_record = None if first is None else PlanRecord.from_dict(first)
        self.simulator.setup()
        self.simulator.resume_at(self.boundaries[len(self._segments)])
        self.planner.setup(self.problem)
        self.plans = [Plan.from_record(meta, arrays, f"plan{i}_") for i, meta in enumerate(state["plans"])]
        self.schedule = [(float(a), int(i), float(m)) for a, i, m in state["schedule"]]
        self.last_made = None if state["last_made"] is None else self.plans[state["last_made"]]
        if state.get("warm") and self.last_made is not None:
            self.planner.restore_warm_state(self.last_made, {k: arrays[f"warm_{k}"] for k in state["warm"]})
            self.warm_is_last = True
        self.estimator.setup()
        estimate = None if state["estimate"] is None else Estimate.from_dict(state["estimate"])
        self.estimator.restore(self.data.first(self.given), estimate)
        if self.estimator.estimate is not None:
            self.problem.remember(self.estimator.estimate.solution)

    # -- the result --------------------------------------------------------------------------------

    def result(self) -> tuple[dict, dict[str, np.ndarray]]:
        theta_true = np.asarray(self.settings.theta_true, dtype=float)
        estimate = self.estimator.estimate
        theta_hat = self.estimator.theta
        covariance = None if estimate is None or estimate.covariance is None else np.asarray(estimate.covariance)
        errors = None if covariance is None else np.sqrt(np.diag(covariance))
        truth_solution = self.problem.solve(theta_true)
        fim_true = sample_information(truth_solution, self.data)
        last = next((s.estimate.to_dict() for s in reversed(self._segments) if s.estimate is not None), None)
        sign, logdet = np.linalg.slogdet(fim_true)
        timed = [s.seconds for s in self._segments if "estimate" in s.seconds or "replan" in s.seconds]
        stages = sorted({k for s in timed for k in s if k not in ("measure", "total")})
        summary = {
            "strategy": self.name,
            "theta_true": theta_true.tolist(), "theta0": self.problem.theta.tolist(), "theta_hat": theta_hat.tolist(),
            "covariance": None if covariance is None else covariance.tolist(),
            "standard_errors": None if errors is None else errors.tolist(),
            "error": (theta_hat - theta_true).tolist(),
            "final_estimate": last, "converged": bool(last and last["success"]),
            "samples": len(self.data), "sigma": list(self.experiment.sigmas),
            "sample_every": self.settings.sample_every, "replan_times": list(self.settings.replan_times),
            "latency": self.settings.latency, "seed": self.settings.seed,
            "criterion": self.problem.criterion.name,
            "fim_true": fim_true.tolist(),
            "criteria_hifi": self.problem.criteria_values(fim_true),
            "log10_det_fim_true": logdet / math.log(10) if sign > 0 else None,
            "plans": [{"made_at": made, "acts_from": begins, "window": [self.plans[i].window.t0,
                                                                        self.plans[i].window.tf],
                       "theta": self.plans[i].theta.tolist(), "status": self.plans[i].status,
                       "iterations": self.plans[i].iterations,
                       "criterion_hifi": self.plans[i].criteria_hifi.get(self.plans[i].criterion)}
                      for begins, i, made in self.schedule],
            "first_plan": None if self.first_record is None else self.first_record.to_dict(),
            "segments": [s.to_dict() for s in self._segments],
            "timing": {"setup": self.setup_seconds,
                       "median_segment_seconds": statistics.median(s["total"] for s in timed) if timed else None,
                       "median_seconds": {k: statistics.median(s.get(k, 0.0) for s in timed) for k in stages}},
            "discretization": {"design": truth_solution.discretization.describe(),
                               "truth": _describe(getattr(self.simulator, "solution", None))},
        }
        model_solution = estimate.solution if estimate is not None else self.problem.solve(self.problem.theta)
        times, positions, which = self.executed_paths()
        estimates = [(0.0, self.problem.theta, None)] + [(s.t, np.array(s.theta_hat), s.covariance)
                                                        for s in self._segments if s.estimate is not None]
        m = theta_true.size
        arrays = {**self.data.arrays("data_"),
                  "model_values": model_solution.evaluate(self.data.positions, self.data.times).y
                  if len(self.data) else np.zeros(0),
                  "path_times": times, "path_positions": positions, "path_segment": which,
                  "names": np.array(self.problem.names),
                  "estimate_times": np.array([e[0] for e in estimates]),
                  "estimate_theta": np.array([e[1] for e in estimates]).reshape(-1, m),
                  "estimate_covariance": np.array([np.full((m, m), np.nan) if e[2] is None else np.array(e[2])
                                                   for e in estimates]).reshape(-1, m, m),
                  "theta_true": theta_true, "fim_true": fim_true,
                  "first_plan_times": self.plans[0].times, "first_plan_positions": self.plans[0].positions}
        return summary, arrays

    def executed_paths(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The designed vehicles' positions along the plans they followed: times (K,), (N, K, d), segment (K,)."""
        times, positions, which = [], [], []
        n, d = len(self.problem.names), self.problem.model.domain.dim
        if not self._segments:
            return np.zeros(0), np.zeros((n, 0, d)), np.zeros(0, dtype=int)
        for k, (t0, t1) in enumerate(zip(self.boundaries[:len(self._segments)], self.boundaries[1:])):
            plan = self.active_plan(t0)
            t = np.linspace(t0, t1, PATH_SAMPLES)
            times.append(t)
            positions.append(np.stack([plan.path(name).position(t) for name in plan.names]))
            which.append(np.full(t.size, k))
        return np.concatenate(times), np.concatenate(positions, axis=1), np.concatenate(which)


def _describe(solution) -> str | None:
    discretization = getattr(solution, "discretization", None)
    return discretization.describe() if discretization is not None else None


def _fmt(theta) -> str:
    return "(" + ", ".join(f"{v:.6g}" for v in np.asarray(theta)) + ")"
