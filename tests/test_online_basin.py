"""The basin rule of the online re-plan (`oed.closedloop.basin`: the policy `BasinOptions`, the rule `BasinRule`).

At a re-plan a small cheap global phase runs from where the vehicles are; when the plan the re-plan would
start from is behind its best by more than the threshold, the polish starts from that best. Truths: the
criterion of each plan computed here from the FIM of eq. 8 over the window at the new estimate plus the
prior (not through the rule's own code), a landscape of 24 starts (twice the rule's 12) saying which
basins exist, and the planner's polish from either start at high fidelity.

Constructed case: the coarse online case (tests/support.py) with a truth far from theta^0, (0.5, -0.2, 0.1);
after the first segment (t = 0.25, estimate from 15 samples) the D-criterion over [0.25, 1] on 10 intervals
of constant control has two basins, -52.315 and -52.191 (a local optimum, 0.12 worse: det M 12% smaller).
A plan on the worse optimum is a warm plan in a worse basin: the rule fires; on the better one it does not.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from oed.api import load_case as load_checked_case
from oed.cases.case import load_case
from oed.closedloop.experiment import build_experiment
from oed.closedloop.basin import BasinOptions, relative_change
from oed.closedloop.loop import Loop
from oed.closedloop.records import Segment
from oed.closedloop.stages import information_so_far
from oed.core.fim import fisher_information
from oed.core.geometry import Window
from oed.design.planner import Guess, Plan
from oed.design.search import SearchOptions, global_phase, path_distance
from oed.errors import InputError
from oed.plugins import default_registry
from support import ONLINE_TINY

FAR = ONLINE_TINY.replace("theta_true = [0.15, 0.5, 0.7]", "theta_true = [0.5, -0.2, 0.1]")
REGISTRY = default_registry()


def experiment_of(tmp_path, text: str):
    path = tmp_path / "case.toml"
    path.write_text(text)
    return build_experiment(load_case(path, REGISTRY), REGISTRY)


def load_case_text(tmp_path, text: str):
    """The case as `oed.load_case` reads it: its [design] and [online] tables checked."""
    path = tmp_path / "case.toml"
    path.write_text(text)
    return load_checked_case(path, REGISTRY)


def with_strategy(table: str) -> str:
    return FAR.replace('strategy = "interlaced"\n', "") + f"[online.strategy]\n{table}\n"


# -- options ------------------------------------------------------------------------------------

@pytest.mark.parametrize("options, field, words", [
    ({"basin": "cold"}, "online.strategy.basin", "one of global, warm"),
    ({"basin_threshold": -0.1}, "online.strategy.basin_threshold", ">= 0"),
    ({"basin_threshold": math.inf}, "online.strategy.basin_threshold", ">= 0"),
    ({"basin_threshold": True}, "online.strategy.basin_threshold", ">= 0"),
    ({"basin_starts": 0}, "online.strategy.basin_starts", "[1, 10000]"),
    ({"basin_segments": 2.5}, "online.strategy.basin_segments", "[1, 1000]"),
    ({"basin_seed": -1}, "online.strategy.basin_seed", "[0, 2147483648]"),
    ({"basin_trigger": -0.01}, "online.strategy.basin_trigger", ">= 0"),
    ({"basin_trigger": "often"}, "online.strategy.basin_trigger", ">= 0"),
])
def test_bad_basin_options_name_the_field_and_the_allowed_range(options, field, words):
    with pytest.raises(InputError) as caught:
        BasinOptions(**options)
    assert caught.value.field == field and words in caught.value.message


def test_the_strategy_table_of_a_case_is_checked_before_any_solve(tmp_path):
    with pytest.raises(InputError) as caught:  # a range, from the dataclass
        experiment_of(tmp_path, with_strategy('name = "interlaced"\nbasin_threshold = -1'))
    assert caught.value.field == "online.strategy.basin_threshold"
    with pytest.raises(InputError) as caught:  # a type, from the declared annotation
        experiment_of(tmp_path, with_strategy('name = "interlaced"\nbasin_starts = "many"'))
    assert caught.value.field == "online.strategy.basin_starts"
    with pytest.raises(InputError) as caught:  # a misspelt name, with the allowed ones
        experiment_of(tmp_path, with_strategy('name = "interlaced"\nbasin_treshold = 0.1'))
    assert caught.value.field == "online.strategy.basin_treshold" and "basin_threshold" in caught.value.message
    with pytest.raises(InputError) as caught:  # a strategy that never re-plans takes none
        experiment_of(tmp_path, with_strategy('name = "open_loop"\nbasin = "warm"'))
    assert caught.value.field == "online.strategy.basin" and "allowed: none" in caught.value.message
    with pytest.raises(InputError) as caught:
        experiment_of(tmp_path, with_strategy('name = "interleaved"'))
    assert caught.value.field == "online.strategy.name" and "interlaced" in caught.value.message

    default = experiment_of(tmp_path, FAR).strategy  # the string form: the defaults, the rule on
    assert default.basin_rule == BasinOptions()
    warm = experiment_of(tmp_path, with_strategy('name = "interlaced"\nbasin = "warm"')).strategy
    assert warm.basin_rule is None  # always warm: the scheme without the rule
    tuned = experiment_of(tmp_path, with_strategy('name = "interlaced"\nbasin_threshold = 0.2\nbasin_starts = 6'))
    assert tuned.strategy.basin_rule == BasinOptions(basin_threshold=0.2, basin_starts=6)


# -- the rule -----------------------------------------------------------------------------------

def plan_on(optimum, theta, window: Window) -> Plan:
    """A plan whose paths are the optimum's knots (linear between them), as a previous re-plan would leave."""
    knots = np.asarray(optimum.knots)
    dt = np.diff(optimum.times)
    controls = tuple(np.vstack([np.diff(k, axis=0)[:1], np.diff(k, axis=0)]) / dt[0] for k in knots)
    m = len(theta)
    return Plan(window, optimum.times, ("s1", "s2", "s3"), ("sensor",) * 3, tuple(knots), controls, knots,
                np.asarray(theta), "D", "constructed", True, 0, np.eye(m), np.eye(m), {}, {})


