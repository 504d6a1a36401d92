"""The online experiment of section 5: its interfaces, the data they exchange, and the case's [online] table.

Section 5.2's interlaced scheme is a loop over segments [t_k, t_k+1] of the
horizon, of three components, each with one lifecycle (configure, ``setup()``,
then ``make_step(...)`` once per segment)::

    planner    oed.design.planner.Planner  trajectories for an estimate of theta over the rest [t_k, tf]
    simulator  Simulator            the true system, measured along the vehicles' actual paths (eq. 4, sampled)
    estimator  Estimator            theta re-estimated from all data so far (eqs. 44-45)

A strategy (`oed.closedloop.strategy.Strategy`) decides for which theta each plan is made, when theta
is re-estimated and how a re-plan may change basin; the loop (`oed.closedloop.loop.Loop`) runs the
components through its stages (`oed.closedloop.stages`), one segment per ``make_step()``: measure along the
active plan, estimate, re-plan. Each interface has its module (`oed.closedloop.simulator`,
`oed.closedloop.estimator`, `oed.closedloop.strategy`; the samples are `oed.closedloop.measurements`); this
module gives the case's ``[online]`` settings (`OnlineSettings`, read with the case by
`oed.cases.online_table`; `online_settings` with a ``--seed``), the re-plan's global phase
(``[online.search]``, `replan_search`) and the assembly of an `Experiment` from a case, every field checked
before any solve. The run itself (run folder, checkpoints, resume, Ctrl-C, results) is
`oed.closedloop.online_run`.

One scale for past and planned information. The estimator's data are samples
every dt = ``sample_every`` with noise sigma each; their Fisher information is
`sample_information` (a sum over samples). Eq. 8 integrates over time, so a
sensor of sigma has (1/dt) times less information per unit time there than its
samples carry. The experiment therefore plans with sensors of sigma sqrt(dt)
(`OnlineSettings.planning_scale`, `Experiment.problem`): eq. 8 of the remaining window then counts the samples
the plan will take (to first order in dt, `oed_online.measurements`), and the
prior, the information of the data so far at theta_hat, is added in the same
unit.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from oed.cases.case import FROM_CASE, design_problem, planner_from_case, planner_table, renamed
from oed.cases.online_table import (DEFAULT_ESTIMATOR, DEFAULT_REPLAN_EVERY, DEFAULT_SAMPLE_EVERY,  # noqa: F401
                                    DEFAULT_SIMULATOR, DEFAULT_STRATEGY, MAX_SAMPLES_PER_SENSOR, MAX_SEGMENTS,
                                    ONLINE_KEYS, REPLAN_SEARCH, WARN_SEGMENTS, OnlineSettings)
from oed.cases.run_options import resolve_search
from oed.core.validate import integer
from oed.closedloop.robust_replan import check_first_plan, check_replan, first_plan_is_robust
from oed.closedloop.strategy import Moment
from oed.design.search import SearchOptions
from oed.errors import InputError

if TYPE_CHECKING:
    from oed.closedloop.strategy import Strategy
    from oed.cases.case import Case
    from oed.closedloop.estimator import Estimator
    from oed.design.planner import Planner
    from oed.core.problem import DesignProblem
    from oed.closedloop.simulator import Simulator

__all__ = ["Experiment", "OnlineSettings", "REPLAN_SEARCH", "build_experiment", "online_settings", "replan_search"]


log = logging.getLogger("oed")


def online_settings(case, registry=None, seed: int | None = None) -> OnlineSettings:
    """The case's [online] settings (`Case.online`, checked when the case was read); `seed` (e.g. --seed)
    replaces online.seed."""
    if case.online is None:
        raise InputError("online", "required: the [online] table (theta_true, replan_every, sample_every, ...; "
                         "docs/case-files.md)")
    if seed is None:
        return case.online
    return dataclasses.replace(case.online, seed=int(integer(seed, "--seed", low=0)))


def replan_search(case) -> SearchOptions:
    """[online.search]: the global phase a re-plan's basin rule runs (`OnlineSettings.replan_search`;
    `REPLAN_SEARCH` without an [online] table)."""
    return REPLAN_SEARCH if case.online is None else case.online.replan_search


# -- the experiment ----------------------------------------------------------------------------------


@dataclass
class Experiment:
    """Everything an online run needs, built from a case and checked, nothing solved yet.

    `problem` is the case's design problem with each sensor's sigma scaled by
    `settings.planning_scale` (sqrt(sample_every)), so that eq. 8 counts samples
    (module docstring); `sigmas` are the sensors' own, for the samples.
    """

    case: Case
    settings: OnlineSettings
    problem: DesignProblem
    planner: Planner  # not yet set up
    simulator: Simulator
    estimator: Estimator
    strategy: "Strategy"  # what the strategy decides; the loop, `oed.closedloop.loop.Loop(experiment)`, runs it
    sigmas: tuple[float, ...]
    #: the global phase of the first plan (`oed.design.search.SearchOptions`: the case's [design.search], as `oed run`
    #: runs it), None: the planner's own starts only (enabled = false, `oed online --no-search`)
    search: "SearchOptions | None" = None

    @property
    def horizon(self) -> float:
        return self.settings.boundaries[-1]


def build_experiment(case, registry, seed: int | None = None, search=FROM_CASE) -> Experiment:
    """The experiment a case describes ([online] and [design]), every field checked before any solve.

    `search`: the first plan's global phase, by default the case's `[design.search]` (on unless
    `enabled = false`, as for `oed run`); None: the planner's own starts only; or `oed.design.search.SearchOptions`."""
    settings = online_settings(case, registry, seed)
    segments = len(settings.boundaries) - 1
    if segments > WARN_SEGMENTS:  # allowed, but say what it costs before the first of them
        low, high = segments * 0.3 / 60, segments * 3 / 60
        log.warning(f"online: {segments} segments, each a re-estimate and a re-plan (measured: 0.3 s each on an "
                    f"8 x 8 grid, 3 s for cases/fig10.toml): expect about {low:.0f} to {high:.0f} minutes; a larger "
                    f"online.replan_every runs fewer")
    search = resolve_search(case, search)
    problem = design_problem(case, registry, sigma_scale=settings.planning_scale, scaled_by="online.sample_every")
    planner = planner_from_case(case, registry)
    planner.require_available(f"{planner_table(case)[0]}.solver")
    planner.check_regions(problem)  # a region the planner cannot keep its paths in is refused before any solve
    strategy = registry.create("strategies", settings.strategy, "online.strategy", settings.strategy_options)
    _check_robust(problem, planner, search, settings, strategy)

    def truth_model(**grid):  # the case's model on the simulator's grid, its memory checked before any solve
        try:
            model = registry.create("models", case.model_name, "online.simulator.grid",
                                    {**case.model_options, **grid})
            model.check_memory({key: "online.simulator.grid" if key in grid else "grid" for key in
                                {**case.model_options, **grid}})
            model.check_time_step(case.horizon, {key: "online.simulator.grid" if key in grid else "grid"
                                                 for key in {**case.model_options, **grid}})
            return model
        except InputError as exc:  # an option of the simulator's grid is named there
            key = exc.field[len("model."):].split(".")[0] if exc.field.startswith("model.") else None
            raise (renamed(exc, "model", "online.simulator.grid") if key in grid else exc) from None

    name, options = settings.simulator
    simulator = _renamed(lambda: registry.create(
        "simulators", name, "online.simulator", options, truth_model, tuple(settings.theta_true),
        given={"sample_every": settings.sample_every, "seed": settings.seed, "horizon": case.horizon,
               "actuators": tuple(case.actuators)}))
    name, options = settings.estimator
    estimator = _renamed(lambda: registry.create(
        "estimators", name, "online.estimator", options, case.model,
        given={"theta0": tuple(case.theta), "horizon": case.horizon, "actuators": tuple(case.actuators)}))
    sigmas = tuple(float(s.sigma) for s in case.sensors)
    return Experiment(case, settings, problem, planner, simulator, estimator, strategy, sigmas, search)


