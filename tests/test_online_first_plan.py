"""The online experiment's first plan (`oed.closedloop.loop.Loop.first_plan`): the design `oed run` makes of the case.

Before any data the loop plans [0, tf] for theta^0 (the oracle: for the truth) by the core's driver,
`oed.design.optimize`, with the case's global phase (`[design.search]`), and keeps its landscape.

Truths (none of them the driver's own output read back):
- eq. 8 along a plan's paths, computed here from a PDE solve at the plan's theta: the plan's high-fidelity Psi;
- the driver's stated property: the polish descends from the global phase's best optimum, so the plan's Psi
  is never above that optimum's;
- optimality at the truth: the oracle's plan, made for theta_true, is at least as good there as the plan made
  for theta^0 (both evaluated at theta_true by eq. 8 computed here);
- the coarse online case (tests/support.py, 12 starts) has two basins: the planner's own starts (pyomo_dae
  from rest at the fixed starts, and three random constant controls) end in the worse one, the global phase's
  best has det M at least 3% larger (Psi_D lower by 0.03), on other paths;
- the two-basin problem of tests/support.py (one actuator, Table 1's setup 3, coarse grid): its best basin
  is the one where the actuator ends at the sensor (0.1, 0.7) (`support.basins_problem`); the loop's first
  plan ends there, the planner's default start ends at another sensor, more than 0.5 worse;
- a noise seed changes no first plan (the global phase has its own seed), and a resumed run's first plan is
  the uninterrupted run's record, never made again; `oed online` prints the first plan's Psi as eq. 8 along
  the paths it wrote gives it.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from oed.cases.case import design_problem, load_case
from oed.closedloop.experiment import Experiment, OnlineSettings, build_experiment
from oed.closedloop.loop import Loop
from oed.closedloop.records import PlanRecord
from oed.core.fim import fisher_information
from oed.core.geometry import Window
from oed.core.problem import Trajectories
from oed.design.search import Landscape, SearchOptions
from oed.plugins import default_registry
from support import ONLINE_TINY, TABLE1_SETUP3_SENSORS, basins_problem

REGISTRY = default_registry()
#: the coarse case's [design.search] (tests/support.py), written out here: the independent call's options
TINY_SEARCH = SearchOptions(starts=12, segments=10, converge=3, hops=0)


def tiny_case(tmp_path, text: str = ONLINE_TINY):
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    return load_case(path, REGISTRY)


def first_plan_of(experiment):
    loop = Loop(experiment)
    loop.setup()
    return loop, loop.schedule.plans[0]


def without_seconds(record: PlanRecord) -> dict:
    """A record's plain values without the global phase's wall time (which no rerun reproduces)."""
    data = record.to_dict()
    if data["landscape"] is not None:
        data["landscape"].pop("seconds")
    return data


def psi_along(problem, plan, theta) -> float:
    """-log det of eq. 8 along the plan's paths at theta over [0, tf], from a PDE solve made here."""
    solution = problem.model.solve(np.asarray(theta), problem.horizon)
    sensors, _ = problem.fleet_along(plan.trajectories)
    sign, logdet = np.linalg.slogdet(fisher_information(solution, sensors, Window(0.0, problem.horizon)))
    assert sign > 0
    return -logdet


# -- the coarse online case: sensors, pyomo_dae ------------------------------------------------------------

def max_distance(plan, other) -> float:
    """The largest distance between the two plans' vehicles over [0, 1] (41 times)."""
    t = np.linspace(0.0, 1.0, 41)
    return max(float(np.max(np.linalg.norm(plan.path(n).position(t) - other.path(n).position(t), axis=-1)))
               for n in plan.names)


