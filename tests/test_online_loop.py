"""Tests of the online experiment's loop (oed/closedloop/experiment.py, oed/closedloop/loop.py, oed/closedloop/online_run.py, plugins/oed_online/strategies.py).

Truths: the exact relation of the trapezoidal rule to a right Riemann sum on the same nodes (the planned
FIM counts the samples the plan takes), counts of PDE solves, the uninterrupted run of the same seed (for
resume after a real SIGINT), the plans' own windows and paths (latency, failures), and the fields named in
bad input, checked before any solve.

Choices: a coarse case (11 x 11 nodes, 20 steps; truth 17 x 17, 60 steps; 6 finite elements), four segments
of 0.25, a sample every 0.05: a run takes a few seconds.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal

import numpy as np
import pytest

import oed.closedloop.online_run as online_run
from oed.cli import main
from oed.closedloop.experiment import build_experiment
from oed.closedloop.loop import Loop
from oed.closedloop.measurements import Measurements, sample_information
from oed.closedloop.online_run import run_online
from oed.closedloop.stages import planning_sensors
from oed.core.fim import fisher_information, information_rate
from oed.core.geometry import Window
from oed.core.problem import Trajectories
from oed.errors import SolverError
from oed.plugins import default_registry
from support import ONLINE_TINY

TINY = ONLINE_TINY
THETA_TRUE = np.array([0.15, 0.5, 0.7])
REGISTRY = default_registry()


def case_file(tmp_path, text=TINY, name="tiny", **replacements):
    for old, new in replacements.items():
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def experiment_of(tmp_path, **replacements):
    from oed.api import load_case

    return build_experiment(load_case(case_file(tmp_path, **replacements), REGISTRY, check_design=False), REGISTRY)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One uninterrupted run of the coarse case, seed 0."""
    tmp = tmp_path_factory.mktemp("finished")
    return run_online(case_file(tmp), tmp / "out")


# -- one scale: the planned FIM counts the samples -------------------------------------------------------

def test_planned_information_counts_the_samples_along_a_known_path(tmp_path):
    """Samples every dt on the PDE's time nodes, sigma each; the plan's eq. 8 with sigma sqrt(dt) over the same
    window is the trapezoidal rule on those nodes, so sum over samples = eq. 8 + dt/2 (rate(tf) - rate(t0)):
    exactly, and to first order in dt without the end term."""
    experiment = experiment_of(tmp_path)
    problem = experiment.problem
    dt = experiment.settings.sample_every
    assert [v.sigma for v in problem.designed] == pytest.approx([1e-3 * np.sqrt(dt)] * 3)
    times = np.linspace(0.0, 1.0, 5)
    waypoints = np.array([[[0.1, 0.1], [0.3, 0.2], [0.5, 0.3], [0.7, 0.3], [0.9, 0.2]],
                          [[0.1, 0.5], [0.3, 0.5], [0.5, 0.6], [0.7, 0.6], [0.8, 0.6]],
                          [[0.1, 0.9], [0.3, 0.8], [0.4, 0.7], [0.6, 0.7], [0.9, 0.8]]])
    trajectories = Trajectories(times, waypoints)
    planned = problem.fleet_along(trajectories)[0]  # the planner's sensors: sigma sqrt(dt)
    sampled = [dataclasses.replace(s, sigma=sigma) for s, sigma in zip(planned, experiment.sigmas)]
    solution = problem.solve(THETA_TRUE)
    window = Window(0.25, 1.0)
    simulator = experiment.simulator.setup()
    simulator.resume_at(window.t0)
    samples = simulator.make_step(window.t0, window.tf, sampled)
    assert len(samples) == 3 * 15 and np.allclose(np.unique(samples.times), np.arange(6, 21) * 0.05)
    np.testing.assert_allclose(solution.times, np.arange(21) * dt, atol=1e-15)  # the PDE's steps are the clock
    counted = sample_information(solution, samples)
    planned_fim = fisher_information(solution, planned, window)
    end_term = dt / 2 * (information_rate(solution, planned, [window.tf])[0]
                         - information_rate(solution, planned, [window.t0])[0])
    np.testing.assert_allclose(counted, planned_fim + end_term, rtol=1e-10, atol=1e-10 * np.abs(counted).max())
    # without the end term, the two agree to O(dt): here within 10% in every entry of the diagonal
    assert np.all(np.abs(np.diag(counted - planned_fim)) < 0.1 * np.diag(counted))


