"""Tests of the Fisher information matrix (oed/core/fim.py, eq. 8) and svec/smat (eq. 32).

Truths: direct quadrature of the grid sensitivities (independent of the spline
and of `information_rate`), the exact integral of their piecewise-linear time
interpolant over a window, the 1/sigma^2 scaling, additivity over sensors and
over adjacent windows, and hand-written svec examples.
"""

import numpy as np
import pytest
from scipy.integrate import simpson

from oed.core.fim import fisher_information, information_rate, lower_triangle_indices, smat, svec
from oed.core.fleet import Path, Sensor
from oed.core.geometry import Window
from oed.errors import InputError

try:
    from oed_diffusion.model import Diffusion2D
except ImportError:  # plugin not installed: use the source tree
    import os
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), os.pardir, "plugins"))
    from oed_diffusion.model import Diffusion2D


@pytest.fixture(scope="module")
def model():
    return Diffusion2D(nx=9, nt=200)  # h = 0.1: (0.1, 0.5) etc. are grid nodes


@pytest.fixture(scope="module")
def solution(model):
    return model.solve(None, 1.0)


def node_sensor(model, i, j, sigma=1.0):
    return Sensor(Path.static([model.nodes[i], model.nodes[j]]), sigma)


@pytest.mark.parametrize("i, j", [(1, 5), (3, 2), (7, 8)])
def test_static_node_sensor_equals_quadrature_of_node_history(model, solution, i, j):
    fim = fisher_information(solution, [node_sensor(model, i, j)])
    g = solution.node_fields[:, 1:, i, j]  # (nt+1, m): the sensitivity history at the node
    outer = np.einsum("ti,tj->tij", g, g)
    t = solution.times
    # by hand, the same rule as eq. 8's implementation: exact up to roundoff
    by_trapezoid = np.trapezoid(outer, t, axis=0)
    np.testing.assert_allclose(fim, by_trapezoid, rtol=1e-12, atol=1e-14 * np.abs(by_trapezoid).max())
    # an independent rule: the difference is the trapezoid's O(dt^2) error
    by_simpson = simpson(outer, x=t, axis=0)
    relative = np.abs(fim - by_simpson).max() / np.abs(by_simpson).max()
    assert relative < 5e-5, relative  # measured: 4e-7 .. 9e-6 at nt = 200 (by hand trapezoid: <= 2e-15)
    assert np.abs(fim).max() > 0


def test_sigma_scaling(model, solution):
    where = Path.static([0.3, 0.6])
    one = fisher_information(solution, [Sensor(where, 1.0)])
    two_noisy = fisher_information(solution, [Sensor(where, 2.0), Sensor(where, 2.0)])
    np.testing.assert_allclose(two_noisy, one / 2, rtol=1e-13, atol=0)
    np.testing.assert_allclose(fisher_information(solution, [Sensor(where, 0.5)]), 4 * one, rtol=1e-13, atol=0)


def test_sigma_one_is_eq8_sum_of_integrals(model, solution):
    """With sigma = 1, M = sum_j int g(x_j(t), t) g^T dt; the integrand computed here from evaluate()."""
    sensors = [
        Sensor(Path.static([0.1, 0.1])),
        Sensor(Path.static([0.1, 0.5])),
        Sensor(Path.waypoints([[0.2, 0.2], [0.8, 0.7], [0.4, 0.9]], 0.0, 1.0)),
    ]
    t = solution.times
    expected = np.zeros((3, 3))
    for s in sensors:
        g = solution.evaluate(s.path.position(t), t).g
        expected += np.trapezoid(g[:, :, None] * g[:, None, :], t, axis=0)
    np.testing.assert_allclose(fisher_information(solution, sensors), expected, rtol=1e-12, atol=0)


def test_fim_symmetric_psd_and_additive(solution):
    moving = Sensor(Path.waypoints([[0.1, 0.1], [0.9, 0.5], [0.5, 0.9]], 0.0, 1.0))
    static = Sensor(Path.static([0.4, 0.3]))
    f1 = fisher_information(solution, [moving])
    f2 = fisher_information(solution, [static])
    f12 = fisher_information(solution, [moving, static])
    for f in (f1, f2, f12):
        np.testing.assert_array_equal(f, f.T)
        eigenvalues = np.linalg.eigvalsh(f)
        assert eigenvalues.min() >= -1e-12 * eigenvalues.max()
    np.testing.assert_allclose(f12, f1 + f2, rtol=1e-13, atol=0)
    # rank one integrand summed over time: positive definite for a moving sensor
    assert np.linalg.eigvalsh(f12).min() > 0