def test_the_first_online_plan_runs_the_cases_global_phase_and_beats_the_local_one(tmp_path):
    case = tiny_case(tmp_path)
    experiment = build_experiment(case, REGISTRY)
    assert experiment.search == TINY_SEARCH  # the case's [design.search], as `oed run` reads it
    loop, first = first_plan_of(experiment)

    # its Psi is eq. 8 along its paths at theta^0, computed here, on the case's problem at the planning sigma
    problem = design_problem(case, REGISTRY, sigma_scale=math.sqrt(experiment.settings.sample_every))
    assert first.optimal and first.value_hifi == pytest.approx(psi_along(problem, first, case.theta), abs=1e-8)
    np.testing.assert_allclose(first.theta, case.theta)

    # the record: the case's global phase ran, and the polish did not end above its best optimum
    record = loop.first_record
    assert record.window == (0.0, 1.0) and record.adopted and record.criterion == "D"
    assert record.criterion_hifi == pytest.approx(first.value_hifi, abs=1e-12)
    assert isinstance(record.landscape, Landscape) and record.landscape.starts == TINY_SEARCH.starts
    assert first.value_hifi <= record.landscape.optima[0].psi + 1e-9
    assert record.polish is not None
    again = PlanRecord.from_dict(record.to_dict())
    assert again.landscape.to_dict() == record.landscape.to_dict() and again.polish == record.polish

    # the planner's own starts only (`enabled = false`, `oed online --no-search`): the worse basin, elsewhere
    local_experiment = build_experiment(case, REGISTRY, search=None)
    local_loop, local = first_plan_of(local_experiment)
    assert local.optimal and local.value_hifi == pytest.approx(psi_along(problem, local, case.theta), abs=1e-8)
    assert first.value_hifi <= local.value_hifi - 0.03  # det M at least 3% larger
    assert max_distance(first, local) > 0.05
    assert local_loop.first_record.landscape is None
    assert local_loop.first_record.criterion_hifi == pytest.approx(local.value_hifi, abs=1e-12)


def test_the_first_plan_depends_on_the_global_phases_seed_not_the_noises_and_the_oracle_plans_for_the_truth(
        tmp_path):
    """Every noise seed of a Monte Carlo study starts from the same first plan (the global phase has its own
    seed); the oracle's first plan is the design for theta_true, by the same driver."""
    case = tiny_case(tmp_path)
    _, first = first_plan_of(build_experiment(case, REGISTRY))
    _, other_noise = first_plan_of(build_experiment(case, REGISTRY, seed=7))
    np.testing.assert_array_equal(other_noise.positions, first.positions)

    oracle_case = tiny_case(tmp_path, ONLINE_TINY.replace('strategy = "interlaced"', 'strategy = "oracle"'))
    experiment = build_experiment(oracle_case, REGISTRY)
    _, oracle = first_plan_of(experiment)
    truth = experiment.settings.theta_true
    np.testing.assert_allclose(oracle.theta, truth)
    assert oracle.value_hifi == pytest.approx(psi_along(experiment.problem, oracle, truth), abs=1e-8)
    # made for the truth, it is at least as good there as the plan made for theta^0
    assert oracle.value_hifi <= psi_along(experiment.problem, first, truth) + 1e-9


def test_the_first_plan_of_a_resumed_run_is_not_made_again(tmp_path, monkeypatch):
    """A run stopped after its first plan resumes from the checkpoint: no global phase and no planner start runs
    for the first plan again, and the record and plan are those of the uninterrupted run."""
    import oed.design.multistart
    from oed.closedloop.online_run import run_online

    path = tmp_path / "tiny.toml"
    path.write_text(ONLINE_TINY.replace("replan_every = 0.25", "replan_every = 0.5"))
    whole = run_online(path, tmp_path / "whole", plot=False)
    stopped = run_online(path, tmp_path / "out", plot=False, should_stop=lambda: True)
    assert stopped.interrupted and stopped.summary["segments"] == []
    assert without_seconds(stopped.first_plan) == without_seconds(whole.first_plan)  # seeded: the same phase

    def no_first_plan(*args, **kwargs):
        raise AssertionError("the first plan was made again")

    monkeypatch.setattr(oed.design.multistart, "optimize", no_first_plan)
    resumed = run_online(resume=tmp_path / "out", plot=False)
    assert resumed.summary["status"] == "done"
    assert resumed.first_plan.to_dict() == stopped.first_plan.to_dict()  # kept, not made again
    assert resumed.summary["plans"] == whole.summary["plans"]
    np.testing.assert_allclose(resumed.summary["theta_hat"], whole.summary["theta_hat"], rtol=1e-10)
    landscape = resumed.first_plan.landscape
    assert landscape.starts == 12 and resumed.first_plan.criterion_hifi <= landscape.optima[0].psi + 1e-9