def test_each_plan_adds_the_samples_so_far_at_theta_hat_as_prior(finished, tmp_path):
    """A re-plan's FIM (high fidelity) = the samples so far at theta_hat + eq. 8 of the plan over its window."""
    summary, arrays = finished.summary, finished.arrays
    experiment = experiment_of(tmp_path)
    problem = experiment.problem
    data = Measurements.from_arrays(arrays, "data_")
    state, plan_arrays = online_run.read_checkpoint(finished.files["json"].parent)[1:]
    from oed.design.planner import Plan

    plans = [Plan.from_record(meta, plan_arrays, f"plan{i}_") for i, meta in enumerate(state["plans"])]
    for plan, record in zip(plans[1:], summary["plans"][1:]):
        t = record["made_at"]
        solution = problem.solve(plan.theta)
        so_far = Measurements.from_arrays({k: v[data.times <= t + 1e-9] for k, v in arrays.items()
                                           if k.startswith("data_")}, "data_")
        future = fisher_information(solution, problem.fleet_along(plan.trajectories)[0], plan.window)
        np.testing.assert_allclose(plan.fim_hifi, sample_information(solution, so_far) + future, rtol=1e-9)


# -- the loop ----------------------------------------------------------------------------------------------

def test_the_estimators_solve_serves_the_planner(tmp_path):
    """Per segment, the PDE is solved only by the estimator; the re-plan at theta_hat solves nothing."""
    experiment = experiment_of(tmp_path)
    model = experiment.problem.model
    assert experiment.estimator.model is model
    calls = []
    original = model.solve

    def counted(theta=None, horizon=1.0, actuators=()):
        calls.append(np.array(theta, dtype=float))
        return original(theta, horizon, actuators)

    model.solve = counted
    loop = Loop(experiment)
    loop.setup()
    assert len(calls) == 1  # the first plan's, at theta^0
    while not loop.done:
        before = len(calls)
        segment = loop.make_step()
        assert segment.pde_solves["estimator"] >= 1
        assert segment.pde_solves.get("planner", 0) == 0
        assert len(calls) - before == segment.pde_solves["estimator"], segment.index
        if segment.plan is not None:  # planned for theta_hat, which the estimator solved
            assert list(segment.plan.theta) == segment.theta_hat
            assert any(np.array_equal(c, segment.theta_hat) for c in calls)


def test_an_uninterrupted_run_reports_every_segment(finished):
    summary = finished.summary
    assert summary["status"] == "done" and not summary["interrupted"] and summary["converged"]
    assert [s["t"] for s in summary["segments"]] == [0.25, 0.5, 0.75, 1.0]
    assert summary["samples"] == 3 * 20 and [s["samples"] for s in summary["segments"]] == [15] * 4
    for segment in summary["segments"]:
        assert segment["estimate"]["success"] and not segment["notes"]
        assert {"pde", "least_squares", "estimate", "total"} <= set(segment["seconds"])
        if segment["t"] < 1.0:
            assert segment["plan"]["adopted"] and segment["plan"]["window"] == [segment["t"], 1.0]
            assert {"refit", "ipopt", "replan"} <= set(segment["seconds"])
    # the estimate moved from theta^0 to the truth, up to the coarse model's bias (~1e-2 on 11 x 11 x 20,
    # against a truth of 17 x 17 x 60; the real cases' bias is measured in docs/online.md)
    errors = np.abs(np.array(summary["theta_hat"]) - THETA_TRUE)
    assert np.all(errors < np.abs(np.array(summary["theta0"]) - THETA_TRUE) / 5), errors
    # the paths are continuous: each segment starts where the last one ended
    times, positions = finished.arrays["path_times"], finished.arrays["path_positions"]
    for k in range(1, 4):
        i = np.flatnonzero(finished.arrays["path_segment"] == k)[0]
        np.testing.assert_allclose(positions[:, i], positions[:, i - 1], atol=1e-9)
        assert times[i] == times[i - 1]


