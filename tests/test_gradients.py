"""Tests of oed/core/gradients.py: exact path gradients of Psi(M + prior).

Truth: central finite differences of the very same computed Psi (every perturbed
actuator path is a new PDE solve; a perturbed sensor path a new FIM), on a coarse
grid so that the whole file runs in seconds. The residual is the quotient's
O(step^2) truncation: halving the step divides it by 4 (test below).
"""

import numpy as np
import pytest

from oed.core.criteria import Criterion
from oed.core.fim import fisher_information
from oed.core.fleet import Path, Sensor
from oed.core.geometry import Window
from oed.core.gradients import CriterionGradient, criterion_gradient
from oed.core.model import FieldValues, Solution
from oed.errors import InputError
from oed_criteria import CRITERIA
from oed_diffusion.model import Diffusion2D, GaussianSource

THETA = np.array([0.1, -0.05, 0.2])  # section 6.2
STEP = 2.5e-5  # central differences in the paths' coordinates (all O(1))


def moving(points, t0=0.0, tf=1.0):
    return Path.waypoints(points, t0, tf)


# name -> (model, actuators, sensors, with a prior, window)
CASES = {
    "1 actuator, static sensor": (
        Diffusion2D(forcing="none", nx=12, nt=24),
        [GaussianSource(moving([[0.2, 0.3], [0.7, 0.6], [0.4, 0.8]]))],
        [Sensor(Path.static([0.5, 0.5]))],
        False, None),
    "2 actuators, moving and static sensors, prior": (
        Diffusion2D(forcing="none", nx=14, nt=28),
        [GaussianSource(moving([[0.3, 0.2], [0.6, 0.7]], 0.1, 0.8)),
         GaussianSource(Path.static([0.7, 0.3]), amplitude=500.0, width=40.0)],
        [Sensor(moving([[0.1, 0.2], [0.6, 0.7]]), 0.5), Sensor(Path.static([0.2, 0.8]))],
        True, None),
    "3 actuators, moving sensors, window, prior": (
        Diffusion2D(forcing="none", nx=12, nt=32),
        [GaussianSource(moving([[0.2, 0.2], [0.5, 0.6]])), GaussianSource(Path.static([0.8, 0.4])),
         GaussianSource(moving([[0.6, 0.8], [0.3, 0.5], [0.5, 0.3]]))],
        [Sensor(moving([[0.1, 0.7], [0.5, 0.2], [0.6, 0.4]])), Sensor(moving([[0.8, 0.8], [0.4, 0.6]]), 2.0)],
        True, Window(0.15625, 0.8)),  # t0 a time node, tf not
    "wave, sensors only, window": (
        Diffusion2D(forcing="wave", nx=16, nt=32),
        [],
        [Sensor(moving([[0.1, 0.1], [0.6, 0.4], [0.8, 0.9]])), Sensor(Path.static([0.3, 0.5]))],
        False, Window(0.3, 0.9)),
}


def prior_for(model, actuators, sensors, window):
    """A fixed positive definite prior, about a tenth of the design's own information."""
    fim = fisher_information(model.solve(THETA, 1.0, actuators), sensors, window)
    scale = np.trace(fim) / 3
    return 0.1 * scale * (np.eye(3) + 0.3 * (np.ones((3, 3)) - np.eye(3)))


def moved(items, i, idx, delta):
    points = items[i].path.points.copy()
    points[idx] += delta
    out = list(items)
    out[i] = items[i].moved(Path(items[i].path.times, points))
    return out


def fd_errors(case, criterion, step):
    """max |exact - FD| / max |exact| for every actuator and sensor path, and the result."""
    model, actuators, sensors, with_prior, window = CASES[case]
    prior = prior_for(model, actuators, sensors, window) if with_prior else None
    solution = model.solve(THETA, 1.0, actuators)
    result = criterion_gradient(solution, sensors, criterion, prior, window)

    def psi(acts, sens):
        sol = solution if acts is actuators else model.solve(THETA, 1.0, acts)
        return criterion_gradient(sol, sens, criterion, prior, window).value

    errors = []
    for items, exact, on_actuators in ((actuators, result.actuators, True), (sensors, result.sensors, False)):
        assert len(exact) == len(items)
        for i, item in enumerate(items):
            assert exact[i].shape == item.path.points.shape
            fd = np.zeros_like(exact[i])
            for idx in np.ndindex(fd.shape):
                plus, minus = moved(items, i, idx, step), moved(items, i, idx, -step)
                if on_actuators:
                    fd[idx] = (psi(plus, sensors) - psi(minus, sensors)) / (2 * step)
                else:
                    fd[idx] = (psi(actuators, plus) - psi(actuators, minus)) / (2 * step)
            assert np.abs(exact[i]).max() > 0
            errors.append(np.abs(exact[i] - fd).max() / np.abs(exact[i]).max())
    return np.array(errors), result


@pytest.mark.parametrize("name", ["D", "A", "E", "turing"])
@pytest.mark.parametrize("case", list(CASES))
def test_gradient_matches_central_differences(case, name):
    criterion = CRITERIA[name]()
    errors, result = fd_errors(case, criterion, STEP)
    if name == "E":  # its gradient is exact where the smallest eigenvalue is simple
        eigenvalues = np.linalg.eigvalsh(result.fim)
        assert eigenvalues[1] - eigenvalues[0] > 0.1 * eigenvalues[0]
    # measured, worst path of each case at STEP (and at 2 STEP):
    #                                      D                 A                 E                 turing
    #   1 actuator, static sensor          8.1e-9 (3.1e-8)   5.8e-8 (2.3e-7)   1.9e-8 (7.6e-8)   5.0e-8 (2.0e-7)
    #   2 actuators, ..., prior            1.1e-8 (4.2e-8)   9.2e-9 (3.6e-8)   2.4e-8 (9.6e-8)   1.4e-8 (5.5e-8)
    #   3 actuators, ..., window, prior    1.3e-8 (5.1e-8)   1.2e-8 (4.6e-8)   1.1e-8 (4.5e-8)   7.6e-9 (3.0e-8)
    #   wave, sensors only, window         1.9e-8 (8.3e-8)   3.2e-8 (1.3e-7)   2.1e-8 (8.4e-8)   2.8e-8 (1.1e-7)
    assert np.all(errors <= 1e-6), errors


