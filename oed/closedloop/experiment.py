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
module holds the case file's ``[online]`` table (`OnlineSettings`), the re-plan's global phase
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
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from oed.cases.case import FROM_CASE, design_problem, planner_from_case, planner_table, renamed
from oed.cases.run_options import resolve_search
from oed.core.validate import integer, no_unknown_keys, number, table, text, vector
from oed.closedloop.robust_replan import DEFAULT_REPLAN_SAMPLES, check_first_plan, check_replan, first_plan_is_robust
from oed.closedloop.strategy import Moment
from oed.core.robust import MAX_SAMPLES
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


# -- the [online] table -----------------------------------------------------------------------------

ONLINE_KEYS = {"theta_true", "replan_every", "replan_times", "sample_every", "latency", "seed", "strategy",
               "simulator", "estimator", "search", "replan_robust", "replan_samples"}
DEFAULT_SIMULATOR = "pde"
DEFAULT_ESTIMATOR = "least_squares"
DEFAULT_STRATEGY = "interlaced"
DEFAULT_REPLAN_EVERY = 0.1  # fraction of the horizon (section 6.3 does not say; our choice)
DEFAULT_SAMPLE_EVERY = 0.01  # fraction of the horizon (not stated in the paper; our choice)
#: bounds on the work of one run, checked before any solve: every segment re-plans and re-estimates (about
#: a second each), and each sensor's samples are held in memory and fitted together
MAX_SEGMENTS = 1000
WARN_SEGMENTS = 100  # beyond, a run takes minutes: its cost is stated first
MAX_SAMPLES_PER_SENSOR = 100_000
# keys the loop passes to the simulator and estimator itself; a plugin table must not repeat them
_GIVEN = {"simulator": {"theta_true", "sample_every", "seed", "horizon", "actuators", "model_factory"},
          "estimator": {"model", "theta0", "horizon", "actuators"}}


#: the re-plan's global phase unless the case's [online.search] says otherwise: small, so that a re-plan
#: stays fast (15 SLSQP iterations per start, the best 2 groups converged, no basin hopping, one polish);
#: its starts, grid and seed are the strategy's basin rule's (`oed.closedloop.basin.BasinOptions`)
REPLAN_SEARCH = SearchOptions(starts=12, segments=10, iterations=15, converge=2, hop_from=0, hops=0, polish=1)
#: the basin rule's own settings, not [online.search]'s
_BASIN_SETS = {"starts": "basin_starts", "segments": "basin_segments", "seed": "basin_seed"}


@dataclass(frozen=True)
class OnlineSettings:
    """The case's [online] table, checked (docs/case-files.md).

    `boundaries` are the segment ends 0 = t_0 < t_1 < ... < t_K = tf: the
    re-plan times plus the two ends of the horizon. `latency` is in segments:
    0, a plan made from data up to t_k acts at t_k (the paper); 1, it acts at
    t_k+1 and the vehicles follow the previous plan meanwhile.
    """

    theta_true: np.ndarray
    boundaries: tuple[float, ...]
    sample_every: float
    latency: int
    seed: int
    strategy: str
    simulator: tuple[str, dict]
    estimator: tuple[str, dict]
    strategy_options: dict = field(default_factory=dict)  # the [online.strategy] table without its name
    #: the global phase of a re-plan's basin rule: the case's [online.search] (`replan_search`)
    replan_search: SearchOptions = REPLAN_SEARCH
    #: ``replan_robust``: each re-plan a robust design over N(theta_hat, inv(M)) of `replan_samples` samples
    #: (`oed.closedloop.robust_replan`); no effect for a strategy that does not re-plan
    replan_robust: bool = False
    replan_samples: int = DEFAULT_REPLAN_SAMPLES

    @property
    def replan_times(self) -> tuple[float, ...]:
        return self.boundaries[1:-1]

    @property
    def planning_scale(self) -> float:
        """sqrt(dt), dt = sample_every: a sensor of sigma plans with sigma sqrt(dt), so that eq. 8 over a
        window counts the samples taken there (module docstring); the samples keep sigma."""
        return math.sqrt(self.sample_every)


def online_settings(case, registry, seed: int | None = None) -> OnlineSettings:
    """The [online] table of a case, every field checked; `seed` (e.g. --seed) replaces online.seed."""
    if not case.online:
        raise InputError("online", "required: the [online] table (theta_true, replan_every, sample_every, ...; "
                         "docs/case-files.md)")
    data = case.online
    no_unknown_keys(data, ONLINE_KEYS, "online")
    tf = case.horizon
    if "theta_true" not in data:
        raise InputError("online.theta_true", "required: the parameters of the true system")
    theta_true = case.model.check_theta(vector(data["theta_true"], "online.theta_true"), "online.theta_true")
    case.model.check_admissible(theta_true, "online.theta_true")
    inner = _replan_times(data, tf)
    sample_every = number(data.get("sample_every", DEFAULT_SAMPLE_EVERY * tf), "online.sample_every", low=0.0,
                          low_open=True)
    if not tf / MAX_SAMPLES_PER_SENSOR <= sample_every <= tf:
        raise InputError("online.sample_every", f"must lie in [{tf / MAX_SAMPLES_PER_SENSOR:g}, {tf:g}] (the "
                         f"horizon / {MAX_SAMPLES_PER_SENSOR}, at most {MAX_SAMPLES_PER_SENSOR} samples per "
                         f"sensor, to the horizon), got {sample_every:g}")
    latency = integer(data.get("latency", 0), "online.latency", low=0, high=1,
                      note="0: a plan acts at once, as in the paper; 1: one segment later")
    chosen = integer(data.get("seed", 0) if seed is None else seed, "--seed" if seed is not None else "online.seed",
                     low=0)
    strategy, strategy_options = _strategy(data, registry)
    parts = {kind: _component(data, kind, default, registry)
             for kind, default in (("simulator", DEFAULT_SIMULATOR), ("estimator", DEFAULT_ESTIMATOR))}
    robust, samples = _replan_robust(data)
    return OnlineSettings(theta_true, (0.0, *inner, float(tf)), float(sample_every), int(latency), int(chosen),
                          strategy, parts["simulator"], parts["estimator"], strategy_options, replan_search(case),
                          robust, samples)


