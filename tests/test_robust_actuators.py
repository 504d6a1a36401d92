"""[design.robust] lose with designed actuators: a lost actuator's source is off.

Truth: the PDE solved by the model itself with only the surviving actuators on their paths and eq. 8 over the
window (`fisher_information`), independent of the cheap models and of the robust scoring; the field is linear in
its sources, so that is the field of the fleet without the lost actuator.
"""

from __future__ import annotations

import numpy as np
import pytest

import oed
from oed.core.fim import fisher_information
from oed.core.geometry import Path
from oed.core.problem import Trajectories
from oed.design import robust
from oed.design.planner import AS_FOUND
from oed.design.search import Knots, SearchOptions
from oed.design.search_models import ActuatorCheapModel, ModalCheapModel, RobustCheapModel
from oed.errors import InputError
from oed_diffusion.response import GaussianResponse

# Table 1, setup 1 with 2 actuators (cases/table1/case1_2act.toml) on a coarse grid; its own box, theta^0 +-25%
CASE = """
title = "robust lose of actuators"
[model]
name = "diffusion2d"
theta = [0.1, -0.05, 0.2]
forcing = "{forcing}"
actuator_amplitude = 1000.0
actuator_width = 50.0
[grid]
nx = 11
nt = 16
[horizon]
tf = 1.0
{sensors}
[[actuators]]
name = "a1"
static = [0.3, 0.3]
[[actuators]]
name = "a2"
static = [0.7, 0.7]
[design]
criterion = "D"
optimize = {optimize}
initial_positions = "fixed"
[design.vehicle]
name = "single_integrator"
max_speed = 0.7
[design.actuators]
initial_positions = "free"
{actuator_extra}
[design.actuators.vehicle]
name = "single_integrator"
max_speed = 0.7
[design.planner]
name = "reduced_space"
segments = 4
[design.robust]
distribution = "uniform"
low = [0.075, -0.0625, 0.15]
high = [0.125, -0.0375, 0.25]
samples = {samples}
aggregate = "worst"
lose = {lose}
"""
GIVEN_SENSOR = '[[sensors]]\nname = "s1"\nstatic = [0.5, 0.5]'
TWO_SENSORS = '[[sensors]]\nname = "s1"\nstatic = [0.4, 0.6]\n[[sensors]]\nname = "s2"\nstatic = [0.6, 0.4]'
THREE_SENSORS = TWO_SENSORS + '\n[[sensors]]\nname = "s3"\nstatic = [0.5, 0.5]'
SEARCH = SearchOptions(starts=6, followed=2, converge=2, hops=0, polish=1)


def case(forcing="none", sensors=GIVEN_SENSOR, optimize='["actuators"]', samples=2, lose=1, actuator_extra=""):
    return oed.parse_case(CASE.format(forcing=forcing, sensors=sensors, optimize=optimize, samples=samples,
                                      lose=lose, actuator_extra=actuator_extra))


def direct_psi(problem, theta, paths: dict) -> float:
    """Psi_D of the fleet whose vehicles in `paths` move along them and whose actuators not in it are off (given
    sensors stay), by one solve of the model with only those actuators."""
    on = [v.input(paths[v.name]) for v in problem.of_role("actuator") if v.name in paths]
    solution = problem.model.solve(np.asarray(theta), problem.horizon, on)
    sensors = [v.sensor(paths.get(v.name)) for v in problem.of_role("sensor") if v.name in paths or not v.designed]
    return float(problem.criterion.value(fisher_information(solution, sensors, problem.window)))


def random_knots(problem, seed: int):
    space = Knots(problem, problem.window, 4)
    rng = np.random.default_rng(seed)
    return space.times, rng.uniform(0.15, 0.85, (len(problem.designed), space.times.size, 2))


