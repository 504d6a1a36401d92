"""A case file's [online] table, checked when the case is read (`OnlineSettings`, `Case.online`; docs/case-files.md).

The online experiment itself (`oed.closedloop.experiment`) is built from these settings and the case's [design].
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from oed.core.robust import MAX_SAMPLES
from oed.core.validate import integer, no_unknown_keys, number, renamed, table, text, vector
from oed.design.search import SearchOptions
from oed.errors import InputError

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


DEFAULT_REPLAN_SAMPLES = 8  # samples of the estimate's distribution per robust re-plan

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


def read_online(case_data: dict, model, horizon: float, registry) -> OnlineSettings | None:
    """The [online] table of a case's TOML data, every field checked against the case's model and horizon; None
    when the case has none (or an empty one)."""
    data = table(case_data, "online")
    if not data:
        return None
    no_unknown_keys(data, ONLINE_KEYS, "online")
    tf = horizon
    if "theta_true" not in data:
        raise InputError("online.theta_true", "required: the parameters of the true system")
    theta_true = model.check_theta(vector(data["theta_true"], "online.theta_true"), "online.theta_true")
    model.check_admissible(theta_true, "online.theta_true")
    inner = _replan_times(data, tf)
    sample_every = number(data.get("sample_every", DEFAULT_SAMPLE_EVERY * tf), "online.sample_every", low=0.0,
                          low_open=True)
    if not tf / MAX_SAMPLES_PER_SENSOR <= sample_every <= tf:
        raise InputError("online.sample_every", f"must lie in [{tf / MAX_SAMPLES_PER_SENSOR:g}, {tf:g}] (the "
                         f"horizon / {MAX_SAMPLES_PER_SENSOR}, at most {MAX_SAMPLES_PER_SENSOR} samples per "
                         f"sensor, to the horizon), got {sample_every:g}")
    latency = integer(data.get("latency", 0), "online.latency", low=0, high=1,
                      note="0: a plan acts at once, as in the paper; 1: one segment later")
    seed = integer(data.get("seed", 0), "online.seed", low=0)
    strategy, strategy_options = _strategy(data, registry)
    parts = {kind: _component(data, kind, default, registry)
             for kind, default in (("simulator", DEFAULT_SIMULATOR), ("estimator", DEFAULT_ESTIMATOR))}
    robust, samples = _replan_robust(data)
    return OnlineSettings(theta_true, (0.0, *inner, float(tf)), float(sample_every), int(latency), int(seed),
                          strategy, parts["simulator"], parts["estimator"], strategy_options, _replan_search(data),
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


def _replan_search(data: dict) -> SearchOptions:
    """[online.search]: the global phase a re-plan's basin rule runs (`REPLAN_SEARCH` with the table's
    values; the keys of [design.search] but `enabled`, `starts`, `segments` and `seed`, which are the basin
    rule's [online.strategy] basin_starts, basin_segments and basin_seed)."""
    given = dict(table(data, "search", where="online"))
    for key, instead in _BASIN_SETS.items():
        if key in given:
            raise InputError(f"online.search.{key}", f"is the basin rule's: give [online.strategy] {instead}")
    allowed = {f.name for f in dataclasses.fields(SearchOptions)} - set(_BASIN_SETS)
    no_unknown_keys(given, allowed, "online.search")
    try:
        return dataclasses.replace(REPLAN_SEARCH, **given)
    except InputError as exc:  # SearchOptions names its fields search.*; say it as the case does
        raise renamed(exc, "search", "online.search") from None
