"""Tests of the least-squares estimator of the online experiment (plugins/oed_online/estimator.py).

Truths: central finite differences of the estimator's own residual (for its
Jacobian), exact recovery from noise-free data of the same model, the
statistics of a Gaussian sample over 100 noise seeds (Wishart likelihood-ratio
test of the covariance, binomial coverage of the intervals), the second-order
convergence of the grid bias, and the closed-form admissible set of eq. 47
(kappa linear: its minimum over the unit square is at a corner).

Choices: theta_true = (0.15, 0.5, 0.7) (kappa in [0.15, 1.35]), estimated from
section 6.1's theta^0 = (0.1, 0.6, 0.8); three sensors on bent paths from
Fig. 2a's starts, a sample every 0.02 (150 samples), sigma = 1e-3; coarse
grids (20 x 40) so that a fit takes ~0.06 s.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from oed.core.fleet import Path, Sensor
from oed.errors import InputError, SolverError
from oed.plugins import default_registry
from oed_diffusion.model import Diffusion2D
from oed_online import LeastSquaresEstimator, Measurements, PDESimulator, sample_information

THETA_TRUE = np.array([0.15, 0.5, 0.7])
THETA0 = np.array([0.1, 0.6, 0.8])  # section 6.1
GRID = {"nx": 20, "nt": 40}
SIGMA = 1e-3


def fleet(sigma=SIGMA) -> list[Sensor]:
    paths = [Path.waypoints([[0.1, 0.1], [0.5, 0.3], [0.9, 0.2]], 0.0, 1.0),
             Path.waypoints([[0.1, 0.5], [0.6, 0.5], [0.8, 0.6]], 0.0, 1.0),
             Path.waypoints([[0.1, 0.9], [0.4, 0.7], [0.9, 0.8]], 0.0, 1.0)]
    return [Sensor(p, sigma, f"s{j + 1}") for j, p in enumerate(paths)]


def kappa_min(theta) -> float:
    """min of theta1 + theta2 x1 + theta3 x2 over [0, 1]^2: at a corner (independent of the model's check)."""
    a, b, c = theta
    return min(a, a + b, a + c, a + b + c)


class SpyDiffusion(Diffusion2D):
    """The diffusion model, recording every theta it is asked to solve for."""

    def __init__(self, **options):
        super().__init__(**options)
        self.solved: list[np.ndarray] = []

    def solve(self, theta=None, horizon=1.0, actuators=()):
        self.solved.append(np.array(theta, dtype=float))
        return super().solve(theta, horizon, actuators)


def measure(theta_true=THETA_TRUE, grid=GRID, noise=False, seed=0, t_end=1.0, sample_every=0.02) -> Measurements:
    sim = PDESimulator(Diffusion2D, theta_true, sample_every=sample_every, seed=seed, noise=noise, grid=grid).setup()
    return sim.make_step(0.0, t_end, fleet())


@pytest.fixture(scope="module")
def exact_data() -> Measurements:
    return measure()


# -- the Jacobian ---------------------------------------------------------------------

def test_jacobian_matches_central_differences_of_the_residual(exact_data):
    est = LeastSquaresEstimator(Diffusion2D(**GRID), THETA0).setup()
    est.data = exact_data
    theta = np.array([0.12, 0.55, 0.75])
    jac = est.jacobian(theta)
    h = 1e-5
    fd = np.column_stack([(est.residual(theta + h * e) - est.residual(theta - h * e)) / (2 * h) for e in np.eye(3)])
    error = np.abs(fd - jac).max() / np.abs(jac).max()
    assert error < 1e-6, error  # measured 4.4e-10 (O(h^2): 4.4e-8 at h = 1e-4)


# -- noise-free data: exact recovery, one solve per evaluation ------------------------------

def test_noise_free_data_recover_theta_true(exact_data):
    model = SpyDiffusion(**GRID)
    est = LeastSquaresEstimator(model, THETA0).setup()
    estimate = est.make_step(exact_data)
    assert estimate.success, estimate.summary()
    assert np.abs(estimate.theta_hat - THETA_TRUE).max() < 1e-8  # measured 2.4e-15
    assert estimate.residual_norm < 1e-8 and estimate.n_data == 150
    # one solve per new theta, none for the Jacobian, none again at theta_hat
    assert len(model.solved) == estimate.solves == estimate.evaluations - estimate.rejected
    assert len({t.tobytes() for t in model.solved}) == len(model.solved)
    np.testing.assert_array_equal(estimate.solution.theta, estimate.theta_hat)
    assert estimate.iterations >= 1 and estimate.seconds > 0
    # covariance = (J^T J)^-1 = inverse of the FIM of the samples at theta_hat
    np.testing.assert_allclose(estimate.covariance,
                               np.linalg.inv(sample_information(estimate.solution, exact_data)), rtol=1e-8)


def test_actuator_driven_data_recover_theta_true():
    """Section 6.2's setting: no wave, a mobile Gaussian source (eq. 54) drives the field."""
    import functools

    from oed_diffusion.model import GaussianSource

    source = GaussianSource(Path.waypoints([[0.2, 0.8], [0.8, 0.2]], 0.0, 1.0), "a1")
    sim = PDESimulator(functools.partial(Diffusion2D, forcing="none"), THETA_TRUE, sample_every=0.02, noise=False,
                       grid=GRID, actuators=[source]).setup()
    est = LeastSquaresEstimator(Diffusion2D(forcing="none", **GRID), THETA0, actuators=[source]).setup()
    estimate = est.make_step(sim.make_step(0.0, 1.0, fleet()))
    assert estimate.success and np.abs(estimate.theta_hat - THETA_TRUE).max() < 1e-8
    assert estimate.solution.actuators == (source,)


def test_data_accumulate_and_the_next_step_starts_from_the_last_estimate():
    sim = PDESimulator(Diffusion2D, THETA_TRUE, sample_every=0.02, noise=False, grid=GRID).setup()
    model = SpyDiffusion(**GRID)
    est = LeastSquaresEstimator(model, THETA0).setup()
    first = est.make_step(sim.make_step(0.0, 0.5, fleet()))
    assert first.success and first.n_data == 75
    solved_before = len(model.solved)
    second = est.make_step(sim.make_step(0.5, 1.0, fleet()))
    assert second.success and second.n_data == 150 and len(est.data) == 150
    assert np.abs(second.theta_hat - THETA_TRUE).max() < 1e-8
    # the start of step 2 is step 1's estimate, whose solve is reused, not repeated
    assert all(not np.array_equal(t, first.theta_hat) for t in model.solved[solved_before:])
    assert len(model.solved) - solved_before == second.solves


# -- noisy data: the Gauss-Newton covariance is the covariance of the estimates ------------------

SEEDS = range(100)
MC_GRID = {"nx": 12, "nt": 24}  # the statistics do not depend on the grid (same model for data and fit): 3 s


@pytest.fixture(scope="module")
def monte_carlo():
    model = Diffusion2D(**MC_GRID)
    estimates = []
    for seed in SEEDS:
        estimate = LeastSquaresEstimator(model, THETA0).setup().make_step(measure(noise=True, seed=seed, grid=MC_GRID))
        assert estimate.success, estimate.summary()
        estimates.append(estimate)
    data = measure(grid=MC_GRID)  # positions, times and sigma are the same for every seed
    covariance = np.linalg.inv(sample_information(model.solve(THETA_TRUE), data))  # GN at theta_true
    return estimates, covariance


def likelihood_ratio(deviations: np.ndarray, covariance: np.ndarray) -> float:
    """N (tr S - log det S - m) for S the sample covariance of the whitened deviations (known mean 0).

    If deviations ~ N(0, covariance), N S ~ Wishart(N, I) and this statistic is
    asymptotically chi^2 with m (m + 1) / 2 degrees of freedom.
    """
    z = np.linalg.solve(np.linalg.cholesky(covariance), deviations.T).T
    s = z.T @ z / len(z)
    return len(z) * (np.trace(s) - np.log(np.linalg.det(s)) - s.shape[0])


def test_monte_carlo_covariance_is_the_gauss_newton_covariance(monte_carlo):
    """Tolerance: the sampling error of a covariance estimated from N = 100 draws, as a test at level 1e-3."""
    estimates, covariance = monte_carlo
    deviations = np.array([e.theta_hat - THETA_TRUE for e in estimates])
    threshold = stats.chi2.ppf(0.999, 6)  # 22.5
    assert likelihood_ratio(deviations, covariance) < threshold  # measured 5.25 (p = 0.51)
    # the test has power: a covariance off by a factor 2 either way is rejected
    assert likelihood_ratio(deviations, 2 * covariance) > threshold  # measured 82
    assert likelihood_ratio(deviations, covariance / 2) > threshold  # measured 59
    # unbiased to the sampling error of the mean: |mean| < 4 standard errors of a mean of N draws (measured 1.7)
    assert np.all(np.abs(deviations.mean(axis=0)) < 4 * np.sqrt(np.diag(covariance) / len(deviations)))
    # each fit's covariance at its theta_hat is the one at theta_true, up to the linearization
    for estimate in estimates:
        np.testing.assert_allclose(estimate.covariance, covariance, rtol=2e-2)  # measured 4e-3


def test_nominal_95_percent_intervals_cover_95_percent(monte_carlo):
    estimates, _ = monte_carlo
    n = len(estimates)
    low, high = stats.binom.ppf([0.0005, 0.9995], n, 0.95)  # 99.9% of Binomial(100, 0.95): [87, 100]
    z = stats.norm.ppf(0.975)
    inside = np.array([np.abs(e.theta_hat - THETA_TRUE) <= z * e.standard_errors for e in estimates])
    for i, count in enumerate(inside.sum(axis=0)):  # measured 99, 98, 95
        assert low <= count <= high, f"theta{i + 1}: {count} of {n} intervals cover"
    radius = stats.chi2.ppf(0.95, 3)
    ellipsoid = sum((e.theta_hat - THETA_TRUE) @ np.linalg.solve(e.covariance, e.theta_hat - THETA_TRUE) <= radius
                    for e in estimates)
    assert low <= ellipsoid <= high  # measured 97


# -- data of a finer grid: the bias is the grid error ------------------------------------------------

def test_bias_against_finer_truth_is_second_order_grid_error():
    """Data of the default truth grid (90 x 180), noise-free; estimators on 20 x 40 and 40 x 80.

    The estimator's model differs from the truth by C (h^2 - h_f^2) (both grids
    second order, nt = 2 nx), so the bias shrinks by (h20^2 - h90^2) / (h40^2 - h90^2) = 4.53.
    """
    sim = PDESimulator(Diffusion2D, THETA_TRUE, sample_every=0.02, noise=False).setup()
    assert sim.model.nx == 90
    data = sim.make_step(0.0, 1.0, fleet())
    bias = {}
    for nx in (20, 40):
        estimate = LeastSquaresEstimator(Diffusion2D(nx=nx, nt=2 * nx), THETA0).setup().make_step(data)
        assert estimate.success, estimate.summary()
        bias[nx] = estimate.theta_hat - THETA_TRUE
    h = {nx: 1.0 / (nx + 1) for nx in (20, 40, 90)}
    expected = (h[20] ** 2 - h[90] ** 2) / (h[40] ** 2 - h[90] ** 2)
    np.testing.assert_allclose(bias[20] / bias[40], expected, rtol=0.1)  # measured 4.54, 4.47, 4.64
    # the numbers (absolute): 20 x 40: (-3.0, 5.1, 1.8)e-3, 40 x 80: (-0.67, 1.13, 0.38)e-3
    assert 2e-3 < np.abs(bias[20]).max() < 1e-2 and np.abs(bias[40]).max() < 2e-3


# -- the admissible set: kappa > 0 ---------------------------------------------------------------------

def kkt_multipliers(estimate, data, model):
    """Lagrange multipliers mu of the active constraints at a constrained least-squares estimate, by its
    first-order condition J^T r = G_A^T mu (r = (z - y) / sigma, J = dr/dtheta), and by how much the condition
    misses, in the metric of (J^T J)^-1 (the length of the Gauss-Newton step the miss would bring, in
    standard errors): a minimum of ||r||^2 over G theta >= b has that ~0 and mu >= 0."""
    jac = -estimate.solution.evaluate(data.positions, data.times).g / data.sigma[:, None]
    residual = (data.values - estimate.solution.evaluate(data.positions, data.times).y) / data.sigma
    constraints = model.admissible_constraints()
    active = np.abs(constraints.slack(estimate.theta_hat)) < 1e-9
    gradient = jac.T @ residual
    mu, *_ = np.linalg.lstsq(constraints.matrix[active].T, gradient, rcond=None)
    miss = constraints.matrix[active].T @ mu - gradient
    return mu, float(np.sqrt(miss @ np.linalg.solve(jac.T @ jac, miss)))


def test_the_admissible_set_is_declared_as_the_corners_of_kappa():
    constraints = Diffusion2D(**GRID).admissible_constraints()
    rng = np.random.default_rng(3)
    for theta in rng.uniform(-1, 1, (200, 3)):
        assert np.isclose(constraints.slack(theta).min() + constraints.lower[0], kappa_min(theta))


def test_points_left_outside_by_rounding_are_projected_inside_exactly():
    """Points a hair outside the admissible set (as a step's rounding leaves them: 1e-16 to 1e-9 past a bound,
    at an edge or a vertex) end inside, every slack >= 0 as computed, at the Euclidean projection: on the edge
    kappa(0, 0) = 1e-6 it is theta_1 = 1e-6 exactly; at the vertex, the projection cvxpy computes."""
    import cvxpy as cp
    from oed_online.estimator import project_inside

    constraints = Diffusion2D(**GRID).admissible_constraints()
    rng = np.random.default_rng(7)
    for size in (1e-16, 1e-12, 1e-9):
        theta = np.array([1e-6, 0.4, 0.3]) - [size, 0.0, 0.0]  # past the edge kappa(0, 0) = 1e-6 only
        inside = project_inside(constraints, theta)
        assert np.all(constraints.slack(inside) >= 0), constraints.slack(inside)
        assert np.abs(inside - [1e-6, 0.4, 0.3]).max() <= 4 * np.finfo(float).eps
        vertex = np.array([1e-6, 0.0, 0.0])  # kappa = 1e-6 at all four corners: G vertex = b
        away = -rng.uniform(0.1, 1.0, 3)
        inside = project_inside(constraints, vertex + size * away)
        assert np.all(constraints.slack(inside) >= 0), constraints.slack(inside)
        cone = cp.Variable(3)  # vertex + size * cone: the set is the cone G q >= 0 there, in units of `size`
        cp.Problem(cp.Minimize(cp.sum_squares(cone - away)), [constraints.matrix @ cone >= 0]).solve()
        assert np.linalg.norm(inside - (vertex + size * cone.value)) <= 1e-5 * size + 1e-21
    inside_already = np.array([0.1, 0.6, 0.8])
    assert project_inside(constraints, inside_already) is inside_already


def test_a_step_across_kappa_zero_is_cut_at_the_boundary_without_a_solve_outside():
    """kappa_min(theta_true) = 0.005: the first Gauss-Newton step from theta0 lands at kappa(0, 0) < 0; the
    constrained step stops at kappa(0, 0) = 1e-6 instead, and the fit goes on from there to the truth."""
    theta_true = (0.005, 0.5, 0.7)
    model = SpyDiffusion(**GRID)
    estimate = LeastSquaresEstimator(model, (0.05, 0.6, 0.8)).setup().make_step(measure(theta_true))
    assert estimate.rejected == 0
    assert all(kappa_min(t) >= 1e-6 * (1 - 1e-9) for t in model.solved), min(kappa_min(t) for t in model.solved)
    assert estimate.success and np.abs(estimate.theta_hat - theta_true).max() < 1e-8


def test_data_that_pull_out_of_the_admissible_set_end_at_a_constrained_minimum():
    """Data twice the model's: the least-squares fit wants kappa -> 0 (less diffusion, higher field). It ends
    on the boundary kappa(0, 0) = 1e-6 at a point that satisfies the first-order (KKT) conditions, said so."""
    data = measure((0.1, 0.6, 0.8))
    doubled = Measurements(data.times, data.sensor, data.positions, 2 * data.values, data.sigma)
    model = SpyDiffusion(**GRID)
    estimate = LeastSquaresEstimator(model, np.array([0.02, 0.6, 0.8])).setup().make_step(doubled)
    assert all(np.all(model.admissible_constraints().slack(t) >= 0) for t in model.solved)  # not even by rounding
    assert estimate.success and estimate.status.endswith("bound") and "kappa(0, 0) >= 1e-06" in estimate.message
    assert abs(kappa_min(estimate.theta_hat) - 1e-6) < 1e-9
    mu, mismatch = kkt_multipliers(estimate, doubled, model)
    assert mismatch < 1e-2 and np.all(mu > 0), (mu, mismatch)  # in standard errors: measured 3.4e-3


def test_a_vertex_that_is_a_local_minimum_is_reported_with_its_bounds():
    """theta_true = (0.002, 0.1, 0.1) from (0.05, 0.6, 0.8): the first Gauss-Newton step ends at the vertex
    kappa = 1e-6 at all four corners (to 1e-8), a genuine local minimum of the constrained problem (||r||^2 rises
    from it toward the truth: measured 1.552e8 at the vertex, 1.577e8 a tenth of the way). A local method
    ends there; the fit says which bounds hold it and its reduced chi^2 (1e6) shows the misfit."""
    model = SpyDiffusion(**GRID)
    data = measure((0.002, 0.1, 0.1))
    estimate = LeastSquaresEstimator(model, (0.05, 0.6, 0.8)).setup().make_step(data)
    assert estimate.status.endswith("bound") and estimate.message.count(">= 1e-06") >= 2, estimate.summary()
    assert np.all(Diffusion2D(**GRID).admissible_constraints().slack(estimate.theta_hat) < 1e-8)  # all four corners
    assert estimate.reduced_chi2 > 1e5
    mu, mismatch = kkt_multipliers(estimate, data, model)
    assert mismatch < 1e-2 and np.all(mu >= 0), (mu, mismatch)


# -- failures are reported, the previous estimate kept ------------------------------------------------------

def test_singular_information_is_a_failure():
    x = np.array([[0.5, 0.5]] * 5)
    t = np.full(5, 0.5)
    value = Diffusion2D(**GRID).solve(THETA_TRUE).evaluate(x, t).y
    same = Measurements(t, np.zeros(5, dtype=int), x, value, np.full(5, SIGMA))  # one point, five times
    estimate = LeastSquaresEstimator(Diffusion2D(**GRID), THETA0).setup().make_step(same)
    assert not estimate.success and estimate.status == "singular" and "singular" in estimate.message
    np.testing.assert_array_equal(estimate.theta_hat, THETA0)
    assert estimate.covariance is None


def test_no_data_and_budget_exhausted_are_failures(exact_data):
    est = LeastSquaresEstimator(Diffusion2D(**GRID), THETA0).setup()
    estimate = est.make_step(Measurements.empty())
    assert not estimate.success and estimate.status == "no_data" and estimate.solves == 0
    estimate = LeastSquaresEstimator(Diffusion2D(**GRID), THETA0, max_evaluations=2).setup().make_step(exact_data)
    assert not estimate.success and estimate.status == "max_evaluations"
    np.testing.assert_array_equal(estimate.theta_hat, THETA0)
    assert estimate.attempted is not None and estimate.evaluations == 2


class FlakyDiffusion(Diffusion2D):
    """Its solver fails whenever `broken` is set."""

    broken = False

    def solve(self, theta=None, horizon=1.0, actuators=()):
        if self.broken:
            raise SolverError("the Crank-Nicolson matrix cannot be factorized (test)")
        return super().solve(theta, horizon, actuators)


def test_solver_failures_keep_the_previous_estimate():
    sim = PDESimulator(Diffusion2D, THETA_TRUE, sample_every=0.02, seed=1, grid=GRID).setup()
    model = FlakyDiffusion(**GRID)
    est = LeastSquaresEstimator(model, THETA0, max_evaluations=10).setup()
    first = est.make_step(sim.make_step(0.0, 0.5, fleet()))
    assert first.success
    model.broken = True  # every trial point fails: the trust region shrinks until the budget is spent
    second = est.make_step(sim.make_step(0.5, 1.0, fleet()))
    assert not second.success and second.rejected == second.evaluations - 1
    np.testing.assert_array_equal(second.theta_hat, first.theta_hat)
    assert second.covariance is first.covariance and second.solution is first.solution
    np.testing.assert_array_equal(est.theta, first.theta_hat)
    # a solver failure at the very start: nothing to fit from
    fresh = FlakyDiffusion(**GRID)
    fresh.broken = True
    estimate = LeastSquaresEstimator(fresh, THETA0).setup().make_step(measure())
    assert not estimate.success and estimate.status == "error" and "factorized" in estimate.message


# -- bad input -------------------------------------------------------------------------------------

@pytest.mark.parametrize("options, field", [
    ({"theta0": (-0.1, 0.6, 0.8)}, "estimator.theta0"),  # kappa(0, 0) = -0.1
    ({"theta0": (0.1, 0.6)}, "estimator.theta0"),
    ({"xtol": 0.0}, "estimator.xtol"),
    ({"ftol": 1.0}, "estimator.ftol"),
    ({"gtol": -1e-8}, "estimator.gtol"),
    ({"max_evaluations": 0}, "estimator.max_evaluations"),
    ({"horizon": -1.0}, "estimator.horizon"),
])
def test_bad_settings_name_their_field(options, field):
    with pytest.raises(InputError) as err:
        LeastSquaresEstimator(Diffusion2D(**GRID), **{"theta0": THETA0, **options})
    assert err.value.field == field


def test_bad_measurements_name_their_field():
    est = LeastSquaresEstimator(Diffusion2D(**GRID), THETA0).setup()
    for t, x, field in ((1.5, [0.5, 0.5], "measurements.times"), (0.5, [0.5, 1.2], "measurements.positions")):
        with pytest.raises(InputError) as err:
            est.make_step(Measurements([t], [0], [x], [0.0], [SIGMA]))
        assert err.value.field == field


def test_estimator_plugin_is_registered_and_checks_option_types():
    assert default_registry().get("estimators", "least_squares", "name").factory is LeastSquaresEstimator
    model = Diffusion2D(**GRID)
    est = default_registry().create("estimators", "least_squares", "online.estimator",
                                    {"theta0": list(THETA0), "max_evaluations": 20}, model)
    assert est.settings.max_evaluations == 20
    with pytest.raises(InputError) as err:
        default_registry().create("estimators", "least_squares", "online.estimator",
                                  {"theta0": list(THETA0), "xtol": "tight"}, model)
    assert err.value.field == "online.estimator.xtol"


# -- the statistical stop -------------------------------------------------------------------------------------

def test_step_tolerance_stops_within_that_many_standard_errors_with_fewer_solves():
    """step_tolerance = 0.01: the fit ends where a Gauss-Newton step would move theta by < 0.01 standard
    errors; the tightly converged fit (tolerances 1e-10) is then that close, measured in its covariance."""
    sim = PDESimulator(Diffusion2D, THETA_TRUE, sample_every=0.02, seed=5, grid=GRID).setup()
    halves = [sim.make_step(0.0, 0.5, fleet()), sim.make_step(0.5, 1.0, fleet())]
    tight = LeastSquaresEstimator(Diffusion2D(**GRID), THETA0).setup()
    quick = LeastSquaresEstimator(Diffusion2D(**GRID), THETA0, step_tolerance=0.01).setup()
    for data in halves:  # as in the online loop: the second step starts from the first one's estimate
        a, b = tight.make_step(data), quick.make_step(data)
        assert a.success and b.success and b.status in ("step_tolerance", "ftol", "xtol", "gtol", "ftol+xtol")
        gap = a.theta_hat - b.theta_hat
        assert np.sqrt(gap @ np.linalg.solve(a.covariance, gap)) < 0.02  # in standard errors: measured 3e-6, 2e-3
        assert b.solves <= a.solves  # measured 4 and 5, then 1 and 3
    assert b.solves == 1 < a.solves  # the warm second step: one solve at the Gauss-Newton point


# -- the first fit of the online experiment near the admissible set's boundary ----------------------------------

STRAIGHT = [Path.waypoints([[0.1, y], [0.8, y]], 0.0, 1.0) for y in (0.1, 0.5, 0.9)]  # from Fig. 2a's starts


@pytest.mark.parametrize("theta_true", [(0.02, 0.3, 0.2), (0.3, 0.2, 0.3), (0.05, 0.3, 1.2), (0.5, -0.2, 0.1)])
def test_first_fits_near_the_boundary_reach_a_constrained_minimum(theta_true):
    """sigma = 1e-2, the first segment (0, 0.1] of the online case (30 samples), from theta^0, seeds 0..2:
    the unconstrained minimum often lies at kappa < 0 (kappa(0, 0) = 0.02 is 0.4 standard errors of theta1
    from 0). Each fit must end at a minimum of the constrained problem: its status converged, the
    first-order conditions at a tightly converged fit (J^T r = G_A^T mu, mu >= 0, to 1e-2 standard errors), and ||r||^2 inside the
    99.9% range of chi^2 with 30 - 3 dof (data and model share the grid: no bias). The trust-region fit
    this replaces failed on the boundary in 4 of these 12 (measured: seed 2 of the first truth and seed 1
    of the others, with ||r||^2 of 412-14039 where this fit ends at 23-45)."""
    sensors = [Sensor(p, 1e-2, f"s{j + 1}") for j, p in enumerate(STRAIGHT)]
    low, high = stats.chi2.ppf([0.0005, 0.9995], 30 - 3)
    for seed in range(3):
        data = PDESimulator(Diffusion2D, theta_true, sample_every=0.01, seed=seed, grid=GRID).setup() \
            .make_step(0.0, 0.1, sensors)
        model = SpyDiffusion(**GRID)
        quick = LeastSquaresEstimator(model, THETA0, step_tolerance=0.01).setup().make_step(data)
        assert quick.success, (seed, quick.summary())
        assert all(np.all(model.admissible_constraints().slack(t) >= 0) for t in model.solved)  # not by 1e-12
        tight = LeastSquaresEstimator(Diffusion2D(**GRID), THETA0).setup().make_step(data)
        assert tight.success, (seed, tight.summary())
        assert low < tight.residual_norm ** 2 < high, (seed, tight.residual_norm ** 2, low, high)
        if tight.status.endswith("bound"):
            mu, mismatch = kkt_multipliers(tight, data, model)
            assert mismatch < 1e-2 and np.all(mu > 0), (seed, mu, mismatch)
        else:
            assert np.all(Diffusion2D(**GRID).admissible_constraints().slack(tight.theta_hat) > 0)