def test_the_summary_is_a_typed_result_through_json_and_back(finished):
    """online.json's summary, without the run folder's keys, is `OnlineResult.to_dict()`; from_dict reads it
    back typed, and to_dict of that is the same JSON."""
    from oed.closedloop.state import OnlineResult

    summary = json.loads(finished.files["json"].read_text())
    result = OnlineResult.from_dict(summary)
    assert result.converged and [s.t for s in result.segments] == [0.25, 0.5, 0.75, 1.0]
    assert [p.made_at for p in result.plans] == [0.0, 0.25, 0.5, 0.75]
    run_keys = {"case", "title", "status", "interrupted", "run", "files"}
    assert json.loads(json.dumps(result.to_dict())) == {k: v for k, v in summary.items() if k not in run_keys}


def test_a_plans_stage_seconds_are_the_planners_by_their_shared_names():
    from oed.design.planner import PlanSeconds

    seconds = PlanSeconds.of({"pde": 0.5, "surrogate_fit": 0.25, "ipopt": 1.0, "model_build": 0.125,
                              "parameter_update": 0.0625, "hifi_check": 0.03125, "nl_write": 9.0})
    assert seconds == PlanSeconds(pde=0.5, model_fit=0.25, solver=1.0, model_update=0.1875, hifi_check=0.03125)
    assert PlanSeconds.of({"solver": 2.0, "adjoint": 3.0}) == PlanSeconds(solver=2.0)  # a planner without Ipopt


def test_json_is_strict_and_has_the_promised_keys(finished, tmp_path, capsys):
    path = case_file(tmp_path)
    assert main(["online", str(path), "--json", "-q", "-o", str(tmp_path / "again"), "--no-plot"]) == 0
    text = capsys.readouterr().out
    summary = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON: {c}"))
    for key in ("status", "theta_true", "theta_hat", "covariance", "segments"):
        assert key in summary
    for segment in summary["segments"]:
        assert {"t", "theta_hat", "covariance", "seconds"} <= set(segment)
    # the same seed gives the same experiment
    np.testing.assert_allclose(summary["theta_hat"], finished.summary["theta_hat"], rtol=1e-10)
    assert json.loads((tmp_path / "again" / "online.json").read_text())["theta_hat"] == summary["theta_hat"]


def test_latency_one_segment(tmp_path):
    """A plan made from the data up to t_k acts at t_k+1; until then the vehicles follow the plan they had,
    and that plan's information on [t_k, t_k+1] is in the new plan's prior."""
    experiment = experiment_of(tmp_path, **{"latency = 0": "latency = 1"})
    loop = Loop(experiment)
    loop.setup()
    first = loop.schedule.active(0.0)
    segments = [loop.make_step() for _ in range(4)]
    windows = [list(s.plan.window) if s.plan else None for s in segments]
    assert windows == [[0.5, 1.0], [0.75, 1.0], None, None]  # made at 0.25 and 0.5; none can act after 0.75
    assert loop.schedule.active(0.3) is first  # [0.25, 0.5] still follows the first plan
    second = loop.schedule.active(0.5)
    assert second is not first and second.window == Window(0.5, 1.0)
    np.testing.assert_allclose(second.positions[:, 0], np.stack([first.path(n).position([0.5])[0]
                                                                  for n in first.names]), atol=1e-9)
    problem = experiment.problem
    solution = problem.solve(second.theta)
    so_far = loop.data.first(15)  # the samples up to t = 0.25, when the plan was made: 5 per sensor
    prior = (sample_information(solution, so_far)
             + fisher_information(solution, planning_sensors(problem, first), Window(0.25, 0.5)))
    future = fisher_information(solution, planning_sensors(problem, second), second.window)
    np.testing.assert_allclose(second.fim_hifi, prior + future, rtol=1e-9)