@pytest.mark.parametrize("name", ["D", "A", "E", "turing"])
def test_residual_is_truncation(name):
    """Halving the step divides the disagreement by ~4: it is the central quotient's O(step^2) error.

    Measured on this case, per path: 3.78 .. 4.08 over the four criteria (on the other
    cases too, 3.2 .. 6.5 where a path's residual is already within a few roundoffs).
    """
    case = "3 actuators, moving sensors, window, prior"
    coarse, _ = fd_errors(case, CRITERIA[name](), 2 * STEP)
    fine, _ = fd_errors(case, CRITERIA[name](), STEP)
    ratio = coarse / fine
    assert np.all((ratio > 3.5) & (ratio < 4.5)), (coarse, fine)


def test_value_and_fim_are_the_fim_of_eq8_plus_prior():
    model, actuators, sensors, _, window = CASES["2 actuators, moving and static sensors, prior"]
    solution = model.solve(THETA, 1.0, actuators)
    prior = prior_for(model, actuators, sensors, window)
    criterion = CRITERIA["D"]()
    result = criterion_gradient(solution, sensors, criterion, prior, Window(0.2, 0.7))
    assert isinstance(result, CriterionGradient)
    expected = fisher_information(solution, sensors, Window(0.2, 0.7)) + prior
    np.testing.assert_array_equal(result.fim, expected)
    assert result.value == criterion.value(expected)
    plain = criterion_gradient(solution, sensors, criterion)
    np.testing.assert_array_equal(plain.fim, fisher_information(solution, sensors))


def test_no_actuators_no_actuator_gradients():
    model, _, sensors, _, window = CASES["wave, sensors only, window"]
    result = criterion_gradient(model.solve(THETA, 1.0), sensors, CRITERIA["D"](), window=window)
    assert result.actuators == [] and len(result.sensors) == 2


def test_singular_fim_and_bad_prior_are_named():
    model, actuators, _, _, _ = CASES["1 actuator, static sensor"]
    solution = model.solve(THETA, 1.0, actuators)
    with pytest.raises(InputError) as info:  # on the boundary a sensor sees the Dirichlet zeros only
        criterion_gradient(solution, [Sensor(Path.static([0.0, 0.5]))], CRITERIA["D"]())
    assert info.value.field == "sensors"
    with pytest.raises(InputError) as info:
        criterion_gradient(solution, [Sensor(Path.static([0.5, 0.5]))], CRITERIA["D"](), prior_fim=np.eye(2))
    assert info.value.field == "prior_fim"


# -- model-agnostic: an analytic solution with no PDE behind it ---------------------


class AnalyticSolution(Solution):
    """g(x, t) = (t sin(3 x1), x2^2 + t, 1 + x1 x2 t^2): known values and spatial derivatives."""

    def __init__(self):
        self.times = np.linspace(0.0, 2.0, 41)
        self.theta = np.zeros(3)
        self.parameter_names = ("a", "b", "c")
        self.discretization = None

    def evaluate(self, x, t, gradient=False):
        x, t = np.atleast_2d(x), np.broadcast_to(t, (len(np.atleast_2d(x)),))
        x1, x2 = x[:, 0], x[:, 1]
        g = np.column_stack([t * np.sin(3 * x1), x2**2 + t, 1 + x1 * x2 * t**2])
        out = FieldValues(y=np.zeros(len(x)), g=g)
        if gradient:
            zero = np.zeros_like(x1)
            out.dg = np.stack([np.column_stack([3 * t * np.cos(3 * x1), zero]),
                               np.column_stack([zero, 2 * x2]),
                               np.column_stack([x2 * t**2, x1 * t**2])], axis=1)
        return out


class LogTrace(Criterion):
    """Psi = -log trace M: a criterion that is not a plugin, passed in by the caller."""

    name, description = "logtrace", "-log trace M"

    def value(self, fim):
        return -np.log(np.trace(fim))

    def gradient(self, fim):
        return -np.eye(fim.shape[0]) / np.trace(fim)


@pytest.mark.parametrize("criterion", [CRITERIA["D"](), LogTrace()])
def test_sensor_gradient_on_an_analytic_solution(criterion):
    solution = AnalyticSolution()
    sensors = [Sensor(Path.waypoints([[0.2, 0.3], [0.9, 0.1], [0.4, 0.7]], 0.0, 2.0), 0.3),
               Sensor(Path(np.array([0.5, 1.5]), np.array([[0.6, 0.6], [0.1, 0.9]])))]  # holds its ends outside
    window = Window(0.25, 1.9)
    result = criterion_gradient(solution, sensors, criterion, window=window)
    assert result.actuators == []
    for j, sensor in enumerate(sensors):
        fd = np.zeros_like(sensor.path.points)
        for idx in np.ndindex(fd.shape):
            values = [criterion_gradient(solution, moved(sensors, j, idx, s), criterion, window=window).value
                      for s in (STEP, -STEP)]
            fd[idx] = (values[0] - values[1]) / (2 * STEP)
        # measured: 1.2e-9 .. 5.1e-9
        np.testing.assert_allclose(result.sensors[j], fd, rtol=0, atol=1e-7 * np.abs(fd).max())
