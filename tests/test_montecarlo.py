"""The Monte Carlo table of online runs (oed/study/montecarlo.py) on synthetic runs of known statistics.

Truth: estimates drawn from N(theta_true + b, C) with each run's covariance C and the FIM inv(C): the
error is at the Cramer-Rao bound (RMSE / CRB sd = 1, efficiency 1), the 95% intervals cover 95% of the time
(for b = 0), and a bias of 2 standard deviations in theta1 leaves P(|Z + 2| <= 1.96) = 48.4% covered.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from oed.study.montecarlo import markdown, report, statistics_of

TRUTH = np.array([0.15, 0.5, 0.7])
C = np.array([[4.0, 1.0, 0.5], [1.0, 9.0, -2.0], [0.5, -2.0, 16.0]]) * 1e-8


def runs(n: int, bias=(0.0, 0.0, 0.0), seed: int = 0, strategy: str = "oracle") -> list[dict]:
    rng = np.random.default_rng(seed)
    draws = rng.multivariate_normal(TRUTH + np.asarray(bias), C, size=n)
    return [{"status": "done", "converged": True, "strategy": strategy, "sigma": [1e-3] * 3, "seed": k,
             "theta_true": TRUTH.tolist(), "theta_hat": d.tolist(), "covariance": C.tolist(),
             "fim_true": np.linalg.inv(C).tolist(), "log10_det_fim_true": -np.log10(np.linalg.det(C)),
             "timing": {"median_segment_seconds": 0.4}} for k, d in enumerate(draws)]


def test_unbiased_estimates_at_the_bound_cover_95_percent():
    n = 4000
    g = statistics_of(runs(n))
    assert g["used"] == n
    np.testing.assert_allclose(g["rmse_over_crb"], 1.0, atol=0.04)  # sampling error of an sd: 1/sqrt(2n) = 1.1%
    assert g["efficiency"] == pytest.approx(1.0, abs=0.04)
    np.testing.assert_allclose(g["crb_sd"], np.sqrt(np.diag(C)), rtol=1e-12)
    low, high = stats.binom.ppf([0.0005, 0.9995], n, 0.95) / n
    assert all(low <= c <= high for c in g["coverage"]) and low <= g["coverage_ellipsoid"] <= high
    assert np.all(np.abs(g["bias_in_standard_errors_of_the_mean"]) < 4)
    assert g["log10_det_fim_true"] == pytest.approx(-np.log10(np.linalg.det(C)))


def test_a_bias_shows_in_coverage_and_in_the_mean():
    n = 4000
    sd = np.sqrt(C[0, 0])
    g = statistics_of(runs(n, bias=(2 * sd, 0.0, 0.0), seed=1))
    expected = stats.norm.cdf(1.96 - 2) - stats.norm.cdf(-1.96 - 2)  # 0.484
    assert abs(g["coverage"][0] - expected) < 4 * np.sqrt(expected * (1 - expected) / n)
    assert g["bias"][0] == pytest.approx(2 * sd, rel=0.05)
    assert g["bias_in_standard_errors_of_the_mean"][0] > 50  # 2 sqrt(n) = 126
    assert g["rmse_over_crb"][0] == pytest.approx(np.sqrt(5), rel=0.03)  # sqrt(1 + 2^2)


def test_failed_and_unconverged_runs_are_counted_not_used():
    members = runs(30)
    members[0]["status"] = "interrupted"
    members[1]["converged"] = False
    g = statistics_of(members)
    assert (g["runs"], g["used"], g["failed"], g["not_converged"]) == (30, 28, 1, 1)


def test_report_groups_by_sigma_and_strategy(tmp_path):
    rows = []
    for strategy in ("oracle", "interlaced"):
        for k, summary in enumerate(runs(25, seed=3, strategy=strategy)):
            folder = tmp_path / f"{strategy}{k}"
            folder.mkdir()
            (folder / "summary.json").write_text(json.dumps(summary))
            rows.append({"task": folder.name, "results": str(folder)})

    class Study:
        name, title = "synthetic", "synthetic runs"

    files = report(Study, rows, tmp_path)
    assert [f.name for f in files] == ["online_mc.json", "online_mc.md", "online_mc.png"]
    table = json.loads((tmp_path / "online_mc.json").read_text())["groups"]
    assert [(g["strategy"], g["used"]) for g in table] == [("interlaced", 25), ("oracle", 25)]
    text = markdown(table)
    assert text.count("\n") == 4 and "| 0.001 | interlaced | 25 |" in text


def test_the_efficiency_of_20_runs_at_the_bound_is_what_the_wishart_law_says():
    """Draw many sets of n = 20 errors at the bound: their efficiencies scatter about the stated centre and
    fall inside the stated 95% range about 95% of the time."""
    from oed.study.montecarlo import efficiency_at_the_bound

    n, m, sets = 20, 3, 4000
    rng = np.random.default_rng(7)
    errors = rng.multivariate_normal(np.zeros(m), C, size=(sets, n))
    mse = np.einsum("ski,skj->sij", errors, errors) / n
    efficiency = np.exp((np.linalg.slogdet(C)[1] - np.linalg.slogdet(mse)[1]) / m)
    centre, low, high = efficiency_at_the_bound(n, m)
    # not 1 (1.112): the determinant of a sample covariance is biased low
    assert np.exp(np.mean(np.log(efficiency))) == pytest.approx(centre, rel=0.01)
    inside = np.mean((efficiency >= low) & (efficiency <= high))
    assert 0.93 < inside < 0.97, inside