def psi_here(problem, plan: Plan, theta, window: Window, prior) -> float:
    """-log det of eq. 8 along the plan over the window at theta, plus the prior (computed from the FIM)."""
    sensors, _ = problem.fleet_along(plan.trajectories)
    fim = fisher_information(problem.solve(theta), sensors, window) + prior
    sign, logdet = np.linalg.slogdet(fim)
    assert sign > 0
    return -logdet


class Recorder(logging.Handler):
    def __init__(self):
        super().__init__(logging.INFO)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


def test_the_rule_changes_basin_from_a_worse_one_and_keeps_the_best(tmp_path, monkeypatch):
    experiment = experiment_of(tmp_path, FAR)
    strategy = experiment.strategy
    loop = Loop(experiment)
    loop.setup()
    strategy.replans = False  # the first segment measured and estimated; its re-plan made by hand below
    loop.make_step()
    del strategy.replans
    theta = loop.estimator.theta
    window = Window(0.25, 1.0)
    start = loop.schedule.active(0.25).state_at(0.25)
    solution = loop.problem.solve(theta)
    prior = information_so_far(loop.estimator.estimate, loop.data, theta, solution)
    problem = loop.problem
    rule = loop.replanning.basin
    last = loop.last_global_theta()  # the first plan's theta: its global phase ran there

    here = rule.problem_from(start)
    np.testing.assert_allclose(here.starts(), np.array(start), atol=1e-12)
    here.remember(solution)
    landscape = global_phase(here, SearchOptions(starts=24, segments=10, seed=0), theta=theta, window=window,
                             prior=prior).landscape
    best, worse = landscape.optima[0], landscape.optima[1]
    threshold = strategy.basin_rule.basin_threshold
    assert worse.psi - best.psi > 10 * threshold  # two basins, the second clearly worse (precondition)
    roles = ("sensor",) * 3
    assert path_distance(best.knots, worse.knots, roles) > 0.1  # and elsewhere

    # a warm plan in the worse basin: the rule fires, and hands the polish a start in the better basin
    in_worse = plan_on(worse, theta, window)
    warm_psi = psi_here(problem, in_worse, theta, window, prior)
    assert warm_psi == pytest.approx(worse.psi, abs=1e-9)  # the landscape's Psi is eq. 8 at high fidelity
    record, start_from = rule.step(1, theta, window, start, prior, in_worse, last)
    assert record.changed and record.rule == "global" and record.threshold == threshold
    assert record.warm_psi == pytest.approx(warm_psi, abs=1e-9)
    assert record.global_psi == pytest.approx(best.psi, abs=1e-3)  # 12 starts find the best basin here
    assert record.gap == pytest.approx(warm_psi - record.global_psi, abs=1e-12) and record.gap > threshold
    assert record.starts == 12 and record.seconds > 0
    assert isinstance(start_from, Guess)
    assert path_distance(np.array(start_from.states), best.knots, roles) < 0.05
    polished = loop.planner.make_step(theta, window, start, prior, start_from)
    assert polished.optimal and polished.value_hifi < warm_psi - 10 * threshold

    # the plan already best: the rule keeps it (the warm re-plan as without the rule)
    in_best = plan_on(best, theta, window)
    record, start_from = rule.step(1, theta, window, start, prior, in_best, last)
    assert not record.changed and start_from is in_best
    assert record.gap <= threshold and record.warm_psi == pytest.approx(psi_here(problem, in_best, theta, window,
                                                                                 prior), abs=1e-9)
    record, start_from = rule.step(1, theta, window, start, prior, polished, last)
    assert not record.changed and start_from is polished  # nor the polished plan of the better basin

    # no cheap model, or a global phase that fails: the warm re-plan, and the record says why
    import oed.design.search

    monkeypatch.setattr(oed.design.search, "global_phase", lambda *args, **kw: None)
    record, start_from = rule.step(1, theta, window, start, prior, in_worse, last)
    assert start_from is in_worse and not record.changed and record.global_psi is None
    assert record.note == "no cheap model of this problem" and "no global phase" in record.describe()

    def failing(*args, **kw):
        raise np.linalg.LinAlgError("singular matrix")

    monkeypatch.setattr(oed.design.search, "global_phase", failing)
    record, start_from = rule.step(1, theta, window, start, prior, in_worse, last)
    assert start_from is in_worse and not record.changed and "LinAlgError: singular matrix" in record.note
    monkeypatch.undo()

    # the loop's own re-plan at t = 0.5 records and logs the rule's word, and the record survives JSON
    seen = Recorder()
    logger = logging.getLogger("oed")
    level = logger.level
    logger.addHandler(seen)  # the logger's own handler: whatever another test did to propagation
    logger.setLevel(logging.INFO)
    try:
        segment = loop.make_step()
    finally:
        logger.removeHandler(seen)
        logger.setLevel(level)
    basin = segment.plan.basin
    assert basin is not None and basin.global_psi is not None and "basin" in segment.seconds
    assert f"re-plan at 0.5: {basin.describe()}" in seen.messages
    assert Segment.from_dict(segment.to_dict()).plan.basin == basin


