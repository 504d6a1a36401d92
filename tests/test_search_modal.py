"""The modal cheap model of the global phase (`oed.design.search_models.ModalCheapModel`): moving given sensors and joint
designs.

Truth: the full PDE solve (`DesignProblem.recheck`, eq. 8 at high fidelity). With every mode kept the modal
system is the full semi-discrete system, so the cheap Psi must equal the full one to roundoff: that checks the
time stepping, the readout and the split into the given inputs' field and the designed sources' part
independently of any truncation; with the default modes it must lie within the error the model states. The
gradient against central finite differences of the cheap model's own Psi. PDE solves run on a coarse grid.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from oed.core.geometry import Path
from oed.core.problem import Trajectories
from oed.design.search_models import MODAL_MODES, ActuatorCheapModel, ModalCheapModel, cheap_model
from oed_diffusion.model import Diffusion2D
from support import actuator_problem

NX = 15  # 225 unknowns: every mode is affordable
MOVING = Path(np.array([0.0, 1.0]), np.array([[0.1, 0.2], [0.6, 0.7]]))  # Table 1, setup 4's sensor


def case4_like():
    """Table 1, setup 4 on a coarse grid: one given sensor moving linearly, one free actuator."""
    model = Diffusion2D(forcing="none", nominal=(0.1, -0.05, 0.2), nx=NX, nt=40)
    problem = actuator_problem(model, [[0.1, 0.2]], 1)
    vehicles = [dataclasses.replace(v, path=MOVING) if v.role == "sensor" else v for v in problem.vehicles]
    return problem.with_vehicles(vehicles)


def joint():
    """The joint wave case on a coarse grid: two designed sensors (fixed starts), one free actuator, the wave
    forcing of eq. 48 (the given input, solved once), and a third sensor on a given moving path."""
    model = Diffusion2D(forcing="wave", nominal=(0.1, 0.6, 0.8), nx=NX, nt=40)
    problem = actuator_problem(model, [[0.1, 0.1], [0.1, 0.5]], 1, designed_sensors=True)
    given = dataclasses.replace(problem.vehicles[0], name="s3", path=MOVING, dynamics=None, region=None, index=2)
    return problem.with_vehicles(list(problem.vehicles) + [given])


def walks(problem, seed: int, n_knots: int = 11) -> np.ndarray:
    """Random walks of the designed vehicles from their starts (fixed ones kept), inside the unit square."""
    rng = np.random.default_rng(seed)
    out = []
    for v in problem.designed:
        steps = rng.uniform(-0.06, 0.06, size=(n_knots, 2))
        steps[0] = v.start() if v.fixed_start else rng.uniform(0.3, 0.7, size=2)
        out.append(np.clip(np.cumsum(steps, axis=0), 0.0, 1.0))
    return np.array(out)


def full_psi(problem, times, knots) -> float:
    return problem.recheck(Trajectories(times, knots)).criteria[problem.criterion.name]


@pytest.mark.parametrize("make", [case4_like, joint])
def test_with_every_mode_the_cheap_psi_is_the_full_pde(make):
    problem = make()
    cheap = ModalCheapModel(problem, problem.theta, problem.window, None, modes=NX * NX - 1)
    times = np.linspace(0.0, 1.0, 11)
    for seed in range(2):
        knots = walks(problem, seed)
        assert cheap.value_and_gradient(times, knots)[0] == pytest.approx(full_psi(problem, times, knots), abs=1e-7)


def local_optimum(cheap, times, knots, problem):
    """L-BFGS-B on the cheap model from `knots` in the unit square (fixed starts held): a good design."""
    from scipy.optimize import minimize

    bounds = np.array([[0.0, 1.0]] * knots.size)
    for j, v in enumerate(problem.designed):
        if v.fixed_start:
            for c in range(knots.shape[-1]):
                bounds[np.ravel_multi_index((j, 0, c), knots.shape)] = knots[j, 0, c]
    result = minimize(lambda z: cheap.value_and_gradient(times, z.reshape(knots.shape)), knots.ravel(), jac=True,
                      method="L-BFGS-B", bounds=bounds, options={"maxiter": 60})
    return result.x.reshape(knots.shape)


# the errors the model states (`ModalCheapModel`, measured on the default grid): at local optima, at poor designs
AT_OPTIMA, AT_POOR_DESIGNS = 2e-2, 0.54


@pytest.mark.parametrize("make", [case4_like, joint])
def test_at_the_default_modes_the_cheap_psi_is_within_its_stated_error(make):
    problem = make()
    cheap = ModalCheapModel(problem, problem.theta, problem.window, None)
    assert cheap.modal.modes == MODAL_MODES and f"{MODAL_MODES} modes" in cheap.description
    times = np.linspace(0.0, 1.0, 11)
    for seed in range(2):
        knots = walks(problem, seed)
        assert abs(cheap.value_and_gradient(times, knots)[0] - full_psi(problem, times, knots)) <= AT_POOR_DESIGNS
        good = local_optimum(cheap, times, knots, problem)
        value = cheap.value_and_gradient(times, good)[0]
        assert value < cheap.value_and_gradient(times, knots)[0] - 1.0  # a much better design than the walk
        assert abs(value - full_psi(problem, times, good)) <= AT_OPTIMA


@pytest.mark.parametrize("make", [case4_like, joint])
def test_the_gradient_is_the_derivative_of_the_cheap_psi(make):
    problem = make()
    cheap = ModalCheapModel(problem, problem.theta, problem.window, None, modes=30)
    times = np.linspace(0.0, 1.0, 11)
    knots = walks(problem, 3)
    _, gradient = cheap.value_and_gradient(times, knots)
    h = 1e-5
    rng = np.random.default_rng(1)
    for _ in range(8):
        index = tuple(int(rng.integers(n)) for n in knots.shape)
        e = np.zeros_like(knots)
        e[index] = h
        fd = (cheap.value_and_gradient(times, knots + e)[0] - cheap.value_and_gradient(times, knots - e)[0]) / (2 * h)
        assert gradient[index] == pytest.approx(fd, rel=1e-5, abs=1e-7 * np.abs(gradient).max())


@pytest.mark.parametrize("make", [case4_like, joint])
def test_the_screening_copy_in_single_precision_keeps_psi_and_gradient(make):
    """The global phase screens on `for_screening()`: the modal model's source projection in float32. Against
    the double-precision model on random walks: Psi within 1e-5 and the gradient within 1e-4 of its largest
    entry, far below the model's own error against the full PDE (AT_OPTIMA)."""
    problem = make()
    cheap = ModalCheapModel(problem, problem.theta, problem.window, None, modes=60)
    single = cheap.for_screening()
    assert single is not cheap and single.modal is not cheap.modal
    times = np.linspace(0.0, 1.0, 11)
    for seed in range(3):
        knots = walks(problem, seed)
        value, gradient = cheap.value_and_gradient(times, knots)
        value_single, gradient_single = single.value_and_gradient(times, knots)
        assert value_single == pytest.approx(value, abs=1e-5) and value_single != value
        np.testing.assert_allclose(gradient_single, gradient, atol=1e-4 * np.abs(gradient).max())


