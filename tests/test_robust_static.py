"""Robust stationary designs: static_convex with [design.robust] (plugins/oed_convex/robust.py).

Truths used, independent of the plugin's code paths:
- one sample at theta^0 is the nominal problem: the same relaxed bound and the same design's Psi;
- the relaxed robust optimum is no worse than any other weights on the same grid, in particular the nominal
  relaxation's weights scored by the aggregate over the samples with our own M_{k,j} (fisher_information of one
  static sensor at each candidate and sample);
- the equivalence theorem for the sample mean of -log det M_k(u) (Kiefer & Wolfowitz, extended to a sum of
  concave terms): max_j sum_k w_k P trace(M_k(u)^-1 M_{k,j}) <= m, with equality on the support, from the
  reported weights and our own M_{k,j};
- the definitions of the aggregates: worst >= expected for every design, so also at the optima;
- the robust design scored in-sample (`oed.design.robust.score`, high fidelity) at or below the nominal design;
  through `oed run` (which keeps the nominal design where it scores better) the robust plan is the one kept.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import oed
from oed.core.fim import fisher_information
from oed.cli import main
from oed.core.fleet import Path, Sensor
from oed.core.problem import Trajectories
from oed.design import robust
from oed.errors import InputError
from oed_convex.static import StaticConvexPlanner

THETA0 = [0.1, 0.6, 0.8]
GRID = 11
CASE = """
title = "robust static test"
[model]
name = "diffusion2d"
theta = [0.1, 0.6, 0.8]
forcing = "wave"
[grid]
nx = 13
nt = 20
[horizon]
tf = 1.0
[[sensors]]
name = "s1"
static = [0.1, 0.1]
[[sensors]]
name = "s2"
static = [0.1, 0.5]
[[sensors]]
name = "s3"
static = [0.1, 0.9]
[design]
criterion = "{criterion}"
initial_positions = "free"
[design.planner]
name = "static_convex"
candidates = 11
[design.robust]
{robust}
"""
BOX = 'distribution = "uniform"\nlow = [0.05, 0.2, 0.4]\nhigh = [0.15, 1.0, 1.2]\nsamples = 4'


def problem(robust_table: str, criterion: str = "D"):
    return oed.design_problem(oed.parse_case(CASE.format(robust=robust_table, criterion=criterion)))


def plan(p, **options):
    planner = StaticConvexPlanner(candidates=GRID, **options)
    planner.setup(p)
    return planner.make_step(p.theta, p.window, None, p.prior_fim)


def grid_points():
    axis = np.linspace(0.0, 1.0, GRID)
    return np.array([[a, b] for a in axis for b in axis])  # first axis slowest, as the plugin's grid


def weights_on_grid(report, grid):
    w = np.zeros(len(grid))
    for entry in report["support"]:
        k = int(np.flatnonzero(np.all(np.abs(grid - entry["point"]) < 1e-9, axis=1))[0])
        w[k] = entry["weight"]
    return w


def neg_logdet(m):
    sign, logdet = np.linalg.slogdet(m)
    return -logdet if sign > 0 else np.inf


@pytest.fixture(scope="module")
def box():
    return problem(BOX)


@pytest.fixture(scope="module")
def sample_fims(box):
    """Our own M_{k,j}: eq. 8 of one static sensor (sigma 1) at each candidate j, at each sample k."""
    grid = grid_points()
    out = []
    for sub in box.sample_problems():
        solution = sub.solve(None)
        out.append([fisher_information(solution, [Sensor(Path.static(p), 1.0)]) for p in grid])
    return np.array(out)


@pytest.fixture(scope="module")
def nominal_plan(box):
    return plan(box.nominal())


@pytest.fixture(scope="module")
def robust_plans(box):
    out = {}
    for kind in ("expected", "worst"):
        p = problem(BOX + f'\naggregate = "{kind}"')
        out[kind] = (p, plan(p))
    return out


def test_one_sample_at_theta0_is_the_nominal_design():
    p = problem(f'distribution = "samples"\npoints = [{THETA0}]')
    single = plan(p)
    nominal = plan(p.nominal())
    r, n = single.info["relaxation"], nominal.info["relaxation"]
    assert r["psi_relaxed"] == pytest.approx(n["psi_relaxed"], abs=1e-6)
    assert r["psi_design"] == pytest.approx(n["psi_design"], abs=1e-6)
    assert r["psi_design"] == pytest.approx(nominal.criteria_hifi["D"], abs=1e-6)
    np.testing.assert_allclose(single.positions, nominal.positions, atol=1e-6)


def test_expected_relaxation_is_optimal_by_the_equivalence_theorem(robust_plans, sample_fims):
    """max_j sum_k w_k P tr(M_k(u)^-1 M_{k,j}) <= m, equality on the support, with our own M_{k,j}."""
    p, expected = robust_plans["expected"]
    report = expected.info["relaxation"]
    w = weights_on_grid(report, grid_points())  # sensor counts: P u with P = 3 (sigma 1)
    weights = p.robust.draw().weights
    d = np.zeros(len(w))
    for wk, fims in zip(weights, sample_fims):
        inverse = np.linalg.inv(np.einsum("j,jab->ab", w, fims))
        d += wk * np.einsum("ab,jba->j", inverse, fims) * w.sum()
    m = sample_fims.shape[-1]
    assert d.max() <= m * (1 + 1e-3)
    support = w > 1e-3 * w.sum()
    np.testing.assert_allclose(d[support], m, rtol=1e-3)
    # the relaxed value the plugin reports is the sample mean of -log det at those weights
    mean = sum(wk * neg_logdet(np.einsum("j,jab->ab", w, fims)) for wk, fims in zip(weights, sample_fims))
    assert report["psi_relaxed"] == pytest.approx(mean, abs=1e-4)


@pytest.mark.parametrize("kind", ["expected", "worst"])
def test_relaxed_robust_optimum_no_worse_than_the_nominal_weights(kind, robust_plans, nominal_plan, sample_fims):
    p, robust_plan = robust_plans[kind]
    w = weights_on_grid(nominal_plan.info["relaxation"], grid_points())
    psi = np.array([neg_logdet(np.einsum("j,jab->ab", w, fims)) for fims in sample_fims])
    weights = p.robust.draw().weights
    nominal_value = float(weights @ psi) if kind == "expected" else float(psi.max())
    assert robust_plan.info["relaxation"]["psi_relaxed"] <= nominal_value + 1e-6


def test_worst_above_expected_and_robust_designs_in_sample_no_worse(robust_plans, nominal_plan):
    values = {}
    for kind, (p, robust_plan) in robust_plans.items():
        mine = robust.score(p, robust_plan.trajectories)
        nominal = robust.score(p, nominal_plan.trajectories)
        assert mine.value <= nominal.value + 1e-9, kind  # in-sample, at high fidelity
        assert mine.value == pytest.approx(robust_plan.info["relaxation"]["psi_design"], abs=1e-9)
        values[kind] = mine
    worst, expected = values["worst"], values["expected"]
    assert worst.value >= expected.value  # the optimum of the max is above the optimum of the mean
    assert worst.value == pytest.approx(worst.per_sample.max(), abs=1e-12)
    assert worst.per_sample.max() >= worst.per_sample.mean()
    assert (robust_plans["worst"][1].info["relaxation"]["psi_relaxed"]
            >= robust_plans["expected"][1].info["relaxation"]["psi_relaxed"] - 1e-6)


def test_cvar_between_expected_and_worst():
    p = problem(BOX + '\naggregate = "cvar"\nalpha = 0.5')
    relaxed = plan(p, refine=False).info["relaxation"]["psi_relaxed"]
    expected = plan(problem(BOX), refine=False).info["relaxation"]["psi_relaxed"]
    worst = plan(problem(BOX + '\naggregate = "worst"'), refine=False).info["relaxation"]["psi_relaxed"]
    assert expected - 1e-6 <= relaxed <= worst + 1e-6


def test_refused_in_one_line():
    with pytest.raises(InputError, match=r"design\.robust\.lose: static_convex"):
        StaticConvexPlanner().setup(problem(BOX + "\nlose = 1"))
    with pytest.raises(InputError, match=r"design\.robust\.relative: static_convex plans relative scores for "
                                         r"criterion D only"):
        StaticConvexPlanner().setup(problem(BOX + "\nrelative = true", criterion="A"))
    p = problem(BOX + "\nrelative = true")
    planner = StaticConvexPlanner(candidates=GRID)
    planner.setup(p)
    with pytest.raises(InputError, match=r"design\.robust\.relative: static_convex needs Psi\*"):
        planner.make_step(p.theta, p.window, None, None)


def test_oed_run_plans_a_robust_static_design(tmp_path, capsys):
    """A case file with [design.robust] and planner static_convex through `oed run`: the design's aggregate
    (re-scored here at high fidelity from design.json) below the nominal design's on the same samples."""
    path = tmp_path / "robust_static.toml"
    path.write_text(CASE.format(robust=BOX + '\naggregate = "worst"', criterion="D"))
    assert main(["run", str(path), "-o", str(tmp_path / "out"), "--json", "-q"]) == 0
    r = json.loads(capsys.readouterr().out)["robust"]
    assert r["aggregate"] == "worst" and len(r["per_sample"]) == 4
    # the robust plan won, not the kept nominal design: worst Psi_D 7.543 against 7.664 (measured gain 0.121)
    assert not r["kept_nominal"] and r["value"] <= r["nominal_value"] - 0.1
    saved = json.loads((tmp_path / "out" / "design.json").read_text())["trajectories"]
    positions = np.array([saved["sensors"][name] for name in ("s1", "s2", "s3")])
    scored = robust.score(problem(BOX + '\naggregate = "worst"'), Trajectories(np.array(saved["times"]), positions))
    assert scored.value == pytest.approx(r["value"], abs=1e-9)
    assert scored.value == pytest.approx(max(r["per_sample"]), abs=1e-9)