@pytest.mark.parametrize("forcing,offered", [("none", True), ("wave", True), ("none", False)])
def test_cheap_model_per_lost_set_is_the_solve_with_the_surviving_actuator(forcing, offered, monkeypatch):
    """The response kernels without a lost actuator against the model solved with only the other one, within the
    kernels' stated accuracy (Psi_D within 1e-5); the robust scoring's re-solve against the same to rounding.
    The wave is a part of the field no actuator drives; `offered = False` withdraws `SourceResponse.without`,
    so the cheap model asks the model for the surviving actuator's response instead."""
    if not offered:
        monkeypatch.setattr(GaussianResponse, "without", None)
        assert not GaussianResponse.offers_without
    p = oed.design_problem(case(forcing))
    model = RobustCheapModel(p, p.window, None)
    assert model.lost == [(0,), (1,)] and isinstance(model.models[0][0], ActuatorCheapModel)
    times, knots = random_knots(p, 3)
    paths = {v.name: Path(times, knots[j]) for j, v in enumerate(p.designed)}
    scored = robust.sample_values(p, Trajectories(times, knots))
    for k, theta in enumerate(p.robust.draw().thetas):
        both = direct_psi(p, theta, paths)
        for j, (lost,) in enumerate(model.lost):
            survivor = {name: path for name, path in paths.items() if name != p.names[lost]}
            truth = direct_psi(p, theta, survivor)
            assert abs(truth - both) > 0.1  # losing an actuator matters here
            value, gradient = model.models[k][j].value_and_gradient(times, knots)
            assert value == pytest.approx(truth, abs=1e-5)
            assert np.all(gradient[lost] == 0) and np.any(gradient[1 - lost] != 0)
            assert scored[k, j] == pytest.approx(truth, rel=1e-10)


def test_joint_modal_model_per_lost_set_is_the_solve_without_that_vehicle():
    """Two designed sensors and two designed actuators (the modal cheap model): losing any one of the four
    vehicles against the model solved without it, within the modal model's stated 2e-2 in Psi_D."""
    p = oed.design_problem(case(sensors=TWO_SENSORS, optimize='["sensors", "actuators"]', samples=1))
    model = RobustCheapModel(p, p.window, None)
    assert isinstance(model.models[0][0], ModalCheapModel) and len(model.lost) == 4
    times, knots = random_knots(p, 5)
    paths = {v.name: Path(times, knots[j]) for j, v in enumerate(p.designed)}
    theta = p.robust.draw().thetas[0]
    scored = robust.sample_values(p, Trajectories(times, knots))
    for j, (lost,) in enumerate(model.lost):
        truth = direct_psi(p, theta, {n: path for n, path in paths.items() if n != p.names[lost]})
        value, gradient = model.models[0][j].value_and_gradient(times, knots)
        assert value == pytest.approx(truth, abs=2e-2)
        assert np.all(gradient[lost] == 0)
        assert scored[0, j] == pytest.approx(truth, rel=1e-10)


def test_lose_one_design_beats_the_nominal_one_on_its_worst_lost_actuator():
    """lose = 1 over two samples: the kept design is the robust global phase's (not the nominal design), and its
    worst Psi_D over samples and lost actuators, re-solved here with the surviving actuator, is at most the
    nominal design's, as reported."""
    c = case()
    result = oed.optimize(c, search=SEARCH)
    r, p = result.robust, oed.design_problem(c)
    assert r["lost_sets"] == [["a1"], ["a2"]] and r["lose"] == 1
    assert r["kept_nominal"] is False and AS_FOUND in result.plan.info
    nominal = r["nominal_trajectories"]
    designs = {"robust": (result.plan.times, result.plan.positions),
               "nominal": (np.array(nominal["times"]), np.array(nominal["positions"]))}
    worst = {}
    for name, (times, positions) in designs.items():
        psi = [[direct_psi(p, theta, {p.names[1 - lost]: Path(times, positions[1 - lost])}) for lost in (0, 1)]
               for theta in p.robust.draw().thetas]
        np.testing.assert_allclose(psi, r["psi" if name == "robust" else "nominal_psi"], rtol=1e-9)
        worst[name] = np.max(psi)
    assert worst["robust"] == pytest.approx(r["value"], rel=1e-9)
    assert worst["nominal"] == pytest.approx(r["nominal_value"], rel=1e-9)
    assert worst["robust"] < worst["nominal"]


@pytest.mark.parametrize("kwargs,words", [
    ({"lose": 2}, "at least one of the 2 designed vehicles must remain"),
    ({"sensors": THREE_SENSORS, "optimize": '["sensors", "actuators"]', "lose": 2}, "leaves no excitation"),
    ({"actuator_extra": "min_distance = 0.1"}, "design.actuators.min_distance"),
])
def test_lost_sets_that_cannot_be_planned_are_refused_in_one_line(kwargs, words):
    """lose not below the designed vehicles (at parsing); a joint design whose lost set takes every actuator with
    no other input (M = 0 for every design); a constraint the global phase's knots do not express."""
    with pytest.raises(InputError) as info:
        oed.optimize(case(**kwargs), search=SEARCH)
    assert info.value.field == "design.robust.lose" and words in str(info.value)
    assert "\n" not in str(info.value)
