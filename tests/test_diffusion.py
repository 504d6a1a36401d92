"""Tests of the 2-D diffusion model (plugins/oed_diffusion/model.py).

Every expected number comes from an independent truth: a manufactured exact
solution (derived by hand below), central finite differences of the scheme in
theta, of the spline in x or of the computed values in the actuators' paths
(for the adjoint), a plain implementation of the scheme, or the asymptotic
order of the discretization.
Grids are small so the whole file runs in a few seconds.
"""

import pickle
import re

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import splu

import oed.core.fleet
from oed.core import spline
from oed.core.fim import fisher_information
from oed.core.fleet import Path, Sensor
from oed.errors import InputError

from oed_diffusion.model import Diffusion2D, DiffusionSolution, GaussianSource

PI = np.pi
THETA = np.array([0.1, 0.6, 0.8])  # kappa = theta1 + theta2 x1 + theta3 x2 (section 6.1 nominal values)
GRIDS = (10, 20, 40)  # nx; nt = 2 nx


def observed_orders(errors):
    e = np.asarray(errors, dtype=float)
    return np.log2(e[:-1] / e[1:])


# -- manufactured solution -----------------------------------------------------
#
#   y*(x, t) = sin(pi x1) sin(pi x2) sin(2 t)      (zero at t = 0 and on the boundary)
#   kappa(x) = a + b x1 + c x2                      (a, b, c) = theta
#
# With S_i = sin(pi x_i), C_i = cos(pi x_i):
#   dy*/dt        = 2 S1 S2 cos(2t)
#   grad y*       = pi sin(2t) (C1 S2, S1 C2)
#   laplacian y*  = -2 pi^2 S1 S2 sin(2t)
#   div(kappa grad y*) = kappa laplacian y* + grad kappa . grad y*
#                      = sin(2t) [ -2 pi^2 kappa S1 S2 + pi (b C1 S2 + c S1 C2) ]
# so the source that makes y* the exact solution of dy/dt = div(kappa grad y) + F is
#   F = 2 S1 S2 cos(2t) + sin(2t) [ 2 pi^2 kappa S1 S2 - pi (b C1 S2 + c S1 C2) ].


def y_exact(x1, x2, t):
    return np.sin(PI * x1) * np.sin(PI * x2) * np.sin(2 * t)


def grad_exact(x1, x2, t):
    s = np.sin(2 * t)
    return np.stack(
        [PI * np.cos(PI * x1) * np.sin(PI * x2) * s, PI * np.sin(PI * x1) * np.cos(PI * x2) * s], axis=-1
    )


def manufactured_source(x1, x2, t):
    a, b, c = THETA
    s1, c1, s2, c2 = np.sin(PI * x1), np.cos(PI * x1), np.sin(PI * x2), np.cos(PI * x2)
    kappa = a + b * x1 + c * x2
    return 2 * s1 * s2 * np.cos(2 * t) + np.sin(2 * t) * (
        2 * PI**2 * kappa * s1 * s2 - PI * (b * c1 * s2 + c * s1 * c2)
    )


def test_manufactured_source_is_consistent():
    """The hand-derived F equals dy*/dt - div(kappa grad y*) by finite differences (checks the algebra)."""
    rng = np.random.default_rng(7)
    x1, x2, t = rng.uniform(0.05, 0.95, 20), rng.uniform(0.05, 0.95, 20), rng.uniform(0.1, 0.9, 20)
    d = 1e-4
    a, b, c = THETA

    def flux(x1, x2, t, k):  # kappa * d y*/dx_k by central differences
        e1, e2 = (d, 0.0) if k == 0 else (0.0, d)
        dy = (y_exact(x1 + e1, x2 + e2, t) - y_exact(x1 - e1, x2 - e2, t)) / (2 * d)
        return (a + b * x1 + c * x2) * dy

    div = (flux(x1 + d, x2, t, 0) - flux(x1 - d, x2, t, 0)) / (2 * d) + (
        flux(x1, x2 + d, t, 1) - flux(x1, x2 - d, t, 1)
    ) / (2 * d)
    dydt = (y_exact(x1, x2, t + d) - y_exact(x1, x2, t - d)) / (2 * d)
    np.testing.assert_allclose(manufactured_source(x1, x2, t), dydt - div, rtol=0, atol=1e-5)


