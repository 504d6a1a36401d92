"""Studies: expansion of a sweep into tasks, validation before any run, execution on Dask, the table.

Expansion and validation need no cluster. The runs share one local Dask
cluster of two worker processes (it starts in a few seconds); one test starts
`dask scheduler` and two `dask worker` processes of its own and runs a study
through `--scheduler`. The tasks are `oed evaluate` on a coarse grid
(nx = 12), a few hundredths of a second each, and two tiny `oed run` tasks.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from oed.cli import main
import tomli_w

from oed.study import WORKER_ENV, execute_task, expand, load_study, run_study, validate_tasks

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent

BASE = """\
title = "coarse evaluate"
[model]
name = "diffusion2d"
theta = [0.1, 0.6, 0.8]
[grid]
nx = 12
nt = 24
[[sensors]]
name = "a"
static = [0.5, 0.5]
[[sensors]]
name = "b"
static = [0.2, 0.5]
[[sensors]]
name = "c"
static = [0.8, 0.2]
[design.vehicle]
name = "single_integrator"
max_speed = 0.7
"""

RUN_BASE = """\
title = "tiny run"
[model]
name = "diffusion2d"
theta = [0.1, 0.6, 0.8]
[grid]
nx = 12
nt = 24
[[sensors]]
static = [0.1, 0.5]
[[sensors]]
static = [0.1, 0.2]
[design.vehicle]
name = "single_integrator"
max_speed = 0.7
[design.transcription]
nfe = 5
starts = 1
[design.search]
enabled = false
"""

SIGMA_STUDY = """\
base = "base.toml"
command = "evaluate"
[sweep]
"sensors[0].sigma" = [0.5, 1.0, 2.0]
"len(sensors)" = {start = 1, stop = 3, step = 1}
"""


def write(folder: Path, study: str, base: str = BASE, name: str = "study.toml") -> Path:
    (folder / "base.toml").write_text(base)
    path = folder / name
    path.write_text(study)
    return path


def strict_json(text: str):
    def refuse(constant):
        raise AssertionError(f"non-strict JSON constant {constant}")

    return json.loads(text, parse_constant=refuse)


def check_exit_2(capsys, path: Path, *fragments: str) -> str:
    assert main(["study", str(path), "--check"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for fragment in fragments:
        assert fragment in err, err
    return err


# -- expansion ----------------------------------------------------------------------


def test_product_sets_every_value_in_its_task(tmp_path):
    study = load_study(write(tmp_path, SIGMA_STUDY))
    tasks = expand(study)
    assert len(tasks) == 9
    expected = list(itertools.product([0.5, 1.0, 2.0], [1, 2, 3]))  # the first axis outermost
    assert [(t.values["sensors[0].sigma"], t.values["len(sensors)"]) for t in tasks] == expected
    base = tomllib.loads(BASE)
    for task in tasks:
        case = tomllib.loads(task.case_text)
        n = task.values["len(sensors)"]
        assert [s["name"] for s in case["sensors"]] == ["a", "b", "c"][:n]  # the first n of the base
        assert case["sensors"][0]["sigma"] == task.values["sensors[0].sigma"]
        assert case["model"] == base["model"] and case["grid"] == base["grid"]
    assert len({t.id for t in tasks}) == 9
    assert tasks[0].id == "sigma=0.5__len_sensors=1"


def test_a_task_is_a_case_that_runs_alone(tmp_path, capsys):
    tasks = expand(load_study(write(tmp_path, SIGMA_STUDY)))
    task = tasks[4]
    case_file = tmp_path / "alone.toml"
    case_file.write_text(task.case_text)
    assert main(["evaluate", str(case_file), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["criteria"]) >= {"D", "A", "E", "turing"}


def test_zip_pairs_the_axes(tmp_path):
    study = load_study(write(tmp_path, """\
