"""The online cases' truth and model: is the final fit at sigma = 1e-4 statistically consistent?

Truth: the chi^2 law. If the model fits the truth to well below the noise, ||r||^2 of the least-squares fit
to n = 300 samples follows chi^2 with n - 3 = 297 degrees of freedom (3 parameters fitted; linear to first
order in the noise at sigma = 1e-4). A model error that does not vanish shifts it to a noncentral chi^2 of
noncentrality lambda = min ||r||^2 of the noise-free data. The test fits three seeds of Fig. 9's setting
(sigma = 1e-4, a sample every 0.01 from three sensors on fixed paths from section 6.3's starts) with the
case files' own model and truth, and demands ||r||^2 inside chi^2(297)'s central 99.9% interval [223.3,
383.8] in each; its power: the former setting (the model on 200 plain Crank-Nicolson steps, against this
truth) has lambda ~ 330 (reduced chi^2 ~ 2.1), outside the interval with probability > 0.999 per seed,
computed below from the noncentral law, as is the false alarm rate of the setting tested (< 0.002 per seed).
"""

from __future__ import annotations

import tomllib
from pathlib import Path as FilePath

import numpy as np
import pytest
from scipy import stats

from oed.core.fleet import Path, Sensor
from oed_diffusion.model import Diffusion2D
from oed_online import LeastSquaresEstimator, Measurements, PDESimulator

CASES = FilePath(__file__).resolve().parents[1] / "cases"
THETA_TRUE = (0.15, 0.5, 0.7)
THETA0 = (0.1, 0.6, 0.8)
SIGMA = 1e-4
DOF = 300 - 3
LOW, HIGH = stats.chi2.ppf([0.0005, 0.9995], DOF)


def case_grids(name: str) -> tuple[dict, dict]:
    """The model's [grid] and the truth's (the model's options with [online.simulator] grid over them)."""
    case = tomllib.loads((CASES / name).read_text())
    model = dict(case["grid"])
    return model, {**model, **case["online"]["simulator"]["grid"]}


def outside(noncentrality: float) -> float:
    """P(||r||^2 outside [LOW, HIGH]) when it follows the noncentral chi^2(DOF, noncentrality)."""
    if noncentrality == 0:
        return 1 - 0.999
    return float(stats.ncx2.sf(HIGH, DOF, noncentrality) + stats.ncx2.cdf(LOW, DOF, noncentrality))


@pytest.mark.slow
def test_the_final_fit_at_sigma_1e4_is_chi2_consistent():
    model_grid, truth_grid = case_grids("fig9.toml")
    assert truth_grid["nt"] != model_grid["nt"] and truth_grid["nx"] != model_grid["nx"]  # a truth of its own
    sensors = [Sensor(Path.waypoints([[0.1, y], [0.7, y + 0.05]], 0.0, 1.0), SIGMA, f"s{j + 1}")
               for j, y in enumerate((0.1, 0.5, 0.85))]
    exact_truth = PDESimulator(Diffusion2D, THETA_TRUE, sample_every=0.01, grid=truth_grid, noise=False).setup()
    exact = exact_truth.make_step(0.0, 1.0, sensors)
    assert len(exact) == 300

    # noncentralities: the noise-free misfit of the case's model, and of the former one
    model = Diffusion2D(**model_grid)
    former = Diffusion2D(**{**model_grid, "nt": 200, "startup_steps": 0, "store_every": 1})
    lam = {}
    for name, m in (("model", model), ("former", former)):
        fit = LeastSquaresEstimator(m, THETA0).setup().make_step(exact)
        assert fit.success, fit.summary()
        lam[name] = fit.residual_norm ** 2
    assert outside(lam["former"]) > 0.999, lam  # the test's power per seed (measured lambda 331: 1 to 1e-10)
    assert outside(lam["model"]) < 0.002, lam  # its false alarm rate per seed (measured lambda 0.87: 0.00102)

    for seed in range(3):
        truth = PDESimulator(Diffusion2D, THETA_TRUE, sample_every=0.01, seed=seed, grid=truth_grid)
        truth.solution = exact_truth.solution  # the same truth, solved once; the noise is (seed, sensor, clock)'s
        data = truth.make_step(0.0, 1.0, sensors)
        fit = LeastSquaresEstimator(model, THETA0, step_tolerance=0.01).setup().make_step(data)
        assert fit.success, fit.summary()
        assert LOW < fit.residual_norm ** 2 < HIGH, (seed, fit.residual_norm ** 2, fit.reduced_chi2)