@pytest.fixture(scope="module")
def manufactured():
    """Solutions of the manufactured problem on the grids nx = 10, 20, 40 (nt = 2 nx), horizon 1."""
    out = []
    for nx in GRIDS:
        model = Diffusion2D(forcing=manufactured_source, nx=nx, nt=2 * nx)
        out.append((model, model.solve(THETA, 1.0)))
    return out


def test_nodal_error_converges_at_order_2(manufactured):
    errors = []
    for model, solution in manufactured:
        x1, x2 = np.meshgrid(model.nodes, model.nodes, indexing="ij")
        assert solution.times[-1] == pytest.approx(1.0)
        errors.append(np.max(np.abs(solution.node_fields[-1, 0] - y_exact(x1, x2, 1.0))))
    orders = observed_orders(errors)
    # measured: errors 6.38e-3, 1.75e-3, 4.59e-4; orders 1.86, 1.93 (h = 1/11, 1/21, 1/41 halves
    # slightly less than exactly, so log2 of the ratio sits a little below 2)
    assert errors[0] < 1e-2
    assert np.all((orders >= 1.8) & (orders <= 2.3)), (errors, orders)


def test_off_grid_evaluation_converges_at_order_2(manufactured):
    rng = np.random.default_rng(0)
    x = rng.uniform(0.0, 1.0, (300, 2))
    t = rng.uniform(0.0, 1.0, 300)
    errors = []
    for _, solution in manufactured:
        y = solution.evaluate(x, t).y
        errors.append(np.max(np.abs(y - y_exact(x[:, 0], x[:, 1], t))))
    orders = observed_orders(errors)
    # measured: errors 5.6e-3, 1.5e-3, 3.9e-4; orders ~1.93, 1.92
    assert np.all((orders >= 1.8) & (orders <= 2.3)), (errors, orders)


def test_spatial_gradient_converges(manufactured):
    rng = np.random.default_rng(1)
    x = rng.uniform(0.0, 1.0, (300, 2))
    t = rng.uniform(0.0, 1.0, 300)
    errors = []
    for _, solution in manufactured:
        values = solution.evaluate(x, t, gradient=True)
        assert values.dy.shape == (300, 2) and values.dg.shape == (300, 3, 2)
        errors.append(np.max(np.abs(values.dy - grad_exact(x[:, 0], x[:, 1], t))))
    orders = observed_orders(errors)
    # measured: errors 2.1e-2, 5.4e-3, 1.4e-3; orders ~2.0, 1.9
    assert np.all(orders >= 1.8), (errors, orders)


# -- sensitivities: exact derivatives of the discrete scheme -------------------


def fd_sensitivity_disagreement(model, theta, actuators=(), step_scale=1e-4):
    """max |g - FD| / max |g| per parameter, on all nodes and time steps and at off-grid points."""
    theta = np.asarray(theta, dtype=float)
    solution = model.solve(theta, 1.0, actuators)
    rng = np.random.default_rng(3)
    x, t = rng.uniform(0, 1, (40, 2)), rng.uniform(0, 1, 40)
    g_off = solution.evaluate(x, t).g
    worst = []
    for i in range(theta.size):
        d = step_scale * max(1.0, abs(theta[i]))
        e = np.zeros_like(theta)
        e[i] = d
        plus, minus = model.solve(theta + e, 1.0, actuators), model.solve(theta - e, 1.0, actuators)
        fd = (plus.node_fields[:, 0] - minus.node_fields[:, 0]) / (2 * d)
        g = solution.node_fields[:, 1 + i]
        assert np.max(np.abs(g)) > 0
        fd_off = (plus.evaluate(x, t).y - minus.evaluate(x, t).y) / (2 * d)
        worst.append(
            max(
                np.max(np.abs(g - fd)) / np.max(np.abs(g)),
                np.max(np.abs(g_off[:, i] - fd_off)) / np.max(np.abs(g_off[:, i])),
            )
        )
    return np.array(worst)


def test_sensitivities_match_finite_differences_wave():
    model = Diffusion2D(nx=16, nt=32)  # the paper's wave forcing (default)
    worst = fd_sensitivity_disagreement(model, model.nominal_theta)
    # measured: 1.7e-7, 9.5e-9, 5.2e-9 (the O(d^2) truncation of the FD quotient)
    assert np.all(worst < 1e-6), worst


