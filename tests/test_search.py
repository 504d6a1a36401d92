"""The global phase (oed/search.py) and its cheap models.

Truth: the full PDE solve and its discrete adjoint (the response kernels must reproduce g at the sensors,
Psi and dPsi/d knots of the same scheme), central finite differences of the kernels' own Psi, and, for the
search, a problem whose two basins are mapped by a dense scan: the default start lies in the worse one.
PDE solves run on coarse grids, so the file takes seconds.
"""

from __future__ import annotations

import numpy as np
import pytest

from oed.fim import fisher_information
from oed.geometry import Path, Window
from oed.gradients import criterion_gradient
from oed.search import ActuatorCheapModel, Knots, SearchOptions
from oed_diffusion.model import Diffusion2D
from oed_diffusion.response import GaussianResponse
from test_reduced_space import actuator_problem

SENSORS = [[0.1, 0.7], [0.5, 0.2], [0.6, 0.4]]  # Table 1, setup 3


def coarse_model(**kw):
    return Diffusion2D(forcing="none", nominal=(0.1, -0.05, 0.2), nx=kw.pop("nx", 19), nt=kw.pop("nt", 40), **kw)


def walk(seed: int, n_knots: int = 11, n: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    steps = rng.uniform(-0.06, 0.06, size=(n, n_knots, 2))
    steps[:, 0] = rng.uniform(0.3, 0.7, size=(n, 2))
    return np.clip(np.cumsum(steps, axis=1), 0.0, 1.0)


def full_psi_and_gradient(problem, times, knots):
    sensors = [v.sensor() for v in problem.of_role("sensor")]
    actuators = [v.input(Path(times, k)) for v, k in zip(problem.designed, knots)]
    solution = problem.model.solve(problem.theta, problem.horizon, actuators)
    result = criterion_gradient(solution, sensors, problem.criterion, None, problem.window)
    return solution, result.value, np.array(result.actuators)


@pytest.mark.parametrize("n_actuators", [1, 2])
def test_response_kernels_reproduce_the_full_solve(n_actuators):
    """g at the sensors, Psi_D and dPsi/d knots from the kernels against a full solve + its discrete adjoint."""
    problem = actuator_problem(coarse_model(), SENSORS, n_actuators)
    cheap = ActuatorCheapModel(problem, problem.theta, problem.window, None)
    times = np.linspace(0.0, 1.0, 11)
    for seed in range(3):
        knots = walk(seed, n=n_actuators)
        solution, psi, grad = full_psi_and_gradient(problem, times, knots)
        positions = np.array([Path(times, k).position(cheap.response.times) for k in knots])
        g = cheap.response.sample(positions)
        t = cheap.response.observation_times
        g_full = np.array([solution.evaluate(np.tile(p, (t.size, 1)), t).g for p in SENSORS])
        assert np.abs(g - g_full).max() <= 1e-5 * np.abs(g_full).max()
        value, gradient = cheap.value_and_gradient(times, knots)
        assert value == pytest.approx(psi, abs=1e-5)
        np.testing.assert_allclose(gradient, grad, atol=1e-4 * np.abs(grad).max())


def test_response_gradient_matches_finite_differences():
    """In double precision, the kernels' pullback is the derivative of their own sample (central differences)."""
    model = coarse_model()
    problem = actuator_problem(model, SENSORS, 1)
    sensors = [v.sensor() for v in problem.of_role("sensor")]
    response = GaussianResponse(model, np.asarray(problem.theta), 1.0, sensors, Window(0.0, 1.0), [],
                                [v.input() for v in problem.designed], precision=np.float64)
    positions = Path(np.linspace(0, 1, 11), walk(7)[0]).position(response.times)[None]
    g_bar = np.random.default_rng(0).normal(size=response.sample(positions).shape)
    analytic = response.pullback(positions, g_bar)
    h = 1e-6
    for j, c in [(0, 0), (5, 1), (17, 0), (33, 1), (40, 0)]:
        e = np.zeros_like(positions)
        e[0, j, c] = h
        fd = ((response.sample(positions + e) - response.sample(positions - e)) * g_bar).sum() / (2 * h)
        assert analytic[0, j, c] == pytest.approx(fd, rel=1e-6, abs=1e-8 * np.abs(analytic).max())


def test_a_moving_sensor_is_refused_with_the_reason():
    from oed.search import cheap_model

    model = coarse_model()
    problem = actuator_problem(model, SENSORS, 1)
    moving = problem.of_role("sensor")[0]
    import dataclasses

    vehicles = [dataclasses.replace(moving, path=Path(np.array([0.0, 1.0]), np.array([[0.1, 0.2], [0.6, 0.7]])))
                if v is moving else v for v in problem.vehicles]
    cheap, why = cheap_model(problem.with_vehicles(vehicles), problem.theta, problem.window, None)
    assert cheap is None and "static sensors" in why and "1 of the given sensors move" in why


def test_search_options_name_the_bad_field():
    from oed.errors import InputError

    with pytest.raises(InputError, match=r"search\.starts.*>= 1"):
        SearchOptions(starts=0)
    with pytest.raises(InputError, match=r"search\.path_tolerance.*\(0, 1\)"):
        SearchOptions(path_tolerance=2.0)


def test_knots_are_made_feasible_exactly():
    """Every step within the speed bounds and every knot in the region after `Knots.feasible`."""
    problem = actuator_problem(coarse_model(), SENSORS, 2)
    space = Knots(problem, problem.window, 10)
    raw = np.random.default_rng(3).uniform(-0.5, 1.5, size=space.shape)
    knots = space.feasible(raw).ravel()
    assert np.all(knots >= space.lower - 1e-15) and np.all(knots <= space.upper + 1e-15)
    steps = space.rows @ knots
    assert np.all(steps >= space.low - 1e-15) and np.all(steps <= space.high + 1e-15)
