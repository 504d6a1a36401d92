"""Robust plans of the online loop (`oed.closedloop.robust_replan`): the first plan over [design.robust], re-plans
over the estimate's normal N(theta_hat, inv(M)).

Truths (none of them the code's own output read back):
- eq. 8 along a plan's paths, computed here from a PDE solve at each sample theta_k (the planning sigma): the
  plans' Psi per sample, and their mean;
- one sample at theta^0: the robust design is the nominal design (the same Psi at theta^0 to 1e-6);
- the robust design's stated property: its in-sample aggregate is never above the nominal design's, here
  against the nominal first plan of the same case without [design.robust], both scored by eq. 8;
- the moments of the normal: scrambled-Sobol samples of N(theta_hat, C), whitened by C's Cholesky factor,
  have mean 0 and covariance I to within 0.02 and 0.05 for 256 points (independent draws would scatter by
  1/16 = 0.0625 in the mean and sqrt(2/256) = 0.088 in the variances: Sobol must do better than chance);
- truncation: every kept sample is admissible (kappa > 0, the model's own check), and they are the first K
  admissible points of the same normal's longer sequence;
- a resumed robust run is the uninterrupted run (same estimates and plans to 1e-10).
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from oed.cases.case import load_case
from oed.cli import main
from oed.closedloop.experiment import build_experiment
from oed.closedloop.loop import Loop
from oed.closedloop.online_run import run_online
from oed.closedloop.robust_replan import estimate_samples
from oed.closedloop.stages import planning_sensors
from oed.core.fim import fisher_information
from oed.core.geometry import Window
from oed.core.robust import Distribution
from oed.errors import InputError
from oed.plugins import default_registry
from support import ONLINE_TINY

REGISTRY = default_registry()
THETA0 = np.array([0.1, 0.6, 0.8])
BOX = '[design.robust]\ndistribution = "uniform"\nlow = [0.08, 0.4, 0.6]\nhigh = [0.2, 0.7, 0.9]\nsamples = 4\n'
ONE_SAMPLE = '[design.robust]\ndistribution = "samples"\npoints = [[0.1, 0.6, 0.8]]\n'
REPLANS = "replan_robust = true\nreplan_samples = 2\n"


def case_text(robust: str = "", online: str = "", text: str = ONLINE_TINY, **replacements) -> str:
    text = text.replace("[online]\n", robust + "[online]\n" + online)
    for old, new in replacements.items():
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    return text


def case_file(tmp_path, text: str, name: str = "tiny"):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def first_plan(tmp_path, text: str, name: str):
    experiment = build_experiment(load_case(case_file(tmp_path, text, name), REGISTRY), REGISTRY)
    loop = Loop(experiment)
    loop.setup()
    return experiment, loop


def psi_at(problem, plan, theta) -> float:
    """Psi_D = -log det M of eq. 8 along the plan over [0, tf] at theta, from a PDE solve here."""
    solution = problem.at(theta).solve(theta)
    fim = fisher_information(solution, planning_sensors(problem, plan), Window(0.0, 1.0))
    sign, logdet = np.linalg.slogdet(fim)
    assert sign > 0
    return -logdet


@pytest.fixture(scope="module")
def nominal(tmp_path_factory):
    return first_plan(tmp_path_factory.mktemp("nominal"), case_text(), "nominal")


def test_one_sample_at_theta0_is_the_nominal_first_plan(nominal, tmp_path):
    experiment, loop = first_plan(tmp_path, case_text(ONE_SAMPLE), "one")
    plan, record = loop.schedule.plans[0], loop.first_record
    nominal_experiment, nominal_loop = nominal
    assert record.robust is not None and record.robust["aggregate"] == "expected"
    robust_psi = psi_at(experiment.problem, plan, THETA0)
    nominal_psi = psi_at(nominal_experiment.problem, nominal_loop.schedule.plans[0], THETA0)
    assert robust_psi == pytest.approx(nominal_psi, abs=1e-6)
    assert record.robust["value"] == pytest.approx(robust_psi, abs=1e-8)


def test_the_robust_first_plan_is_no_worse_over_its_samples_than_the_nominal_one(nominal, tmp_path):
    experiment, loop = first_plan(tmp_path, case_text(BOX), "box")
    record = loop.first_record.robust
    thetas = np.array(record["samples"]["thetas"])
    assert thetas.shape == (4, 3) and np.all(thetas >= [0.08, 0.4, 0.6]) and np.all(thetas <= [0.2, 0.7, 0.9])
    nominal_experiment, nominal_loop = nominal
    robust_psi = [psi_at(experiment.problem, loop.schedule.plans[0], theta) for theta in thetas]
    nominal_psi = [psi_at(nominal_experiment.problem, nominal_loop.schedule.plans[0], theta) for theta in thetas]
    assert np.mean(robust_psi) <= np.mean(nominal_psi) + 1e-9
    np.testing.assert_allclose(record["per_sample"], robust_psi, atol=1e-8)
    assert record["value"] == pytest.approx(np.mean(robust_psi), abs=1e-8)


def test_the_oracle_plans_its_first_plan_for_the_truth_not_over_the_distribution(tmp_path):
    text = case_text(BOX, **{'strategy = "interlaced"': 'strategy = "oracle"'})
    _, loop = first_plan(tmp_path, text, "oracle")
    assert loop.first_record.robust is None
    np.testing.assert_array_equal(loop.first_record.theta, [0.15, 0.5, 0.7])


# -- the re-plan's prior: samples of N(theta_hat, inv(M)) ------------------------------------------------------

def test_the_estimates_normal_has_the_mean_and_covariance_of_theta_hat_and_inverse_information():
    model = REGISTRY.create("models", "diffusion2d", "model", {"nx": 11, "nt": 20})
    theta_hat = np.array([0.15, 0.5, 0.7])
    sd = np.array([0.01, 0.05, 0.02])
    correlation = np.array([[1.0, 0.5, -0.3], [0.5, 1.0, 0.2], [-0.3, 0.2, 1.0]])
    cov = correlation * np.outer(sd, sd)
    information = np.linalg.inv(cov)
    samples, rejected, given = estimate_samples(model, theta_hat, information, 256, seed=3)
    assert rejected == 0 and len(samples) == 256
    np.testing.assert_allclose(given, cov, rtol=1e-10)
    np.testing.assert_allclose(samples.weights, 1 / 256)
    z = np.linalg.solve(np.linalg.cholesky(cov), (samples.thetas - theta_hat).T).T  # whitened: N(0, I)
    assert np.max(np.abs(z.mean(axis=0))) < 0.02
    assert np.max(np.abs(np.cov(z.T) - np.eye(3))) < 0.05


def test_inadmissible_samples_are_rejected_and_the_first_admissible_ones_kept():
    model = REGISTRY.create("models", "diffusion2d", "model", {"nx": 11, "nt": 20})
    theta_hat, cov = np.array([0.02, 0.0, 0.0]), np.diag([0.02, 0.01, 0.01]) ** 2
    samples, rejected, _ = estimate_samples(model, theta_hat, np.linalg.inv(cov), 16, seed=0)
    assert rejected > 0 and len(samples) == 16
    for theta in samples.thetas:  # kappa = theta1 + theta2 x1 + theta3 x2 > 0 on [0, 1]^2: its four corners
        assert min(theta[0], theta[0] + theta[1], theta[0] + theta[2], theta.sum()) > 0
        model.check_admissible(theta)
    longer = Distribution("normal", mean=theta_hat, cov=cov).draw(16 + rejected, 0).thetas
    admissible = [t for t in longer if min(t[0], t[0] + t[1], t[0] + t[2], t.sum()) > 0]
    np.testing.assert_array_equal(samples.thetas, np.array(admissible[:16]))


# -- bad keys, refused before any solve ------------------------------------------------------------------------

@pytest.mark.parametrize("robust, online, replacements, field", [
    ("", "replan_robust = 1\n", {}, "online.replan_robust"),
    ("", "replan_robust = true\nreplan_samples = 0\n", {}, "online.replan_samples"),
    ("", "replan_samples = 4\n", {}, "online.replan_samples"),
    ("", REPLANS, {'criterion = "D"\n': 'criterion = "D"\nmin_distance = 0.05\n'}, "online.replan_robust"),
    (BOX, "", {'criterion = "D"\n': 'criterion = "D"\nmin_distance = 0.05\n'}, "design.planner"),
    (BOX, "", {"hops = 0\n": "hops = 0\nenabled = false\n"}, "design.search.enabled"),
])
def test_bad_robust_settings_are_refused_in_one_line_naming_the_field(tmp_path, monkeypatch, robust, online,
                                                                      replacements, field):
    import oed.core.problem as problem_module

    def no_solve(*args, **kwargs):
        raise AssertionError("a PDE solve before the refusal")

    monkeypatch.setattr(problem_module.DesignProblem, "solve", no_solve)
    path = case_file(tmp_path, case_text(robust, online, **replacements))
    with pytest.raises(InputError) as caught:
        build_experiment(load_case(path, REGISTRY), REGISTRY)
    assert caught.value.field == field and "\n" not in str(caught.value)


# -- a whole robust run, interrupted and resumed -----------------------------------------------------------------

ROBUST_RUN = case_text(BOX.replace("samples = 4", "samples = 2"), REPLANS)


@pytest.fixture(scope="module")
def robust_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("robust")
    return run_online(case_file(tmp, ROBUST_RUN), tmp / "out", plot=False)


def test_each_robust_replan_is_recorded_and_no_worse_over_its_samples(robust_run):
    summary = robust_run.summary
    assert summary["first_plan"]["robust"]["value"] <= summary["first_plan"]["robust"]["nominal_value"] + 1e-12
    replans = [s["plan"] for s in summary["segments"] if s["plan"] is not None]
    assert len(replans) == 3
    for plan in replans:
        record = plan["robust"]
        assert record["aggregate"] == "expected" and len(record["samples"]["weights"]) == 2
        assert record["value"] <= record["nominal_value"] + 1e-12
        assert record["value"] == pytest.approx(np.mean(record["per_sample"]), abs=1e-12)


def test_a_resumed_robust_run_is_the_uninterrupted_run(robust_run, tmp_path):
    path, out = case_file(tmp_path, ROBUST_RUN), tmp_path / "out"
    seen = []
    stopped = run_online(path, out, plot=False, on_segment=seen.append, should_stop=lambda: len(seen) >= 2)
    assert stopped.interrupted and len(stopped.summary["segments"]) == 2
    resumed = run_online(resume=out, plot=False)
    a, b = robust_run.summary, resumed.summary
    assert b["status"] == "done" and len(b["segments"]) == len(a["segments"])
    assert json.dumps(b["first_plan"]["robust"]["per_sample"]) == json.dumps(a["first_plan"]["robust"]["per_sample"])
    for sa, sb in zip(a["segments"], b["segments"]):
        np.testing.assert_allclose(sb["theta_hat"], sa["theta_hat"], rtol=1e-10, atol=0)
        if sa["plan"] is not None:
            np.testing.assert_allclose(sb["plan"]["robust"]["samples"]["thetas"],
                                       sa["plan"]["robust"]["samples"]["thetas"], rtol=1e-10)
            assert sb["plan"]["robust"]["value"] == pytest.approx(sa["plan"]["robust"]["value"], rel=1e-10)
            assert sb["plan"]["criterion_hifi"] == pytest.approx(sa["plan"]["criterion_hifi"], rel=1e-10)
    for key in ("data_values", "path_positions", "estimate_theta"):
        np.testing.assert_allclose(resumed.arrays[key], robust_run.arrays[key], rtol=1e-10, atol=1e-14)


def test_the_monte_carlo_table_groups_robust_runs_apart_from_nominal_ones():
    from oed.study.montecarlo import group_key

    def summary(first, replans):
        return {"sigma": [1e-3], "strategy": "interlaced", "latency": 0,
                "first_plan": {"robust": {"value": 1.0} if first else None},
                "segments": [{"plan": {"robust": {"value": 1.0} if replans else None}}, {"plan": None}]}

    keys = [group_key(summary(a, b)) for a, b in ((False, False), (True, False), (False, True), (True, True))]
    assert [k[1] for k in keys] == ["interlaced", "interlaced, robust first plan", "interlaced, robust re-plans",
                                    "interlaced, robust"]


def test_oed_online_prints_the_robust_first_plan_against_the_nominal_one(tmp_path, capsys):
    """One printed line, as `oed run` prints it, with the values online.json records."""
    text = case_text(BOX.replace("samples = 4", "samples = 2"))
    assert main(["online", str(case_file(tmp_path, text)), "-o", str(tmp_path / "out"), "--no-plot"]) == 0
    record = json.loads((tmp_path / "out" / "online.json").read_text())["first_plan"]["robust"]
    line = next(row for row in capsys.readouterr().out.splitlines() if row.startswith("robust "))
    match = re.match(r"robust expected of Psi over 2 samples: (\S+) \(the nominal design: (\S+)\)", line)
    assert match, line
    printed, nominal = float(match[1]), float(match[2])
    assert printed == pytest.approx(record["value"], rel=1e-4)
    assert nominal == pytest.approx(record["nominal_value"], rel=1e-4)