def test_sensitivities_match_finite_differences_moving_actuator():
    actuator = GaussianSource(oed.core.fleet.Path.waypoints([[0.2, 0.3], [0.7, 0.6]], 0, 1))
    model = Diffusion2D(forcing="none", nx=16, nt=32)
    theta = (0.1, -0.05, 0.2)
    worst = fd_sensitivity_disagreement(model, theta, [actuator])
    # measured: 2.7e-7, 1.2e-7, 5.0e-8
    assert np.all(worst < 1e-6), worst
    # The residual is the FD quotient's O(d^2) truncation, not a modelling error:
    # halving d divides it by ~4 (measured 4.000).
    half = fd_sensitivity_disagreement(model, theta, [actuator], step_scale=0.5e-4)
    assert np.all(worst / half > 3.0), (worst, half)


def test_spatial_gradient_of_sensitivities_matches_finite_differences():
    solution = Diffusion2D(nx=16, nt=32).solve(None, 1.0)
    rng = np.random.default_rng(2)
    x = rng.uniform(0.02, 0.98, (60, 2))
    t = rng.uniform(0.0, 1.0, 60)
    values = solution.evaluate(x, t, gradient=True)
    dx = 1e-5
    for k in range(2):
        e = np.zeros(2)
        e[k] = dx
        plus, minus = solution.evaluate(x + e, t), solution.evaluate(x - e, t)
        fd_g = (plus.g - minus.g) / (2 * dx)
        fd_y = (plus.y - minus.y) / (2 * dx)
        # measured: 3.0e-9 (x1) and 2.6e-9 (x2) for dg; 1.5e-9, 1.3e-9 for dy
        assert np.max(np.abs(values.dg[:, :, k] - fd_g)) < 1e-6 * np.max(np.abs(values.dg[:, :, k]))
        assert np.max(np.abs(values.dy[:, k] - fd_y)) < 1e-6 * np.max(np.abs(values.dy[:, k]))


# -- the stepping: the plain Crank-Nicolson scheme, reorganized ------------------


def plain_crank_nicolson(model, theta, horizon=1.0, actuators=()):
    """The scheme as written in the module docstring, step by step: (nt+1, m+1, n+2, n+2) node fields.

    Default LU ordering, the explicit product with I + dt/2 A, the state and then its
    sensitivities at every step: the straightforward implementation, kept as a reference.
    """
    n, nt = model.nx, model.nt
    dt = horizon / nt
    ops = model.operators()
    a = sum(t * op for t, op in zip(theta, ops))
    eye = sp.identity(n * n, format="csc")
    lu = splu((eye - dt / 2 * a).tocsc())
    explicit = (eye + dt / 2 * a).tocsr()
    x1, x2 = np.meshgrid(model.nodes[1:-1], model.nodes[1:-1], indexing="ij")
    x1, x2 = x1.ravel(), x2.ravel()
    times = np.linspace(0.0, horizon, nt + 1)
    m = len(theta)
    fields = np.zeros((nt + 1, m + 1, n * n))
    for k in range(nt):
        f = model._source(times[k], actuators, x1, x2) + model._source(times[k + 1], actuators, x1, x2)
        y_old, g_old = fields[k, 0], fields[k, 1:]
        y_new = lu.solve(explicit @ y_old + dt / 2 * f)
        rhs = explicit @ g_old.T + dt / 2 * np.column_stack([op @ (y_old + y_new) for op in ops])
        fields[k + 1, 0] = y_new
        fields[k + 1, 1:] = lu.solve(rhs).T
    full = np.zeros((nt + 1, m + 1, n + 2, n + 2))
    full[:, :, 1:-1, 1:-1] = fields.reshape(nt + 1, m + 1, n, n)
    return full