# -- the two options of the diffusion model the cases use -----------------------------------------------------

POINTS = np.array([[0.1, 0.1], [0.1, 0.5], [0.05, 0.5], [0.3, 0.5]])


def time_error(reference, solution, t: float) -> float:
    at = np.full(len(POINTS), t)
    return float(np.abs(solution.evaluate(POINTS, at).y - reference.evaluate(POINTS, at).y).max())


def test_a_rannacher_start_damps_crank_nicolsons_start_error_and_keeps_second_order():
    """Against 3200 steps on the same 15 x 15 grid (the time error alone): at t = 0.05 plain Crank-Nicolson
    errs by 5.2e-4 (100 steps) and 1.3e-4 (200), started with one Rannacher step by 1.0e-4 and 2.6e-5 (both
    second order, 5 times smaller); at t = 0.5 the two agree (2.0e-5, 4.9e-6)."""
    reference = Diffusion2D(nx=15, nt=3200, store_every=16).solve(THETA_TRUE)
    errors = {(nt, s): [time_error(reference, Diffusion2D(nx=15, nt=nt, startup_steps=s).solve(THETA_TRUE), t)
                        for t in (0.05, 0.5)] for nt in (100, 200) for s in (0, 1)}
    for s in (0, 1):
        assert 3.5 < errors[100, s][0] / errors[200, s][0] < 4.5  # second order at t = 0.05
        assert 3.5 < errors[100, s][1] / errors[200, s][1] < 4.5  # and at t = 0.5
    assert errors[200, 0][0] > 3 * errors[200, 1][0]
    assert abs(errors[200, 0][1] - errors[200, 1][1]) < 0.1 * errors[200, 0][1]


def test_the_rannacher_start_keeps_the_sensitivities_the_exact_derivative():
    model = Diffusion2D(nx=12, nt=30, startup_steps=3)
    theta = np.array(THETA_TRUE)
    x, t = np.array([[0.3, 0.4], [0.1, 0.1], [0.7, 0.6]]), np.array([0.05, 0.1, 0.6])
    g = model.solve(theta).evaluate(x, t).g
    h = 1e-6
    fd = np.column_stack([(model.solve(theta + h * e).evaluate(x, t).y - model.solve(theta - h * e).evaluate(x, t).y)
                          / (2 * h) for e in np.eye(3)])
    assert np.abs(fd - g).max() < 1e-7 * np.abs(g).max()  # measured 6.7e-10 relative


def test_keeping_every_kth_step_changes_no_kept_value():
    full = Diffusion2D(nx=21, nt=120, richardson=True, startup_steps=1).solve(THETA_TRUE)
    kept = Diffusion2D(nx=21, nt=120, richardson=True, startup_steps=1, store_every=6).solve(THETA_TRUE)
    assert kept.times.size == 21
    x = np.array([[0.3, 0.4], [0.1, 0.1]] * 3)
    t = np.array([0.05, 0.05, 0.1, 0.1, 0.55, 0.55])  # kept steps
    a, b = full.evaluate(x, t), kept.evaluate(x, t)
    np.testing.assert_array_equal(a.y, b.y)
    np.testing.assert_array_equal(a.g, b.g)


@pytest.mark.parametrize("options, field", [
    ({"startup_steps": -1}, "model.startup_steps"), ({"startup_steps": 41}, "model.startup_steps"),
    ({"startup_steps": 1.5}, "model.startup_steps"), ({"store_every": 7}, "model.store_every"),
    ({"store_every": 0}, "model.store_every"), ({"nx": 21, "richardson": True, "store_every": 5}, "model.store_every"),
])
def test_bad_options_name_their_field(options, field):
    from oed.errors import InputError

    with pytest.raises(InputError) as err:
        Diffusion2D(**{"nx": 12, "nt": 40, **options})
    assert err.value.field == field


def test_actuator_gradients_refuse_what_their_adjoint_does_not_cover():
    from oed_diffusion.model import GaussianSource

    source = GaussianSource(Path.waypoints([[0.2, 0.8], [0.8, 0.2]], 0.0, 1.0), "a1")
    for options in ({"startup_steps": 1}, {"store_every": 2}):
        solution = Diffusion2D(nx=10, nt=20, forcing="none", **options).solve(THETA_TRUE, 1.0, [source])
        with pytest.raises(NotImplementedError, match=next(iter(options))):
            solution.pullback(np.array([[0.5, 0.5]]), np.array([0.5]), np.ones((1, 3)))