def test_a_failed_replan_keeps_the_previous_plan_and_says_so(tmp_path):
    import logging

    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logging.getLogger("oed").addHandler(handler)
    experiment = experiment_of(tmp_path)
    planner = experiment.planner
    original = planner.make_step
    failures = {"count": 0}

    def failing(theta, window, start_state=None, prior_fim=None, warm=None):
        plan = original(theta, window, start_state, prior_fim, warm)
        if abs(window.t0 - 0.5) < 1e-12:  # the re-plan at t = 0.5 stops short
            failures["count"] += 1
            return dataclasses.replace(plan, optimal=False, status="Maximum_Iterations_Exceeded")
        if abs(window.t0 - 0.75) < 1e-12:
            raise SolverError("the NLP solver crashed")
        return plan

    planner.make_step = failing
    loop = Loop(experiment)
    loop.setup()
    segments = [loop.make_step() for _ in range(4)]
    assert failures["count"] == 1
    kept = loop.schedule.active(0.25)
    assert loop.schedule.active(0.5) is kept and loop.schedule.active(0.75) is kept
    assert not segments[1].plan.adopted and segments[1].plan.status == "Maximum_Iterations_Exceeded"
    assert "re-plan failed (Maximum_Iterations_Exceeded" in segments[1].notes[0]
    assert "keep the plan made at t = 0.25" in segments[1].notes[0]
    assert segments[2].plan.status == "error" and "the NLP solver crashed" in segments[2].notes[0]
    logging.getLogger("oed").removeHandler(handler)
    assert any("re-plan failed" in r.getMessage() for r in records)  # logged, not only recorded
    # the vehicles did follow the kept plan over [0.5, 1]
    later = loop.data.after(30)
    expected = np.stack([kept.path(n).position(later.times[later.sensor == j]) for j, n in enumerate(kept.names)])
    for j in range(3):
        np.testing.assert_allclose(later.positions[later.sensor == j], expected[j], atol=1e-12)


def test_a_failed_estimate_keeps_the_previous_one_and_says_so(tmp_path):
    experiment = experiment_of(tmp_path, **{"[online.simulator]": "[online.estimator]\nmax_evaluations = 1\n\n"
                                                                   "[online.simulator]"})
    loop = Loop(experiment)
    loop.setup()
    segment = loop.make_step()
    assert not segment.estimate.success and segment.estimate.status == "max_evaluations"
    assert segment.theta_hat == [0.1, 0.6, 0.8]  # theta^0 kept
    assert segment.notes and "the estimate failed (max_evaluations" in segment.notes[0]
    assert "keeping theta_hat = (0.1, 0.6, 0.8)" in segment.notes[0]
    assert segment.plan.adopted and list(segment.plan.theta) == [0.1, 0.6, 0.8]


@pytest.mark.parametrize("strategy, plans", [("open_loop", 1), ("oracle", 1)])
def test_baselines_plan_once_and_estimate_at_the_end(tmp_path, strategy, plans):
    run = run_online(case_file(tmp_path, **{'strategy = "interlaced"': f'strategy = "{strategy}"'}), tmp_path / "out",
                     plot=False)
    summary = run.summary
    assert summary["strategy"] == strategy and len(summary["plans"]) == plans
    assert [s["estimate"] is not None for s in summary["segments"]] == [False, False, False, True]
    assert all(s["plan"] is None for s in summary["segments"])
    expected = THETA_TRUE if strategy == "oracle" else np.array([0.1, 0.6, 0.8])
    np.testing.assert_array_equal(summary["plans"][0]["theta"], expected)
    assert summary["converged"] and summary["samples"] == 60


# -- interruption and resume --------------------------------------------------------------------------------