@pytest.mark.parametrize("case", ["default grid, wave", "two actuators"])
def test_stepping_equals_the_plain_scheme(case):
    """Lagged 4-column solves, I + dt/2 A = 2I - (I - dt/2 A) and the MMD ordering change only roundoff."""
    if case == "default grid, wave":
        model, theta, actuators = Diffusion2D(), THETA, ()
    else:
        model, theta = Diffusion2D(forcing="none", nx=14, nt=28), np.array([0.1, -0.05, 0.2])
        actuators = (GaussianSource(Path.waypoints([[0.2, 0.3], [0.7, 0.6], [0.4, 0.8]], 0, 1)),
                     GaussianSource(Path.static([0.6, 0.3]), amplitude=300.0, width=30.0))
    solution = model.solve(theta, 1.0, actuators)
    reference = plain_crank_nicolson(model, theta, 1.0, actuators)
    assert solution.node_fields.shape == reference.shape
    for f in range(reference.shape[1]):
        scale = np.abs(reference[:, f]).max()
        assert scale > 0
        # measured: 6.1e-15 .. 1.5e-14 (default grid), 1.8e-15 .. 4.5e-15 (actuators)
        assert np.abs(solution.node_fields[:, f] - reference[:, f]).max() <= 1e-12 * scale, f
    # and the spline coefficients (fitted in a different layout) match the reference fit
    rng = np.random.default_rng(5)
    x, t = rng.uniform(0, 1, (50, 2)), rng.uniform(0, 1, 50)
    coef = np.moveaxis(spline.fit_coefficients(reference, (2, 3)), 1, 3)
    k, w = spline.locate(t * model.nt, model.nt)
    i1, u1 = spline.locate(x[:, 0] * (model.nx + 1), model.nx + 1)
    i2, u2 = spline.locate(x[:, 1] * (model.nx + 1), model.nx + 1)
    b1, b2 = spline.basis(u1)[0], spline.basis(u2)[0]
    expected = np.zeros((50, reference.shape[1]))
    for p in range(50):
        cell = (slice(i1[p], i1[p] + 4), slice(i2[p], i2[p] + 4))
        block = (1 - w[p]) * coef[k[p]][cell] + w[p] * coef[k[p] + 1][cell]
        expected[p] = np.einsum("a,b,abf->f", b1[p], b2[p], block)
    values = solution.evaluate(x, t)
    np.testing.assert_allclose(values.y, expected[:, 0], rtol=0, atol=1e-12 * np.abs(expected[:, 0]).max())
    np.testing.assert_allclose(values.g, expected[:, 1:], rtol=0, atol=1e-12 * np.abs(expected[:, 1:]).max())


# -- pullback: the discrete adjoint ------------------------------------------------

ADJOINT_THETA = np.array([0.1, -0.05, 0.2])  # section 6.2


def adjoint_case():
    model = Diffusion2D(forcing="wave", nx=14, nt=28)  # the wave does not depend on the actuators
    actuators = (GaussianSource(Path.waypoints([[0.2, 0.3], [0.7, 0.6], [0.4, 0.8]], 0.1, 0.9)),
                 GaussianSource(Path.static([0.6, 0.3]), amplitude=300.0, width=30.0))
    rng = np.random.default_rng(11)
    x, t = rng.uniform(0, 1, (40, 2)), rng.uniform(0, 1, 40)
    x[:3] = [[0.0, 0.4], [0.3, 1.0], [1.0, 1.0]]  # on the boundary: Dirichlet zeros, no gradient
    t[3:7] = [0.0, 1.0, 0.5, 1 / 28]  # the ends of the horizon and time nodes
    x[5] = model.nodes[[4, 9]]  # a grid node
    return model, actuators, x, t, rng.standard_normal((40, 3)), rng.standard_normal(40)


def functional(model, actuators, x, t, g_bar, y_bar):
    values = model.solve(ADJOINT_THETA, 1.0, actuators).evaluate(x, t)
    return float(np.sum(g_bar * values.g) + np.sum(y_bar * values.y))


def fd_actuator_gradients(model, actuators, x, t, g_bar, y_bar, step):
    out = []
    for i, actuator in enumerate(actuators):
        fd = np.zeros_like(actuator.path.points)
        for idx in np.ndindex(fd.shape):
            moved = []
            for sign in (1, -1):
                points = actuator.path.points.copy()
                points[idx] += sign * step
                inputs = list(actuators)
                inputs[i] = actuator.moved(Path(actuator.path.times, points))
                moved.append(functional(model, inputs, x, t, g_bar, y_bar))
            fd[idx] = (moved[0] - moved[1]) / (2 * step)
        out.append(fd)
    return out


