"""The reduced models behind the pyomo_modal planner, against the full PDE.

Truth: with every eigenmode kept the modal model is the full semi-discrete
system in other coordinates, so stepped like the full model it must give the
full model's sensitivities to roundoff; with fewer modes its error against the
full solve must shrink as modes are added; the balanced model of given sensors
must reproduce the modal model's readings to roundoff at full order and
converge to them as its order grows. Coarse grids, seconds.
"""

from __future__ import annotations

import numpy as np
import pytest

from oed.core.geometry import Path
from oed_diffusion.model import Diffusion2D, GaussianSource
from oed_pyomo.response import BalancedResponse

THETA = np.array([0.1, -0.05, 0.2])  # section 6.2


@pytest.fixture(scope="module")
def setting():
    model = Diffusion2D(forcing="none", nx=12, nt=30)
    actuators = [GaussianSource(Path.waypoints([[0.2, 0.3], [0.6, 0.7], [0.7, 0.4]], 0, 1)),
                 GaussianSource(Path.static([0.75, 0.25]), amplitude=600.0, width=40.0)]
    return model, actuators, model.solve(THETA, 1.0, actuators)


def modal_readings(modal, actuators, points, steps):
    times, _, g_hat = modal.simulate(actuators, 1.0, steps)
    return times, np.einsum("pr,tir->tpi", modal.mode_values(points), g_hat)


POINTS = np.array([[0.5, 0.5], [0.1, 0.7], [0.33, 0.81]])  # between grid nodes


def test_the_reduced_model_is_the_same_in_every_build(setting):
    """Two builds of one reduced model are the same to the last bit (the eigensolver starts from a fixed vector):
    with a start drawn from the operating system's entropy the modes' signs and last bits changed from build to
    build, and a pyomo_modal plan from one start ended in one of several local optima (Psi_D -28.56 to -30.44 on
    the joint case's coarse grid)."""
    model = setting[0]
    first, second = (model.modal_model(THETA, 10) for _ in range(2))
    np.testing.assert_array_equal(first.eigenvalues, second.eigenvalues)
    np.testing.assert_array_equal(first.vectors, second.vectors)
    np.testing.assert_array_equal(first.couplings, second.couplings)


def test_eigenpairs_and_couplings(setting):
    model = setting[0]
    modal = model.modal_model(THETA, 25)
    ops = [op.toarray() for op in model.operators()]
    a = sum(t * op for t, op in zip(THETA, ops))
    v = modal.vectors
    np.testing.assert_allclose(a @ v, v * modal.eigenvalues, atol=1e-8 * np.abs(modal.eigenvalues).max())
    np.testing.assert_allclose(v.T @ v, np.eye(25), atol=1e-12)
    assert np.all(np.diff(modal.eigenvalues) < 0) and modal.eigenvalues[0] < 0  # slowest first, all decaying
    np.testing.assert_allclose(modal.couplings[1], v.T @ ops[1] @ v, atol=1e-10)
    # sum_i theta_i C_i = diag(lambda): the couplings and the eigenvalues describe one operator
    np.testing.assert_allclose(np.einsum("i,irs->rs", THETA, modal.couplings), np.diag(modal.eigenvalues),
                               atol=1e-8 * np.abs(modal.eigenvalues).max())


def test_source_projection_is_the_projection_of_the_models_forcing(setting):
    model, actuators = setting[0], setting[1]
    modal = model.modal_model(THETA, 10)
    x = model.nodes[1:-1]
    x1, x2 = (c.ravel() for c in np.meshgrid(x, x, indexing="ij"))
    for source in actuators:
        for t in (0.0, 0.37, 1.0):
            a = source.path.position([t])
            direct = modal.vectors.T @ model._source(t, [source], x1, x2)  # the forcing the full model steps
            np.testing.assert_allclose(modal.source_projection(source, a)[0], direct, rtol=1e-12,
                                       atol=1e-12 * np.abs(direct).max())


def test_all_modes_reproduce_the_full_solve(setting):
    model, actuators, solution = setting
    modal = model.modal_model(THETA, model.nx**2 - 1)  # eigsh needs k < n; the last mode is the fastest
    times, approx = modal_readings(modal, actuators, POINTS, model.nt)
    exact = np.array([solution.evaluate(POINTS, np.full(len(POINTS), t)).g for t in times])
    assert np.abs(approx - exact).max() <= 1e-7 * np.abs(exact).max()  # measured 4.7e-9


