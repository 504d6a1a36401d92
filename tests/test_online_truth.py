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

from oed.fleet import Path, Sensor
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
    assert outside(lam["former"]) > 0.999, lam  # the test's power per seed (measured lambda 331, power 1 - 1e-9)
    assert outside(lam["model"]) < 0.002, lam  # its false alarm rate per seed (measured lambda 0.9)

    for seed in range(3):
        truth = PDESimulator(Diffusion2D, THETA_TRUE, sample_every=0.01, seed=seed, grid=truth_grid)
        truth.solution = exact_truth.solution  # the same truth, solved once; the noise is (seed, sensor, clock)'s
        data = truth.make_step(0.0, 1.0, sensors)
        fit = LeastSquaresEstimator(model, THETA0, step_tolerance=0.01).setup().make_step(data)
        assert fit.success, fit.summary()
        assert LOW < fit.residual_norm ** 2 < HIGH, (seed, fit.residual_norm ** 2, fit.reduced_chi2)
