"""A strategy written outside the plugin: a subclass of the core's `oed.closedloop.strategy.Strategy`, run by the
core's loop (`oed.closedloop.loop.Loop`) through an online experiment, given a `Case` (not a path).

The strategy here estimates at every segment but never re-plans (the vehicles follow the first plan, made
for theta^0). Truths: the sampling clock (t = dt, 2 dt, ..., tf on every sensor), the first plan's own
paths (where the samples were taken), the estimator's J^T J against the samples' FIM computed again from the
model at theta_hat (`sample_information`), and the estimate moved from theta^0 most of the way to theta_true
(the coarse model's bias against the finer truth is larger than the noise's standard errors).

Choices: the coarse case of tests/support.py (ONLINE_TINY: 11 x 11 nodes, 20 steps; truth 17 x 17, 60 steps),
two segments of 0.5, a sample every 0.05: the run takes a few seconds.
"""

from __future__ import annotations

import numpy as np

from oed import hookimpl
from oed.api import load_case
from oed.closedloop.experiment import build_experiment
from oed.closedloop.loop import Loop
from oed.closedloop.strategy import Moment, Strategy
from oed.closedloop.measurements import sample_information
from oed.closedloop.online_run import run_online
from oed.plugins import discover
from support import ONLINE_TINY

CASE = (ONLINE_TINY.replace('title = "online, coarse"', 'title = "online, coarse, one plan"')
        .replace("replan_every = 0.25", "replan_every = 0.5").replace("latency = 0\n", "")
        .replace('strategy = "interlaced"', 'strategy = "watch_only"'))
THETA_TRUE = np.array([0.15, 0.5, 0.7])


class WatchOnly(Strategy):
    """Estimate at every segment, never re-plan: theta_hat is watched, the vehicles keep the first plan."""

    name = "watch_only"
    replans = False

    def plan_theta(self, moment: Moment) -> np.ndarray:
        return np.asarray(moment.theta0, dtype=float)


class WatchOnlyPlugin:
    """The strategy's plugin, registered in this process as a notebook's would be (`oed.plugins.discover`)."""

    @hookimpl
    def oed_strategies(self):
        return {"watch_only": WatchOnly}


REGISTRY = discover(extra={"watch_only_plugin": WatchOnlyPlugin()})


def test_a_strategy_subclassing_the_core_loop_runs_an_experiment(tmp_path):
    path = tmp_path / "watch.toml"
    path.write_text(CASE)
    registry = REGISTRY
    case = load_case(path, registry, check_design=False)
    experiment = build_experiment(case, registry)
    assert isinstance(experiment.strategy, WatchOnly)
    loop = Loop(experiment)
    loop.setup()
    first = loop.schedule.active(0.0)
    np.testing.assert_array_equal(first.theta, [0.1, 0.6, 0.8])  # planned for theta^0
    segments = []
    while not loop.done:
        segments.append(loop.make_step())
    assert [(s.t0, s.t) for s in segments] == [(0.0, 0.5), (0.5, 1.0)]
    assert all(s.plan is None and s.estimate is not None and s.estimate.success for s in segments)
    assert len(loop.schedule.plans) == 1 and loop.schedule.active(0.9) is first

    data = loop.data
    for j, name in enumerate(first.names):  # every sensor sampled at dt, 2 dt, ..., tf along the first plan
        mine = data.of_sensor(j)
        np.testing.assert_allclose(mine.times, 0.05 * np.arange(1, 21), atol=1e-12)
        np.testing.assert_allclose(mine.positions, first.path(name).position(mine.times), atol=1e-12)

    estimate = experiment.estimator.estimate
    assert estimate.n_data == len(data) == 60
    again = sample_information(experiment.problem.model.solve(estimate.theta_hat, case.horizon, case.actuators),
                               data)
    np.testing.assert_allclose(estimate.information, again, rtol=1e-10)
    # the coarse model's bias against the finer truth (about 1e-2 here) exceeds the noise's standard errors
    # (about 1e-3), so the check is that the data moved theta from theta^0 most of the way to the truth
    assert np.all(np.abs(estimate.theta_hat - THETA_TRUE) < 0.2 * np.abs(first.theta - THETA_TRUE))


def test_run_online_takes_a_case(tmp_path):
    path = tmp_path / "watch.toml"
    path.write_text(CASE.replace("replan_every = 0.5", "replan_every = 1.0"))
    registry = REGISTRY
    run = run_online(load_case(path, registry, check_design=False), tmp_path / "out", registry=registry, plot=False)
    assert run.summary["status"] == "done" and run.summary["strategy"] == "watch_only"
    assert run.summary["samples"] == 60 and len(run.summary["segments"]) == 1
    assert (tmp_path / "out" / "online.json").exists()