base = "base.toml"
command = "evaluate"
combine = "zip"
[sweep]
"model.theta[1]" = [0.5, 0.6, 0.7]
"sensors[1].static" = [[0.2, 0.4], [0.3, 0.5], [0.4, 0.6]]
"""))
    tasks = expand(study)
    assert [(t.values["model.theta[1]"], t.values["sensors[1].static"]) for t in tasks] == [
        (0.5, [0.2, 0.4]), (0.6, [0.3, 0.5]), (0.7, [0.4, 0.6])]
    for task in tasks:
        case = tomllib.loads(task.case_text)
        assert case["model"]["theta"] == [0.1, task.values["model.theta[1]"], 0.8]
        assert case["sensors"][1]["static"] == task.values["sensors[1].static"]
    assert tasks[0].id == "theta_1=0.5__static=0.2,0.4"
    validate_tasks(tasks)


def test_unquoted_dotted_names_are_axes_too(tmp_path):
    # in TOML an unquoted dotted key is a nested table: design = {vehicle = {max_speed = [...]}}
    study = load_study(write(tmp_path, 'base = "base.toml"\n[sweep]\ndesign.vehicle.max_speed = [0.5, 0.6]\n'
                                       'grid.nt = {start = 10, stop = 12, step = 2}\n'))
    assert [(a.name, a.values) for a in study.axes] == [("design.vehicle.max_speed", [0.5, 0.6]), ("grid.nt", [10, 12])]


def test_zip_of_unequal_axes_is_refused(tmp_path, capsys):
    path = write(tmp_path, 'base = "base.toml"\ncombine = "zip"\n[sweep]\n"model.nx" = [8, 10]\n"model.nt" = [8]\n')
    check_exit_2(capsys, path, "combine", "model.nx 2", "model.nt 1")


def test_ranges_linspace_and_integers(tmp_path):
    study = load_study(write(tmp_path, """\
base = "base.toml"
command = "evaluate"
[sweep]
"design.vehicle.max_speed" = {start = 0.3, stop = 1.0, num = 8}
"grid.nt" = {start = 30, stop = 20, step = -5}
"""))
    speeds, steps = study.axes[0].values, study.axes[1].values
    np.testing.assert_allclose(speeds, np.linspace(0.3, 1.0, 8), rtol=0, atol=1e-12)
    assert speeds == [0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]  # decimal values, not 0.39999999999999997
    assert steps == [30, 25, 20]  # stop included
    assert len(expand(study)) == 24


@pytest.mark.parametrize("spec, field, words", [
    ("{start = 1, stop = 4, step = 0}", ".step", "non-zero"),
    ("{start = 1, stop = 4, step = -1}", ".step", "lead from start 1 to stop 4"),
    ("{start = 0.5, stop = 4, step = 1}", ".start", "integer"),
    ("{start = 0.3, stop = 1.0, num = 0}", ".num", "integer in [1, 100000]"),
    ("{start = 1, stop = 1000000, step = 1}", "", "has 1000000 values; a study has at most 100000 tasks"),
    ("{start = 0.3, stop = 1.0}", "", "one of num"),
    ("[]", "", "at least one value"),
    ("0.5", "", "list of values"),
])
def test_bad_ranges_name_the_axis(tmp_path, capsys, spec, field, words):
    path = write(tmp_path, f'base = "base.toml"\n[sweep]\n"sensors[0].sigma" = {spec}\n')
    check_exit_2(capsys, path, f'sweep."sensors[0].sigma"{field}:', words)


def test_len_beyond_the_base_says_how_many_it_needs(tmp_path, capsys):
    path = write(tmp_path, 'base = "base.toml"\n[sweep]\n"len(sensors)" = [1, 2, 3, 4]\n')
    check_exit_2(capsys, path, 'sweep."len(sensors)"', "has 3", "at least 4")


def test_fields_of_dropped_entries_may_be_swept(tmp_path):
    tasks = expand(load_study(write(tmp_path, """\