def test_information_rate_integrates_to_fim(solution):
    sensors = [Sensor(Path.waypoints([[0.2, 0.8], [0.7, 0.2]], 0.0, 1.0), 0.7), Sensor(Path.static([0.5, 0.5]))]
    t = solution.times
    rate = information_rate(solution, sensors, t)
    assert rate.shape == (t.size, 3, 3)
    np.testing.assert_allclose(np.trapezoid(rate, t, axis=0), fisher_information(solution, sensors), rtol=1e-13)
    # each rate is sum_j g g^T / sigma_j^2: symmetric PSD, rank <= number of sensors
    k = 57
    eigenvalues = np.linalg.eigvalsh(rate[k])
    assert eigenvalues.min() >= -1e-12 * eigenvalues.max()
    assert np.linalg.matrix_rank(rate[k], tol=1e-10 * eigenvalues.max()) <= 2


# -- svec / smat (eq. 32) ------------------------------------------------------


def test_svec_explicit_order():
    a = np.array([[11.0, 21.0, 31.0], [21.0, 22.0, 32.0], [31.0, 32.0, 33.0]])
    np.testing.assert_array_equal(svec(a), [11.0, 21.0, 31.0, 22.0, 32.0, 33.0])  # A11, A21, A31, A22, A32, A33
    np.testing.assert_array_equal(smat([11.0, 21.0, 31.0, 22.0, 32.0, 33.0]), a)
    rows, cols = lower_triangle_indices(3)
    assert list(zip(rows.tolist(), cols.tolist())) == [(0, 0), (1, 0), (2, 0), (1, 1), (2, 1), (2, 2)]
    # svec reads the lower triangle only
    b = a.copy()
    b[0, 1] = b[0, 2] = b[1, 2] = -1.0
    np.testing.assert_array_equal(svec(b), svec(a))