def test_warm_strategy_makes_no_global_phase(tmp_path):
    experiment = experiment_of(tmp_path, with_strategy('name = "interlaced"\nbasin = "warm"').replace(
        "replan_every = 0.25", "replan_every = 0.5"))
    loop = Loop(experiment)
    loop.setup()
    assert loop.replanning.basin is None
    segment = loop.make_step()
    assert segment.plan is not None and segment.plan.optimal and segment.plan.basin is None
    assert "basin" not in segment.seconds


def test_relative_change_of_an_estimate():
    assert relative_change([1.0, -2.0, 0.0], [1.1, -2.0, 0.0]) == pytest.approx(0.1 / 1.1, rel=1e-15)
    assert relative_change([0.5, -0.2, 0.1], [0.5, -0.2, 0.1]) == 0.0
    assert relative_change([0.0, 0.3], [-0.3, 0.3]) == pytest.approx(1.0)  # a sign change is a full move


def test_a_re_plan_runs_the_global_phase_only_when_the_estimate_moved_past_the_trigger(tmp_path, monkeypatch):
    """After the first plan (its global phase at theta^0) an estimate within `basin_trigger` of theta^0 keeps
    the warm re-plan without a global phase; one beyond it runs one, and that re-plan's estimate becomes the
    reference of the next."""
    import oed.design.search

    experiment = experiment_of(tmp_path, FAR)
    loop = Loop(experiment)
    loop.setup()
    first = np.asarray(loop.first_record.theta)
    assert loop.first_record.landscape is not None  # the first plan ran the global phase
    last = loop.last_global_theta()
    np.testing.assert_array_equal(last, first)
    trigger = experiment.strategy.basin_rule.basin_trigger
    rule = loop.replanning.basin
    window = Window(0.25, 1.0)
    start = loop.schedule.active(0.25).state_at(0.25)
    warm = loop.schedule.last_made
    prior = 1e-3 * np.eye(first.size)

    calls = []
    real = oed.design.search.global_phase
    monkeypatch.setattr(oed.design.search, "global_phase", lambda *a, **kw: calls.append(1) or real(*a, **kw))
    near = first * (1 + 0.5 * trigger)
    record, start_from = rule.step(1, near, window, start, prior, warm, last)
    assert not calls and start_from is warm and record.global_psi is None and not record.changed
    assert "since the last global phase" in record.note and record.warm_psi is not None
    far = first * (1 + 3 * trigger)
    record, _ = rule.step(1, far, window, start, prior, warm, last)
    assert calls == [1] and record.global_psi is not None

    segment = loop.make_step()  # the loop's re-plan at t = 0.25, at an estimate far from theta^0
    assert relative_change(segment.plan.theta, first) > trigger and segment.plan.basin.global_psi is not None
    np.testing.assert_array_equal(loop.last_global_theta(), np.asarray(segment.plan.theta))