base = "base.toml"
command = "evaluate"
[sweep]
"len(sensors)" = [2, 3]
"sensors[2].sigma" = [0.5]
""")))
    assert [len(tomllib.loads(t.case_text)["sensors"]) for t in tasks] == [2, 3]
    assert tomllib.loads(tasks[1].case_text)["sensors"][2]["sigma"] == 0.5


@pytest.mark.parametrize("name, values, fragments", [
    # bad values and unknown fields: the task's case fails the command's checks
    ("sensors[0].sigma", "[1.0, -1.0]", ["task sigma=-1.0 (sensors[0].sigma = -1.0)", "sensors[0].sigma: must be > 0"]),
    ("design.vehicle.max_sped", "[0.5]", ["task max_sped=0.5", "design.vehicle.max_sped: unknown option"]),
    ("model.nx_typo", "[3]", ["task nx_typo=3", "model.nx_typo: unknown option"]),
    ("model.theta[0]", '["x"]', ["task theta_0=x", "model.theta[0]: must be a finite number"]),
    ("sensors[1].static", "[[0.5, 1.5]]", ["task static=0.5,1.5", "sensors[1].static"]),
    ("desing.criterion", '["D"]', ["task criterion=D", "desing: unknown key"]),
    ("len(sensors)", "[0, 1]", ["task len_sensors=0", "sensors: no [[sensors]] given"]),
    # names that address nothing in the base case
    ("sensors[5].sigma", "[1.0]", ['sweep."sensors[5].sigma"', "has 3 entries"]),
    ("model.theta.first", "[1.0]", ['sweep."model.theta.first"', "model.theta is not a table"]),
    ("horizon.tf[0]", "[1.0]", ['sweep."horizon.tf[0]"', "not in the base case"]),
    ("design..criterion", '["D"]', ['sweep."design..criterion"', "is not a field name"]),
    ("len(model)", "[1]", ['sweep."len(model)"', "model is not an array"]),
])
def test_bad_names_and_values_give_one_line_naming_task_and_field(tmp_path, capsys, name, values, fragments):
    path = write(tmp_path, f'base = "base.toml"\ncommand = "evaluate"\n[sweep]\n"{name}" = {values}\n')
    check_exit_2(capsys, path, *fragments)


def test_every_task_is_validated_before_any_runs(tmp_path, capsys):
    path = write(tmp_path, 'base = "base.toml"\ncommand = "evaluate"\n[sweep]\n"sensors[0].sigma" = [1.0, 2.0, -3.0]\n')
    out = tmp_path / "out"
    assert main(["study", str(path), "-o", str(out)]) == 2  # no cluster is started for a bad study
    assert "task sigma=-3.0" in capsys.readouterr().err
    assert not out.exists()


def test_run_tasks_get_the_checks_of_oed_run(tmp_path, capsys):
    # a fixed start outside the admissible region is refused by `oed run` before its solve
    region = '[{lower = [0.3, 0.0], upper = [1.0, 1.0]}]'
    path = write(tmp_path, f'base = "base.toml"\n[sweep]\n"design.region" = {region}\n', base=RUN_BASE)
    check_exit_2(capsys, path, "task region=", "sensors[0]: start [0.1, 0.5] lies outside the admissible region")


@pytest.mark.parametrize("study, fragments", [
    ('command = "evaluate"\n', ["base: give exactly one of"]),
    ('base = "missing.toml"\n', ["base: cannot read", "missing.toml"]),
    ('base = "base.toml"\ncommand = "solve"\n', ["command: must be one of run, evaluate"]),
    ('base = "base.toml"\ncombine = "cross"\n', ["combine:"]),
    ('base = "base.toml"\nsweeps = {}\n', ["sweeps: unknown key"]),
    ('base = "base.toml"\nplot = "a/b.png"\n', ["plot: must be a file name"]),
    ('base = "base.toml"\n[sweep]\n"sensors[0].sigma" = [1.0, 1.0]\n', ["sweep: tasks 0 and 1 have the same values"]),
    ('base = "base.toml"\n[sweep]\n"model.nx" = {start = 1, stop = 1000, step = 1}\n'
     '"model.nt" = {start = 1, stop = 1000, step = 1}\n', ["sweep: makes 1000000 tasks; a study has at most 100000"]),
])
def test_bad_study_files(tmp_path, capsys, study, fragments):
    check_exit_2(capsys, write(tmp_path, study), *fragments)


def test_several_bases_are_an_axis(tmp_path):
    (tmp_path / "other.toml").write_text(BASE.replace("nx = 12", "nx = 10"))
    tasks = expand(load_study(write(tmp_path, """\