def _replan_robust(data: dict) -> tuple[bool, int]:
    """online.replan_robust (true or false) and online.replan_samples (K, only with replan_robust = true)."""
    robust = data.get("replan_robust", False)
    if not isinstance(robust, bool):
        raise InputError("online.replan_robust", f"must be true or false (each re-plan robust over the "
                         f"estimate's normal distribution), got {robust!r}")
    if "replan_samples" in data and not robust:
        raise InputError("online.replan_samples", "applies only with online.replan_robust = true")
    samples = integer(data.get("replan_samples", DEFAULT_REPLAN_SAMPLES), "online.replan_samples", 1, MAX_SAMPLES,
                      note="samples of the estimate's normal distribution per re-plan")
    return robust, samples


def _replan_times(data: dict, tf: float) -> list[float]:
    """The re-plan times inside (0, tf): online.replan_times as given, or every online.replan_every."""
    if "replan_every" in data and "replan_times" in data:
        raise InputError("online.replan_times", "give either replan_every or replan_times, not both")
    if "replan_times" in data:
        times = vector(data["replan_times"], "online.replan_times") if data["replan_times"] else np.zeros(0)
        if np.any(times <= 0) or np.any(times >= tf) or np.any(np.diff(times) <= 0):
            raise InputError("online.replan_times", f"must increase strictly inside the horizon (0, {tf:g}), "
                             f"got {times.tolist()}")
        if times.size >= MAX_SEGMENTS:
            raise InputError("online.replan_times", f"may hold at most {MAX_SEGMENTS - 1} times (at most "
                             f"{MAX_SEGMENTS} segments), got {times.size}")
        return [float(t) for t in times]
    every = number(data.get("replan_every", DEFAULT_REPLAN_EVERY * tf), "online.replan_every", low=0.0,
                   low_open=True)
    if not tf / MAX_SEGMENTS <= every <= tf:
        raise InputError("online.replan_every", f"must lie in [{tf / MAX_SEGMENTS:g}, {tf:g}] (the horizon / "
                         f"{MAX_SEGMENTS}, at most {MAX_SEGMENTS} segments, to the horizon), got {every:g}")
    count = int(math.floor(tf / every * (1 + 1e-12)))
    inner = [float(f"{k * every:.12g}") for k in range(1, count + 1)]
    return [t for t in inner if t < tf * (1 - 1e-12)]


def _strategy(data: dict, registry) -> tuple[str, dict]:
    """online.strategy: a name, or a table [online.strategy] of its name and the strategy's options."""
    strategy = data.get("strategy", DEFAULT_STRATEGY)
    strategy_options, strategy_field = {}, "online.strategy"
    if isinstance(strategy, dict):  # [online.strategy]: name and the strategy's options (e.g. the basin rule)
        strategy_options = dict(strategy)
        strategy = strategy_options.pop("name", DEFAULT_STRATEGY)
        strategy_field = "online.strategy.name"
    strategy = text(strategy, strategy_field)
    registry.get("strategies", strategy, strategy_field)
    return strategy, strategy_options


def _component(data: dict, kind: str, default: str, registry) -> tuple[str, dict]:
    """[online.simulator] or [online.estimator]: the plugin's name and its options (not those the loop sets)."""
    options = dict(table(data, kind, where="online"))
    name = options.pop("name", default)
    registry.get(f"{kind}s", name, f"online.{kind}.name")
    for key in options:
        if key in _GIVEN[kind]:
            raise InputError(f"online.{kind}.{key}", "is set by the experiment (from [online], [model] and "
                             "[horizon]); give it there")
    return name, options


def replan_search(case) -> SearchOptions:
    """[online.search]: the global phase a re-plan's basin rule runs (`REPLAN_SEARCH` with the table's
    values; the keys of [design.search] but `enabled`, `starts`, `segments` and `seed`, which are the basin
    rule's [online.strategy] basin_starts, basin_segments and basin_seed)."""
    given = dict(table(case.online or {}, "search", where="online"))
    for key, instead in _BASIN_SETS.items():
        if key in given:
            raise InputError(f"online.search.{key}", f"is the basin rule's: give [online.strategy] {instead}")
    allowed = {f.name for f in dataclasses.fields(SearchOptions)} - set(_BASIN_SETS)
    no_unknown_keys(given, allowed, "online.search")
    try:
        return dataclasses.replace(REPLAN_SEARCH, **given)
    except InputError as exc:  # SearchOptions names its fields search.*; say it as the case does
        raise renamed(exc, "search", "online.search") from None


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