def test_pullback_matches_finite_differences():
    model, actuators, x, t, g_bar, y_bar = adjoint_case()
    solution = model.solve(ADJOINT_THETA, 1.0, actuators)
    gradients = solution.pullback(x, t, g_bar, y_bar)
    assert [g.shape for g in gradients] == [(3, 2), (1, 2)]
    errors = {}
    for step in (1e-4, 5e-5):
        fd = fd_actuator_gradients(model, actuators, x, t, g_bar, y_bar, step)
        errors[step] = np.array([np.abs(g - f).max() / np.abs(g).max() for g, f in zip(gradients, fd)])
    # measured: 1.1e-7, 1.8e-7 at step 1e-4 and 2.8e-8, 4.4e-8 at 5e-5 (ratios 4.001, 3.999):
    # the residual is the central quotient's O(step^2) truncation
    assert np.all(errors[5e-5] <= 1e-6), errors
    assert np.all((errors[1e-4] / errors[5e-5] > 3.5) & (errors[1e-4] / errors[5e-5] < 4.5)), errors


def test_pullback_of_the_state_alone_and_of_g_alone_add_up():
    model, actuators, x, t, g_bar, y_bar = adjoint_case()
    solution = model.solve(ADJOINT_THETA, 1.0, actuators)
    both = solution.pullback(x, t, g_bar, y_bar)
    only_g = solution.pullback(x, t, g_bar)
    only_y = solution.pullback(x, t, np.zeros_like(g_bar), y_bar)
    for b, g, y in zip(both, only_g, only_y):
        np.testing.assert_allclose(b, g + y, rtol=1e-12, atol=1e-12 * np.abs(b).max())
    # boundary points see the Dirichlet zeros: their cotangents change nothing
    bumped = g_bar.copy()
    bumped[:3] += 100.0
    for b, c in zip(only_g, solution.pullback(x, t, bumped)):
        np.testing.assert_array_equal(b, c)


def test_pullback_reuses_the_lu_as_its_transpose_and_survives_pickling():
    model, actuators, x, t, g_bar, y_bar = adjoint_case()
    solution = model.solve(ADJOINT_THETA, 1.0, actuators)
    stepping = solution._stepping
    # the A_i are exactly symmetric, so M^T x = b is solved with the forward LU as it is
    assert stepping.transposed == "N" and (stepping.matrix != stepping.matrix.T).nnz == 0
    expected = solution.pullback(x, t, g_bar, y_bar)
    stepping.transposed = "T"  # SuperLU's own transposed solve: the same up to roundoff
    for a, b in zip(expected, solution.pullback(x, t, g_bar, y_bar)):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12 * np.abs(a).max())
    stepping.transposed = "N"
    copy = pickle.loads(pickle.dumps(solution))  # the SuperLU object stays behind and is rebuilt
    for a, b in zip(expected, copy.pullback(x, t, g_bar, y_bar)):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12 * np.abs(a).max())


def test_pullback_inputs_and_limits():
    model, actuators, x, t, g_bar, y_bar = adjoint_case()
    assert model.solve(ADJOINT_THETA, 1.0).pullback(x, t, g_bar) == []  # no actuators, nothing to pull back to
    solution = model.solve(ADJOINT_THETA, 1.0, actuators)
    with pytest.raises(InputError) as info:
        solution.pullback(x, t, g_bar[:, :2])
    assert info.value.field == "g_bar"
    with pytest.raises(InputError) as info:
        solution.pullback(x, t, g_bar, y_bar[:5])
    assert info.value.field == "y_bar"
    with pytest.raises(InputError):
        solution.pullback([[1.5, 0.5]], [0.5], g_bar[:1])
    rebuilt = DiffusionSolution(solution.times, solution.node_fields, solution.theta, solution.parameter_names,
                                solution.discretization, actuators)  # fields alone, no factorization
    with pytest.raises(NotImplementedError):
        rebuilt.pullback(x, t, g_bar)


# -- kappa must be positive ----------------------------------------------------