def test_relative_worst_loss_uses_the_drivers_references(tmp_path, capsys):
    """relative = true through `oed run`: the losses are Psi(design, theta_k) - Psi*(theta_k) with the driver's
    references, each sample's Psi re-computed here at high fidelity; the worst loss below the nominal's."""
    path = tmp_path / "relative.toml"
    table = BOX + '\naggregate = "worst"\nrelative = true\nreference_starts = 8'
    path.write_text(CASE.format(robust=table, criterion="D") + "\n[design.search]\nstarts = 8\nfollowed = 3\n")
    assert main(["run", str(path), "-o", str(tmp_path / "out"), "--json", "-q"]) == 0
    r = json.loads(capsys.readouterr().out)["robust"]
    saved = json.loads((tmp_path / "out" / "design.json").read_text())["trajectories"]
    positions = np.array([saved["sensors"][name] for name in ("s1", "s2", "s3")])
    psi = robust.sample_values(problem(table), Trajectories(np.array(saved["times"]), positions))[:, 0]
    np.testing.assert_allclose(r["per_sample"], psi - np.array(r["reference"]), atol=1e-9)
    assert r["value"] == pytest.approx(max(r["per_sample"]), abs=1e-12)
    # the robust plan won, not the kept nominal design: worst loss 1.981 against 2.111 (measured gain 0.130)
    assert not r["kept_nominal"] and r["value"] <= r["nominal_value"] - 0.1