bases = ["base.toml", "other.toml"]
command = "evaluate"
[sweep]
"sensors[0].sigma" = [1.0, 2.0]
""")))
    assert [t.id for t in tasks] == ["base__sigma=1.0", "base__sigma=2.0", "other__sigma=1.0", "other__sigma=2.0"]
    assert [t.values["base"] for t in tasks] == ["base", "base", "other", "other"]
    assert [tomllib.loads(t.case_text)["grid"]["nx"] for t in tasks] == [12, 12, 10, 10]


def test_case_text_round_trips_every_published_case():
    for path in sorted((ROOT / "cases").rglob("*.toml")):
        data = tomllib.loads(path.read_text())
        if "sweep" in data:  # a study file, not a case
            continue
        assert tomllib.loads(tomli_w.dumps(data)) == data, path.name
    tricky = {"title": 'quote " backslash \\ tab \t del \x7f', "weird key": {"x.y": [1, {"a": [1.5e-20, -0.0]}]},
              "arr": [{"k": 1, "sub": {"z": True}}, {"k": 2}], "empty": []}
    assert tomllib.loads(tomli_w.dumps(tricky)) == tricky


def test_plots_for_one_and_two_axes_only(tmp_path):
    from oed.study import plot_study

    def rows_of(study):  # a made-up criterion per task: the plot draws what the rows say
        return [{"values": t.values, "criterion": "D", "criteria_hifi": {"D": float(t.index)}} for t in expand(study)]

    one = load_study(write(tmp_path, 'base = "base.toml"\n[sweep]\n"sensors[0].sigma" = [1.0, 2.0]\n'))
    assert plot_study(one, rows_of(one), tmp_path / "one.png") == tmp_path / "one.png"
    assert (tmp_path / "one.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    three = load_study(write(tmp_path, 'base = "base.toml"\n[sweep]\n"sensors[0].sigma" = [1.0, 2.0]\n'
                                       '"grid.nt" = [10, 12]\n"grid.nx" = [8, 10]\n'))
    assert plot_study(three, rows_of(three), tmp_path / "three.png") is None
    assert not (tmp_path / "three.png").exists()


# -- one task, in this process --------------------------------------------------------------


def test_execute_task_returns_summary_and_failure_as_data(tmp_path):
    good, bad = expand(load_study(write(tmp_path, """\