def test_cheap_model_chooses_kernels_for_static_sensors_and_modes_otherwise():
    problem = case4_like()
    model, why = cheap_model(problem, problem.theta, problem.window, None)
    assert isinstance(model, ModalCheapModel) and "static sensors" in why and "1 of the given sensors move" in why
    model, why = cheap_model(joint(), problem.theta, problem.window, None)
    assert isinstance(model, ModalCheapModel) and "joint designs" in why
    static = actuator_problem(problem.model, [[0.1, 0.2]], 1)
    assert isinstance(cheap_model(static, static.theta, static.window, None)[0], ActuatorCheapModel)


class NoModes(Diffusion2D):
    """A model with neither response kernels nor a modal model (both withdrawn from the diffusion model's)."""

    source_response = None
    modal_model = None


def test_a_model_without_a_modal_model_is_refused_with_the_reasons():
    problem = case4_like()
    bare = actuator_problem(NoModes(forcing="none", nominal=(0.1, -0.05, 0.2), nx=NX, nt=40), [[0.1, 0.2]], 1)
    model, why = cheap_model(bare, bare.theta, bare.window, None)
    assert model is None and "offers no source response" in why and "offers no modal reduced model" in why
    modal = problem.model.modal_model(problem.theta, 5)
    assert modal.offers_position_gradients  # the diffusion model's declares the derivatives it implements