#: the fields of the online components said as the case file says them: what the experiment gives a component
#: (the truth, the sampling, the seed; the first estimate, the case's theta^0) and the component's own options
COMPONENT_FIELDS = (("simulator.theta_true", "online.theta_true"), ("simulator.sample_every", "online.sample_every"),
                    ("simulator.seed", "online.seed"), ("simulator", "online.simulator"),
                    ("estimator.theta0", "model.theta"), ("estimator", "online.estimator"))


def _check_robust(problem, planner, search, settings: OnlineSettings, strategy) -> None:
    """The robust first plan's refusals (`oed.design.robust.check_planner`) and the robust re-plans'
    (`oed.closedloop.robust_replan.check_replan`), before any solve."""
    theta0 = np.asarray(problem.theta, dtype=float)
    first = strategy.plan_theta(Moment(0.0, settings.boundaries[-1], theta0, theta0, settings.theta_true))
    if first_plan_is_robust(problem, first):
        check_first_plan(problem, planner, search)
    if settings.replan_robust and strategy.replans:
        check_replan(problem)


def _renamed(build):
    """`build()`, its InputError's field said as the case file says it (`COMPONENT_FIELDS`, by `renamed`)."""
    try:
        return build()
    except InputError as exc:
        for prefix, alias in COMPONENT_FIELDS:
            if (said := renamed(exc, prefix, alias)) is not exc:
                raise said from None
        raise