@pytest.mark.parametrize(
    "theta, minimum",
    [
        ((0.1, -0.6, 0.0), -0.5),  # kappa(1, x2) = -0.5
        ((0.1, 0.0, -0.2), -0.1),  # kappa(x1, 1) = -0.1
        ((0.1, -0.1, 0.0), 0.0),  # kappa(1, x2) = 0: not > 0
        ((-0.1, 0.0, 0.0), -0.1),  # negative everywhere
    ],
)
def test_nonpositive_kappa_is_rejected(theta, minimum):
    model = Diffusion2D(nx=6, nt=4)
    with pytest.raises(InputError) as info:
        model.solve(theta, 1.0)
    message = str(info.value)
    assert "kappa" in message
    assert info.value.field == "model.theta"
    match = re.search(r"x = \(([-0-9.e]+), ([-0-9.e]+)\)", message)
    assert match, message
    x1, x2 = float(match.group(1)), float(match.group(2))
    assert 0 <= x1 <= 1 and 0 <= x2 <= 1
    a, b, c = theta
    # the named point is where kappa attains its minimum over the square (a corner or an edge)
    assert a + b * x1 + c * x2 == pytest.approx(minimum, abs=1e-12)
    assert f"{minimum:.4g}" in message


def test_positive_kappa_is_accepted():
    model = Diffusion2D(forcing="none", nx=6, nt=4)
    solution = model.solve((0.1, -0.05, 0.2), 1.0)  # kappa >= 0.05 at (1, 0)
    assert np.all(np.isfinite(solution.node_fields))


# -- grid refinement of the paper's FIM ----------------------------------------

PAPER_SENSORS = [Sensor(Path.static(p)) for p in [(0.1, 0.1), (0.1, 0.5), (0.1, 0.9)]]
FIM_GRIDS = (20, 40, 80)


@pytest.fixture(scope="module")
def paper_fims():
    return {nx: fisher_information(Diffusion2D(nx=nx, nt=2 * nx).solve(None, 1.0), PAPER_SENSORS) for nx in FIM_GRIDS}


def test_fim_converges_at_order_2_under_refinement(paper_fims):
    """Three-grid observed order of the FIM of the paper's three static sensors with the wave.

    On nx = 10, 20, 40 the sequence is still pre-asymptotic (the wave's width,
    standard deviation 0.1, is about one cell at nx = 10): measured orders of
    M11, M22, M33 there are 1.10, 1.35, 1.32. From nx = 20 on the order is 2.
    """
    fims = np.array([paper_fims[nx] for nx in FIM_GRIDS])
    diffs = np.diff(fims, axis=0)
    # measured: M11 1.93, M22 1.91, M33 1.97, Frobenius norm 1.93
    for i in range(3):
        order = np.log2(abs(diffs[0, i, i]) / abs(diffs[1, i, i]))
        assert 1.6 <= order <= 2.4, (i, order, fims[:, i, i])
    order = np.log2(np.linalg.norm(diffs[0]) / np.linalg.norm(diffs[1]))
    assert 1.6 <= order <= 2.4, order


def test_default_grid_within_half_percent_of_converged(paper_fims):
    """The default grid keeps every FIM entry of the paper's Fig. 2 setting within 0.5% (docs/convergence.md)."""
    f40, f80 = paper_fims[40], paper_fims[80]
    converged = f80 + (f80 - f40) / 3  # Richardson extrapolation for order 2 (observed 1.93 above)
    default = fisher_information(Diffusion2D().solve(None, 1.0), PAPER_SENSORS)
    relative = np.abs(default - converged) / np.abs(converged)
    # measured at nx=40, nt=80: M11 -0.63%, which is why the default is finer
    assert np.max(relative) <= 5e-3, relative


def test_boundary_values_are_the_dirichlet_data_exactly():
    solution = Diffusion2D(nx=10, nt=10).solve()
    edge = np.array([[0.0, 0.3], [1.0, 0.7], [0.4, 0.0], [0.6, 1.0], [0.0, 0.0]])
    values = solution.evaluate(edge, np.full(len(edge), 0.5))
    assert np.all(values.y == 0.0) and np.all(values.g == 0.0)
    # so a sensor on the boundary learns nothing: its FIM is exactly singular, not 1e-33
    fim = fisher_information(solution, [Sensor(Path.static([0.0, 0.5]))])
    assert np.all(fim == 0.0)