base = "base.toml"
[sweep]
"design.transcription.max_iter" = [300, 1]
""", base=RUN_BASE)))
    result = execute_task(good)
    assert result.ok and result.error is None and result.exit_code == 0
    assert result.summary["status"] == "Solve_Succeeded"
    assert set(result.files) == {"design.json", "design.npz", "design.png"}
    assert result.files["design.png"][:8] == b"\x89PNG\r\n\x1a\n"
    design = json.loads(result.files["design.json"])
    assert design["criteria_hifi"] == result.summary["criteria_hifi"]
    failed = execute_task(bad)  # valid input, but Ipopt stops after one iteration: a runtime failure
    assert not failed.ok and failed.summary is None and failed.exit_code == 1
    assert "no start of 1 reached a locally optimal solution" in failed.error
    assert "\n" not in failed.error


# -- on a local Dask cluster (the `client` fixture, tests/conftest.py) ----------------------------


def test_local_cluster_has_single_threaded_workers(client):
    assert sorted(client.nthreads().values()) == [1, 1]
    envs = client.run(lambda: {k: os.environ.get(k) for k in WORKER_ENV})
    assert len(envs) == 2 and all(env == WORKER_ENV for env in envs.values())
    pids = client.run(os.getpid)
    assert len(set(pids.values())) == 2 and os.getpid() not in pids.values()


def test_study_on_the_cluster_writes_results_and_table(tmp_path, client):
    import io

    study = load_study(write(tmp_path, SIGMA_STUDY))
    out = tmp_path / "out"
    log = io.StringIO()
    result = run_study(study, output=out, client=client, stream=log)
    assert not result.interrupted and result.failed == 0 and result.reused == 0
    rows = result.rows
    assert [r["task"] for r in rows] == [t.id for t in expand(study)]
    assert all(r["status"] == "ok" and r["criterion"] == "D" for r in rows)
    # Independent truth: each sensor's FIM term is divided by sigma^2 (eq. 8 scaled), so for one sensor
    # Psi_D(sigma) = -log det(M_1 / sigma^2) = Psi_D(1) + 2 m log(sigma) with m = 3 parameters.
    by = {(r["values"]["sensors[0].sigma"], r["values"]["len(sensors)"]): r["criteria_hifi"]["D"] for r in rows}
    for sigma in (0.5, 2.0):
        assert by[(sigma, 1)] - by[(1.0, 1)] == pytest.approx(6 * math.log(sigma), abs=1e-9)
    for sigma in (0.5, 1.0, 2.0):  # more sensors, more information
        assert by[(sigma, 1)] > by[(sigma, 2)] > by[(sigma, 3)]
    # the files
    for row in rows:
        folder = Path(row["results"])
        assert {p.name for p in folder.iterdir()} == {"case.toml", "summary.json", "complete.json"}
        case = tomllib.loads((folder / "case.toml").read_text())
        assert case["sensors"][0]["sigma"] == row["values"]["sensors[0].sigma"]
        assert not list(folder.glob(".*"))  # no temporary files left
    document = strict_json((out / "study.json").read_text())
    assert document["rows"] == strict_json(json.dumps(rows))
    with open(out / "study.csv") as handle:
        table = list(csv.DictReader(handle))
    assert len(table) == 9 and float(table[0]["D_hifi"]) == by[(0.5, 1)]  # full precision
    assert table[0]["sensors[0].sigma"] == "0.5" and table[0]["len(sensors)"] == "1"
    markdown = (out / "study.md").read_text().splitlines()
    assert len(markdown) == 2 + 9 and "Psi_D (hifi)" in markdown[0]
    assert (out / "study.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert log.getvalue().splitlines()[-1].startswith("oed study study: 9/9 done, 0 running")


def test_failed_task_is_reported_and_the_others_finish(tmp_path, client, capsys):
    path = write(tmp_path, 'base = "base.toml"\n[sweep]\n"design.transcription.max_iter" = [300, 1]\n'
                           '"design.vehicle.max_speed" = [0.5, 0.7]\n', base=RUN_BASE)
    out = tmp_path / "out"
    code = main(["study", str(path), "--json", "-o", str(out), "--scheduler", client.scheduler.address])
    captured = capsys.readouterr()
    assert code == 1
    rows = strict_json(captured.out)["rows"]
    assert [r["status"] for r in rows] == ["Solve_Succeeded", "Solve_Succeeded", "failed", "failed"]
    for row in rows[:2]:
        files = {p.name for p in Path(row["results"]).iterdir()}
        assert {"design.json", "design.npz", "design.png", "complete.json"} <= files
        design = json.loads((Path(row["results"]) / "design.json").read_text())
        assert design["criteria_hifi"]["D"] == pytest.approx(row["criteria_hifi"]["D"], rel=1e-12)
    for row in rows[2:]:
        assert "no start of 1 reached a locally optimal solution" in row["error"]
        assert not (Path(row["results"]) / "complete.json").exists()
    # the faster vehicle cannot do worse: its feasible set contains the slower one's
    assert rows[1]["criteria_hifi"]["D"] <= rows[0]["criteria_hifi"]["D"] + 1e-6
    failures = [line for line in captured.err.splitlines() if "failed:" in line]
    assert len(failures) == 2 and all(line.startswith("task max_iter=1__max_speed=") for line in failures)
    assert "oed: 2 of 4 tasks failed" in captured.err


def test_resume_skips_complete_tasks_and_reruns_changed_ones(tmp_path, client, capsys):
    import io

    path = write(tmp_path, SIGMA_STUDY)
    out = tmp_path / "out"
    first = run_study(load_study(path), output=out, client=client, stream=io.StringIO())
    markers = {r["task"]: (Path(r["results"]) / "complete.json").stat().st_mtime_ns for r in first.rows}

    again = run_study(load_study(path), output=out, client=client, resume=True, stream=io.StringIO())
    assert again.reused == 9 and all(r.get("reused") for r in again.rows)
    assert [r["criteria_hifi"] for r in again.rows] == [r["criteria_hifi"] for r in first.rows]
    assert markers == {r["task"]: (Path(r["results"]) / "complete.json").stat().st_mtime_ns for r in again.rows}

    # without --resume or --overwrite the folder of an earlier study is refused, and left as it was
    capsys.readouterr()
    assert main(["study", str(path), "-o", str(out), "--scheduler", client.scheduler.address]) == 2
    err = capsys.readouterr().err.strip()
    assert "holds the results of an earlier study (9 complete task(s))" in err and "--resume" in err
    assert "--overwrite" in err and "\n" not in err
    assert markers == {r["task"]: (Path(r["results"]) / "complete.json").stat().st_mtime_ns for r in again.rows}

    # a result file damaged after its task finished, same size (only its checksum tells): the task runs again
    damaged = out / "sigma=2.0__len_sensors=3" / "summary.json"
    text = damaged.read_bytes()
    digit = text.index(b'"D": ') + 6  # a digit of Psi_D
    damaged.write_bytes(text[:digit] + (b"1" if text[digit:digit + 1] != b"1" else b"2") + text[digit + 1:])
    assert damaged.stat().st_size == len(text)
    repaired = run_study(load_study(path), output=out, client=client, resume=True, stream=io.StringIO())
    assert repaired.reused == 8 and not repaired.rows[-1].get("reused")
    assert json.loads(damaged.read_text())["criteria"] == json.loads(text)["criteria"]

    # --overwrite runs every task again
    overwritten = run_study(load_study(path), output=out, client=client, overwrite=True, stream=io.StringIO())
    assert overwritten.reused == 0 and [r["criteria_hifi"] for r in overwritten.rows] == [
        r["criteria_hifi"] for r in first.rows]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "done" and "sigma=0.5__len_sensors=1/complete.json" in manifest["files"]

    # a new value is a new task; an incomplete task (a result file lost) runs again
    path.write_text(SIGMA_STUDY.replace("[0.5, 1.0, 2.0]", "[0.5, 1.0, 2.0, 4.0]"))
    (out / "sigma=0.5__len_sensors=1" / "summary.json").unlink()
    extended = run_study(load_study(path), output=out, client=client, resume=True, stream=io.StringIO())
    fresh = {r["task"] for r in extended.rows if not r.get("reused")}
    assert fresh == {"sigma=4.0__len_sensors=1", "sigma=4.0__len_sensors=2", "sigma=4.0__len_sensors=3",
                     "sigma=0.5__len_sensors=1"}
    assert extended.reused == 8 and len(extended.rows) == 12

    # a changed base changes every task's definition: all run again, under the same names
    (tmp_path / "base.toml").write_text(BASE.replace("nt = 24", "nt = 20"))
    changed = run_study(load_study(path), output=out, client=client, resume=True, stream=io.StringIO())
    assert changed.reused == 0 and [r["task"] for r in changed.rows] == [r["task"] for r in extended.rows]
    assert all("nt=20" in (Path(r["results"]) / "summary.json").read_text() for r in changed.rows)


def test_singular_fims_give_null_in_strict_json(tmp_path, client, capsys):
    # a sensor on the Dirichlet boundary sees y = 0 and g = 0: M = 0, so Psi_D is undefined
    path = write(tmp_path, 'base = "base.toml"\ncommand = "evaluate"\n[sweep]\n'
                           '"sensors[0].static" = [[0.0, 0.5], [0.5, 0.5]]\n"len(sensors)" = [1]\n')
    code = main(["study", str(path), "--json", "-o", str(tmp_path / "out"), "--scheduler", client.scheduler.address])
    assert code == 0
    rows = strict_json(capsys.readouterr().out)["rows"]
    assert rows[0]["criteria_hifi"]["D"] is None and rows[0]["criteria_hifi"]["E"] == 0.0
    assert math.isfinite(rows[1]["criteria_hifi"]["D"])
    strict_json((tmp_path / "out" / "study.json").read_text())


# -- Ctrl-C and an external cluster, in processes of their own ----------------------------------------------


def _env() -> dict:
    return dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MPLBACKEND="Agg")


def test_ctrl_c_keeps_what_finished_and_a_second_study_is_locked_out(tmp_path, capsys):
    # tasks of a few tenths of a second each: interrupt once the first has finished. The study is started
    # with SIGINT ignored, as a script's `oed study ... &` starts it: Ctrl-C must stop it all the same.
    base = BASE.replace("nx = 12", "nx = 40").replace("nt = 24", "nt = 200")
    path = write(tmp_path, 'base = "base.toml"\ncommand = "evaluate"\n[sweep]\n'
                           '"sensors[0].sigma" = {start = 0.5, stop = 2.0, num = 16}\n', base=base)
    out = tmp_path / "out"
    process = subprocess.Popen([sys.executable, "-m", "oed.cli", "study", str(path), "-o", str(out), "--workers", "2"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=tmp_path,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        # a wait for the first task, not a speed test: a loaded machine starts the cluster slowly
        deadline = time.monotonic() + 600
        while not list(out.glob("*/complete.json")) and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.05)
        assert list(out.glob("*/complete.json")), "no task finished within ten minutes"
        assert process.poll() is None, "the study ended before it was interrupted"
        # a second study into the same folder, even with --resume, is refused while the first writes
        assert main(["study", str(path), "-o", str(out), "--resume", "--workers", "1"]) == 2
        err = capsys.readouterr().err
        assert "is being written by another run right now" in err
        process.send_signal(signal.SIGINT)
        stdout, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 130, stderr
    rows = strict_json((out / "study.json").read_text())["rows"]
    finished = {p.parent.name for p in out.glob("*/complete.json")}
    assert 1 <= len(rows) < 16 and {r["task"] for r in rows} == finished
    assert "interrupted" in stderr


def _dask_cli() -> list[str]:
    """The `dask` command of this interpreter (a `dask` on PATH may belong to another environment)."""
    return [sys.executable, "-m", "dask"]


def test_study_through_a_scheduler_and_two_workers(tmp_path, capsys):
    from distributed import Client

    dask = _dask_cli()
    scheduler_file = tmp_path / "scheduler.json"
    processes = []
    try:
        # --port 0: the system picks free ports; the address is read from the scheduler file
        processes.append(subprocess.Popen([*dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                           "--scheduler-file", str(scheduler_file)], env=_env(), cwd=tmp_path,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        for _ in range(2):
            processes.append(subprocess.Popen([*dask, "worker", "--scheduler-file", str(scheduler_file), "--nthreads",
                                               "1", "--no-dashboard", "--host", "127.0.0.1"], env=_env(),
                                              cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        address = json.loads(scheduler_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        with Client(address, timeout="30s") as probe:
            probe.wait_for_workers(2, timeout=60)
        path = write(tmp_path, SIGMA_STUDY)
        code = main(["study", str(path), "--json", "-o", str(tmp_path / "out"), "--scheduler", address])
        captured = capsys.readouterr()
        assert code == 0, captured.err
        rows = strict_json(captured.out)["rows"]
        assert len(rows) == 9 and all(r["status"] == "ok" for r in rows)
        by = {(r["values"]["sensors[0].sigma"], r["values"]["len(sensors)"]): r["criteria_hifi"]["D"] for r in rows}
        assert by[(2.0, 1)] - by[(1.0, 1)] == pytest.approx(6 * math.log(2.0), abs=1e-9)
        assert strict_json((tmp_path / "out" / "study.json").read_text())["rows"] == rows
        ran_on = {json.loads((Path(r["results"]) / "complete.json").read_text())["worker"] for r in rows}
        # two processes ran the tasks, neither of them this one
        assert len(ran_on) == 2 and str(os.getpid()) not in {w.split(":")[1] for w in ran_on}
    finally:
        # the workers before the scheduler (a worker whose scheduler is gone waits for it); Ctrl-C, as
        # SIGTERM makes a Dask process wait seconds before it stops
        for process in processes[1:] + processes[:1]:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def test_unreachable_scheduler_is_one_line(tmp_path, capsys, monkeypatch):
    import socket

    monkeypatch.setattr("oed.study.cluster.CONNECT_TIMEOUT", "1s")
    with socket.socket() as s:  # a port that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = write(tmp_path, SIGMA_STUDY)
    code = main(["study", str(path), "-o", str(tmp_path / "out"), "--scheduler", f"tcp://127.0.0.1:{port}"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("oed: error: --scheduler: cannot reach a Dask scheduler") and "\n" not in err


def test_published_values_stand_beside_ours_in_the_table(tmp_path, client):
    base = BASE + '[published]\nvalue = 12.5\ncriterion = "D"\nnote = "a source\'s value"\n'
    study = load_study(write(tmp_path, 'base = "base.toml"\ncommand = "evaluate"\n[sweep]\n"len(sensors)" = [1, 2]\n',
                             base=base))
    out = tmp_path / "out"
    result = run_study(study, output=out, client=client, stream=None)
    assert [r["published"] for r in result.rows] == [12.5, 12.5]
    header, rule, *lines = (out / "study.md").read_text().splitlines()
    assert "| published |" in header and len(rule.split("|")) == len(header.split("|"))
    assert all("| 12.5 |" in line for line in lines)
    with open(out / "study.csv") as handle:
        assert [row["published"] for row in csv.DictReader(handle)] == ["12.5", "12.5"]


@pytest.mark.parametrize("table, field", [('value = "high"', "published.value"), ("value = 1.0\nsource = 2", "published.source"),
                                          ('criterion = "D"', "published.value")])
def test_bad_published_tables_name_the_field(tmp_path, capsys, table, field):
    path = tmp_path / "case.toml"
    path.write_text(BASE + "[published]\n" + table + "\n")
    assert main(["evaluate", str(path)]) == 2
    assert field in capsys.readouterr().err


def test_table1_study_expands_to_the_15_cells_with_their_published_values():
    tasks = expand(load_study(ROOT / "cases" / "table1" / "study.toml"))
    assert len(tasks) == 15
    validate_tasks(tasks)
    published = {t.id: tomllib.loads(t.case_text)["published"]["value"] for t in tasks}
    assert published["case1_1act"] == 15.991 and published["case3_3act"] == 5.8136  # Table 1 as printed


def test_a_multistart_fans_out_as_tasks_with_the_same_starts(tmp_path, client, capsys):
    """`design.only_start` swept over 0..2: each task is one start of the design, and together they are the
    multi-start that one `oed run` makes (same start index, same Psi_D at high fidelity)."""
    base = RUN_BASE.replace("starts = 1", "starts = 3")
    (tmp_path / "base.toml").write_text(base)
    assert main(["run", "--no-search", str(tmp_path / "base.toml"), "-o", str(tmp_path / "whole"), "--json", "-q"]) == 0
    whole = json.loads(capsys.readouterr().out)
    by_start = {r["start"]: r["criterion_hifi"] for r in whole["starts"]}
    study = load_study(write(tmp_path, 'base = "base.toml"\n[sweep]\n"design.only_start" = [0, 1, 2]\n', base=base))
    result = run_study(study, output=tmp_path / "out", client=client, stream=None)
    assert result.failed == 0
    for row in result.rows:
        k = row["values"]["design.only_start"]
        assert row["criteria_hifi"]["D"] == pytest.approx(by_start[k], rel=1e-9)
    assert min(r["criteria_hifi"]["D"] for r in result.rows) == pytest.approx(whole["criteria_hifi"]["D"], rel=1e-9)


@pytest.mark.parametrize("value, words", [(3, "must be in [0, 2]"), (-1, "integer >= 0"), ("1", "integer >= 0")])
def test_only_start_out_of_range_is_named(tmp_path, capsys, value, words):
    path = tmp_path / "case.toml"
    path.write_text(RUN_BASE.replace("starts = 1", "starts = 3").replace("[design.vehicle]",
                                                                        f"[design]\nonly_start = {json.dumps(value)}\n[design.vehicle]"))
    assert main(["run", "--no-search", str(path), "-o", str(tmp_path / "out"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "design.only_start" in err and words in err