def test_ctrl_c_stops_after_the_segment_and_resume_reproduces_the_uninterrupted_run(finished, tmp_path):
    """A real SIGINT during segment 2; the run keeps its checkpoint; --resume finishes it as if never stopped."""
    path = case_file(tmp_path)
    out = tmp_path / "out"

    def interrupt(segment):
        if segment.index == 1:
            os.kill(os.getpid(), signal.SIGINT)  # the first Ctrl-C: stop after this segment

    stopped = run_online(path, out, on_segment=interrupt)
    assert stopped.interrupted and stopped.summary["status"] == "interrupted"
    assert len(stopped.summary["segments"]) == 2
    assert json.loads((out / "manifest.json").read_text())["status"] == "interrupted"
    assert (out / "checkpoint" / "state.npz").is_file()
    assert main(["online", "--resume", str(out), "--json", "-q", "--seed", "1"]) == 2  # the seed is the run's

    resumed = run_online(resume=out)
    assert not resumed.interrupted and resumed.summary["status"] == "done"
    assert json.loads((out / "manifest.json").read_text())["run_id"] == stopped.summary["run"]["run_id"]
    a, b = finished.summary, resumed.summary
    assert [s["t"] for s in b["segments"]] == [s["t"] for s in a["segments"]]
    for sa, sb in zip(a["segments"], b["segments"]):
        np.testing.assert_allclose(sb["theta_hat"], sa["theta_hat"], rtol=1e-10, atol=0)
        np.testing.assert_allclose(sb["covariance"], sa["covariance"], rtol=1e-8)
        if sa["plan"] is not None:
            assert sb["plan"]["iterations"] == sa["plan"]["iterations"]
            assert sb["plan"]["criterion_hifi"] == pytest.approx(sa["plan"]["criterion_hifi"], rel=1e-10)
    for key in ("data_values", "data_positions", "path_positions", "estimate_theta"):
        np.testing.assert_allclose(resumed.arrays[key], finished.arrays[key], rtol=1e-10, atol=1e-14)


def test_resume_refuses_a_folder_without_a_checkpoint(tmp_path, capsys):
    assert main(["online", "--resume", str(tmp_path)]) == 2
    assert "--resume: " in capsys.readouterr().err


# -- bad input: one line naming the field, before any solve ---------------------------------------------------

BAD = {
    "kappa-not-positive": ("theta_true = [0.15, 0.5, 0.7]", "theta_true = [0.1, -0.6, 0.2]", "online.theta_true"),
    "theta-true-short": ("theta_true = [0.15, 0.5, 0.7]", "theta_true = [0.15, 0.5]", "online.theta_true"),
    "theta-true-missing": ("theta_true = [0.15, 0.5, 0.7]", "", "online.theta_true"),
    "sigma-zero": ("sigma = 1e-3\n[[sensors]]\nname = \"s2\"", "sigma = 0.0\n[[sensors]]\nname = \"s2\"",
                   "sensors[0].sigma"),
    "sigma-negative": ("sigma = 1e-3\n[[sensors]]\nname = \"s2\"", "sigma = -1e-3\n[[sensors]]\nname = \"s2\"",
                       "sensors[0].sigma"),
    "replan-every-zero": ("replan_every = 0.25", "replan_every = 0.0", "online.replan_every"),
    "replan-every-beyond": ("replan_every = 0.25", "replan_every = 1.5", "online.replan_every"),
    "replan-times-outside": ("replan_every = 0.25", "replan_times = [0.5, 1.2]", "online.replan_times"),
    "replan-times-negative": ("replan_every = 0.25", "replan_times = [-0.1, 0.5]", "online.replan_times"),
    "replan-times-unordered": ("replan_every = 0.25", "replan_times = [0.5, 0.3]", "online.replan_times"),
    "sample-every-zero": ("sample_every = 0.05", "sample_every = 0", "online.sample_every"),
    "sample-every-negative": ("sample_every = 0.05", "sample_every = -0.05", "online.sample_every"),
    "latency-two": ("latency = 0", "latency = 2", "online.latency"),
    "seed-negative": ("seed = 0", "seed = -1", "online.seed"),
    "strategy-unknown": ('strategy = "interlaced"', 'strategy = "clairvoyant"', "online.strategy"),
    "unknown-key": ("seed = 0", "seed = 0\nrounds = 3", "online.rounds"),
    "simulator-option": ("grid = {nx = 17, nt = 60}", "grid = {nx = 17, nt = 60}\nspeed = 2", "online.simulator.speed"),
    "simulator-grid": ("grid = {nx = 17, nt = 60}", "grid = {nx = 2, nt = 60}", "online.simulator.grid.nx"),
    "simulator-sets-seed": ("grid = {nx = 17, nt = 60}", "grid = {nx = 17, nt = 60}\nseed = 3",
                            "online.simulator.seed"),
    "estimator-tolerance": ("[online.simulator]", "[online.estimator]\nxtol = 2.0\n[online.simulator]",
                            "online.estimator.xtol"),
    "estimator-unknown": ("[online.simulator]", "[online.estimator]\nname = \"kalman\"\n[online.simulator]",
                          "online.estimator.name"),
    "planner-option": ("nfe = 6", "nfe = 0", "design.planner.nfe"),
}