# -- the re-plan's global phase: the case's [online.search] ----------------------------------------------------

def test_the_replan_global_phase_comes_from_the_case(tmp_path):
    from oed.closedloop.experiment import REPLAN_SEARCH

    default = experiment_of(tmp_path, FAR)
    assert default.settings.replan_search == REPLAN_SEARCH  # no [online.search]: the small online phase
    # the policy sets the starts, grid and seed (the seed of re-plan k is basin_seed + k); the rest is the case's
    assert default.strategy.basin_rule.search_options(default.settings.replan_search, 3) == SearchOptions(
        starts=12, seed=3, segments=10, iterations=15, converge=2, hop_from=0, hops=0, polish=1)
    tuned = experiment_of(tmp_path, FAR + "[online.search]\niterations = 20\nconverge = 3\n")
    assert tuned.settings.replan_search == SearchOptions(starts=12, segments=10, iterations=20, converge=3, hop_from=0,
                                                hops=0, polish=1)
    loop = Loop(tuned)
    assert loop.replanning.basin.search == tuned.settings.replan_search
    for table, field, words in (("starts = 5", "online.search.starts", "basin_starts"),
                                ("seed = 1", "online.search.seed", "basin_seed"),
                                ("iterations = 0", "online.search.iterations", ">= 1"),
                                ("enabled = false", "online.search.enabled", "unknown key"),
                                ("iteration = 3", "online.search.iteration", "unknown key")):
        with pytest.raises(InputError) as caught:  # checked when the case is read, before any solve
            load_case_text(tmp_path, FAR + f"[online.search]\n{table}\n")
        assert caught.value.field == field and words in caught.value.message, (table, caught.value)