def test_truncation_error_shrinks_with_the_modes(setting):
    model, actuators, solution = setting
    errors = []
    for r in (8, 16, 32, 64):
        times, approx = modal_readings(model.modal_model(THETA, r), actuators, POINTS, model.nt)
        exact = np.array([solution.evaluate(POINTS, np.full(len(POINTS), t)).g for t in times])
        errors.append(np.abs(approx - exact).max() / np.abs(exact).max())
    # measured on this grid: 8.3e-2, 4.5e-2, 1.1e-2, 1.8e-3 (all 143 modes: 4.7e-9)
    assert errors[0] > errors[1] > errors[2] > errors[3]
    assert errors[-1] < 1e-2


def balanced(modal, sensors_paths, times, order, tolerance=0.0):
    psi = [modal.mode_values(p.position(times)) for p in sensors_paths]
    samples = modal.source_projection(GaussianSource(Path.static([0.5, 0.5])),
                                      np.array(np.meshgrid(np.linspace(0, 1, 9), np.linspace(0, 1, 9))).reshape(2, -1).T)
    return BalancedResponse(modal, psi, samples, tolerance=tolerance, max_order=order)


def test_balanced_model_at_full_order_is_the_modal_model(setting):
    model, actuators, _ = setting
    modal = model.modal_model(THETA, 12)
    times = np.linspace(0.0, 1.0, 41)
    paths = [Path.static([0.5, 0.5]), Path.waypoints([[0.1, 0.2], [0.6, 0.7]], 0, 1)]
    forcing = sum(modal.source_projection(a, a.path.position(times)) for a in actuators)
    full = balanced(modal, paths, times, order=4 * 12)
    assert full.order == 4 * 12
    readings = full.readings(full.simulate(times, forcing, refine=4))
    # the modal model stepped the same way (Crank-Nicolson on the same fine grid, forcing linear between samples)
    fine = np.linspace(0.0, 1.0, 40 * 4 + 1)
    f_fine = np.column_stack([np.interp(fine, times, forcing[:, k]) for k in range(12)])
    lam, c = modal.eigenvalues, modal.couplings
    y, g = np.zeros(12), np.zeros((3, 12))
    expected = [np.zeros((len(paths), 3))]
    for k in range(fine.size - 1):
        h = fine[k + 1] - fine[k]
        y_new = ((1 + h / 2 * lam) * y + h / 2 * (f_fine[k] + f_fine[k + 1])) / (1 - h / 2 * lam)
        g = ((1 + h / 2 * lam) * g + h / 2 * np.einsum("irs,s->ir", c, y + y_new)) / (1 - h / 2 * lam)
        y = y_new
        if (k + 1) % 4 == 0:
            expected.append(np.array([np.einsum("r,ir->i", modal.mode_values(p.position([fine[k + 1]]))[0], g)
                                      for p in paths]))
    expected = np.moveaxis(np.array(expected), 0, 1)  # (sensor, time, parameter)
    np.testing.assert_allclose(readings, expected, atol=1e-8 * np.abs(expected).max())


def test_balanced_model_converges_with_its_order(setting):
    model, actuators, _ = setting
    modal = model.modal_model(THETA, 30)
    times = np.linspace(0.0, 1.0, 31)
    paths = [Path.static([0.5, 0.5]), Path.static([0.2, 0.8])]
    forcing = sum(modal.source_projection(a, a.path.position(times)) for a in actuators)
    reference = balanced(modal, paths, times, order=120)
    exact = reference.readings(reference.simulate(times, forcing))
    errors, bounds = [], []
    for q in (4, 8, 16, 32):
        reduced = balanced(modal, paths, times, order=q)
        approx = reduced.readings(reduced.simulate(times, forcing))
        errors.append(max(np.abs(approx[j] - exact[j]).max() / np.abs(exact[j]).max() for j in range(2)))
        bounds.append(reduced.error_bound)
    # measured: errors 2.0e-1, 8.9e-2, 3.3e-2, 8.8e-4; bounds 0.85, 0.34, 0.064, 0.0021 (the bound holds here)
    assert errors == sorted(errors, reverse=True) and errors[-1] < 2e-3
    assert bounds == sorted(bounds, reverse=True)
    assert all(e <= b for e, b in zip(errors, bounds))