@pytest.mark.parametrize("case", sorted(BAD), ids=sorted(BAD))
def test_bad_input_exits_2_naming_the_field_before_any_solve(case, tmp_path, capsys, monkeypatch):
    from oed_diffusion.model import Diffusion2D

    def no_solve(*args, **kwargs):
        raise AssertionError("a PDE was solved before the input was checked")

    monkeypatch.setattr(Diffusion2D, "solve", no_solve)
    old, new, field = BAD[case]
    path = case_file(tmp_path, **{old: new})
    out = tmp_path / "out"
    assert main(["online", str(path), "-o", str(out)]) == 2
    captured = capsys.readouterr()
    lines = [line for line in captured.err.strip().splitlines() if not line.startswith("[oed]")]
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    assert lines[0].startswith(f"oed: error: {field}: "), lines[0]
    assert not out.exists()  # nothing written either


def test_a_bad_seed_on_the_command_line_is_named(tmp_path, capsys):
    assert main(["online", str(case_file(tmp_path)), "--seed", "-3", "-o", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.startswith("oed: error: --seed: must be an integer >= 0")


def test_online_needs_its_table(tmp_path, capsys):
    text = TINY[:TINY.index("[online]")]
    assert main(["online", str(case_file(tmp_path, text=text)), "-o", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.startswith("oed: error: online: required")


def test_a_run_stopped_before_its_first_segment_keeps_its_first_plan_and_resumes(finished, tmp_path):
    out = tmp_path / "out"
    stopped = run_online(case_file(tmp_path), out, should_stop=lambda: True)
    assert stopped.interrupted and stopped.summary["segments"] == [] and len(stopped.summary["plans"]) == 1
    assert stopped.summary["theta_hat"] == [0.1, 0.6, 0.8]
    resumed = run_online(resume=out, plot=False)
    assert resumed.summary["status"] == "done"
    np.testing.assert_allclose(resumed.summary["theta_hat"], finished.summary["theta_hat"], rtol=1e-10)


# -- through oed study ------------------------------------------------------------------------------------

def test_an_online_study_checks_every_task_and_runs_one_in_process(tmp_path, capsys):
    from oed.study import TaskInputError, execute_task, expand, load_study, validate_tasks

    case_file(tmp_path, name="base")
    (tmp_path / "mc.toml").write_text('base = "base.toml"\ncommand = "online"\n[sweep]\n'
                                      '"online.strategy" = ["interlaced", "oracle"]\n"online.seed" = [0, 1]\n')
    tasks = expand(load_study(tmp_path / "mc.toml"))
    assert [t.id for t in tasks] == ["strategy=interlaced__seed=0", "strategy=interlaced__seed=1",
                                     "strategy=oracle__seed=0", "strategy=oracle__seed=1"]
    validate_tasks(tasks)
    (tmp_path / "bad.toml").write_text('base = "base.toml"\ncommand = "online"\n[sweep]\n'
                                       '"online.sample_every" = [0.05, 0.0]\n')
    with pytest.raises(TaskInputError) as err:
        validate_tasks(expand(load_study(tmp_path / "bad.toml")))
    assert err.value.field == "online.sample_every"
    result = execute_task(tasks[2])
    assert result.ok, result.error
    assert result.summary["strategy"] == "oracle" and result.summary["status"] == "done"
    assert set(result.files) == {"online.json"}
    assert "D" in result.summary["criteria_hifi"]  # the study's table shows Psi_D of the samples at the truth