@pytest.mark.parametrize("m", [1, 2, 3, 4, 5])
def test_svec_smat_round_trip(m):
    rng = np.random.default_rng(m)
    a = rng.standard_normal((m, m))
    a = a + a.T
    v = svec(a)
    assert v.shape == (m * (m + 1) // 2,)
    np.testing.assert_array_equal(smat(v), a)
    w = rng.standard_normal(m * (m + 1) // 2)
    np.testing.assert_array_equal(svec(smat(w)), w)
    # batched
    stack = np.stack([a, 2 * a])
    np.testing.assert_array_equal(smat(svec(stack)), stack)


def test_smat_rejects_bad_length():
    with pytest.raises(ValueError):
        smat(np.zeros(4))


# -- sensors --------------------------------------------------------------------


@pytest.mark.parametrize("sigma", [0.0, -1.0, np.nan, np.inf])
def test_sensor_sigma_must_be_positive(sigma):
    with pytest.raises(InputError) as info:
        Sensor(Path.static([0.5, 0.5]), sigma, name="s1")
    assert "sigma" in str(info.value)
    assert info.value.field == "s1.sigma"


def test_static_fim_gradient_matches_central_differences(solution):
    from oed.core.fim import static_fim_and_gradient

    points, sigmas, h = np.array([[0.3, 0.4], [0.7, 0.2]]), np.array([1.0, 0.5]), 1e-6
    fim, dfim = static_fim_and_gradient(solution, points, sigmas)
    direct = fisher_information(solution, [Sensor(Path.static(p), s) for p, s in zip(points, sigmas)])
    np.testing.assert_allclose(fim, direct, rtol=1e-12)
    for j in range(2):
        for k in range(2):
            step = np.zeros_like(points)
            step[j, k] = h
            fd = (static_fim_and_gradient(solution, points + step, sigmas)[0]
                  - static_fim_and_gradient(solution, points - step, sigmas)[0]) / (2 * h)
            # measured 5e-11 .. 2e-10: the O(h^2) truncation of the quotient
            np.testing.assert_allclose(dfim[j, k], fd, atol=1e-7 * np.abs(fd).max())


# -- the FIM over a time window --------------------------------------------------


def test_no_window_is_the_whole_horizon(solution):
    sensors = [Sensor(Path.waypoints([[0.2, 0.8], [0.7, 0.2]], 0.0, 1.0)), Sensor(Path.static([0.5, 0.5]), 0.5)]
    whole = fisher_information(solution, sensors)
    np.testing.assert_array_equal(fisher_information(solution, sensors, Window(0.0, 1.0)), whole)
    t = solution.times
    np.testing.assert_array_equal(whole, np.trapezoid(information_rate(solution, sensors, t), t, axis=0))


@pytest.mark.parametrize("k", [1, 57, 120, 199])
def test_windows_meeting_at_a_node_add_up(solution, k):
    sensors = [Sensor(Path.waypoints([[0.1, 0.1], [0.9, 0.5], [0.5, 0.9]], 0.0, 1.0)), Sensor(Path.static([0.4, 0.3]))]
    a = solution.times[k]
    left = fisher_information(solution, sensors, Window(0.0, a))
    right = fisher_information(solution, sensors, Window(a, 1.0))
    whole = fisher_information(solution, sensors)
    np.testing.assert_allclose(left + right, whole, rtol=1e-13, atol=1e-15 * np.abs(whole).max())
    assert np.abs(left).max() > 0 and np.abs(right).max() > 0


def test_windowed_fim_against_the_exact_integral_of_the_interpolant(model):
    """At a grid node the sensitivities are linear in time between steps (as evaluate interpolates them).

    The exact integral of g g^T of that piecewise-linear g over [t0, tf], with g(t0), g(tf)
    interpolated by hand, is an independent rule; the trapezoid's error against it is
    -(1/6) sum (dt_i)(dg_i dg_i^T), O(dt^2), and the windowed FIM reproduces by-hand
    trapezoid sums on [t0, inner nodes, tf] to roundoff.
    """
    window = Window(0.2371, 0.8133)  # neither end is a time node
    errors = []
    for nt in (100, 200):
        fine = Diffusion2D(nx=9, nt=nt)
        solution = fine.solve(None, 1.0)
        fim = fisher_information(solution, [node_sensor(fine, 3, 6)], window)
        t = solution.times
        history = solution.node_fields[:, 1:, 3, 6]
        nodes = np.concatenate([[window.t0], t[(t > window.t0) & (t < window.tf)], [window.tf]])
        g = np.column_stack([np.interp(nodes, t, history[:, i]) for i in range(3)])
        outer = np.einsum("ti,tj->tij", g, g)
        np.testing.assert_allclose(fim, np.trapezoid(outer, nodes, axis=0), rtol=1e-12)
        # exact: int_a^b u v = (b - a)/6 (2 u_a v_a + u_a v_b + u_b v_a + 2 u_b v_b) for linear u, v
        ga, gb, dt = g[:-1], g[1:], np.diff(nodes)
        exact = np.einsum("t,tij->ij", dt / 6, 2 * np.einsum("ti,tj->tij", ga, ga) + np.einsum("ti,tj->tij", ga, gb)
                          + np.einsum("ti,tj->tij", gb, ga) + 2 * np.einsum("ti,tj->tij", gb, gb))
        errors.append(np.abs(fim - exact).max() / np.abs(exact).max())
    # measured: 7.6e-5 (nt = 100), 1.9e-5 (nt = 200): order 1.99
    assert errors[0] < 2e-4, errors
    assert 1.8 < np.log2(errors[0] / errors[1]) < 2.2, errors


def test_window_outside_the_solution_is_named(solution):
    sensors = [Sensor(Path.static([0.5, 0.5]))]
    with pytest.raises(InputError) as info:
        fisher_information(solution, sensors, Window(0.5, 1.5))
    assert info.value.field == "window" and "[0, 1]" in str(info.value)
    with pytest.raises(InputError) as info:
        fisher_information(solution, sensors, (0.0, 0.5))
    assert info.value.field == "window"