def test_oed_online_no_search_plans_first_from_the_planners_own_starts(tmp_path, capsys):
    from oed.cli import main

    path = tmp_path / "tiny.toml"
    path.write_text(ONLINE_TINY.replace("replan_every = 0.25", "replan_every = 0.5"))
    assert main(["online", str(path), "-o", str(tmp_path / "out"), "--no-plot", "--no-search"]) == 0
    printed = capsys.readouterr().out
    assert "no global phase" in printed
    shown = re.search(r"first plan \[0, 1\]: Psi_D (-?\d+\.\d+)", printed)
    assert shown is not None, printed
    # the printed Psi is eq. 8 along the first plan's paths the run wrote, computed here (at theta^0)
    with np.load(tmp_path / "out" / "online.npz") as arrays:
        paths = Trajectories(arrays["first_plan_times"], arrays["first_plan_positions"])
    case = load_case(path, REGISTRY)
    problem = design_problem(case, REGISTRY, sigma_scale=math.sqrt(case.online.sample_every))
    solution = problem.model.solve(np.asarray(case.theta), problem.horizon)
    sensors, _ = problem.fleet_along(paths)
    sign, logdet = np.linalg.slogdet(fisher_information(solution, sensors, Window(0.0, problem.horizon)))
    digits = len(shown.group(1).split(".")[1])
    assert sign > 0 and float(shown.group(1)) == pytest.approx(-logdet, abs=0.6 * 10.0 ** -digits)
    assert main(["online", "--resume", str(tmp_path / "out"), "--no-search"]) == 2  # a finished run, but asked
    assert capsys.readouterr().err.startswith("oed: error: --no-search: ")


# -- the two-basin problem of tests/support.py: one actuator, reduced_space ----------------------------------

class NoTruth:
    """The first plan needs neither the true system nor data: a simulator that is never asked to measure."""

    def setup(self):
        return self


class FirstEstimate:
    """An estimator before any data: theta^0 (the loop plans the first plan for it)."""

    def __init__(self, theta):
        self.theta, self.estimate = np.asarray(theta, dtype=float), None

    def setup(self):
        return self


def two_basin_experiment(search):
    from oed_adjoint.planner import ReducedSpacePlanner
    from oed_online.strategies import Interlaced

    problem = basins_problem()
    settings = OnlineSettings(np.asarray(problem.theta), (0.0, 0.5, 1.0), 0.05, 0, 0, "interlaced",
                              ("pde", {}), ("least_squares", {}))
    return Experiment(None, settings, problem, ReducedSpacePlanner(), NoTruth(), FirstEstimate(problem.theta),
                      Interlaced(), (1.0,) * 3, search)


def test_on_two_basins_the_first_plan_reaches_the_best_one_where_the_local_start_does_not():
    search = SearchOptions(starts=30, converge=4, hops=0)  # small: the best basin holds about a quarter of starts
    loop, first = first_plan_of(two_basin_experiment(search))
    _, local = first_plan_of(two_basin_experiment(None))
    assert first.optimal and first.value_hifi <= loop.first_record.landscape.optima[0].psi + 1e-9

    def nearest_sensor(plan) -> tuple[int, float]:
        """The sensor nearest to where the actuator ends, and its distance."""
        end = plan.path(plan.names[0]).position([1.0])[0]
        distances = np.linalg.norm(np.asarray(TABLE1_SETUP3_SENSORS) - end, axis=1)
        return int(np.argmin(distances)), float(distances.min())

    assert nearest_sensor(first)[0] == 0 and nearest_sensor(first)[1] < 0.01  # the best basin: at (0.1, 0.7)
    assert local.optimal and nearest_sensor(local)[0] != 0  # the planner's own start ends at another sensor
    assert first.value_hifi <= local.value_hifi - 0.5  # ... in a basin more than 0.5 worse
