"""The Python interface and the lightness of discovery: what a notebook user relies on."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest

import oed
from oed.cli import main

ROOT = Path(__file__).resolve().parents[1]

BLOCKED = """
import sys
for name in ("pyomo", "cvxpy", "casadi"):
    sys.modules[name] = None  # importing it now fails, as if it were not installed
from oed.cli import main
code = main(sys.argv[1:])
print("HEAVY", sorted(m for m in ("pyomo", "cvxpy", "casadi") if sys.modules.get(m) is not None))
sys.exit(code)
"""


def _blocked(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCKED, *args], capture_output=True, text=True, cwd=ROOT, timeout=120)


def _fd_psi_d(case_path, step: float = 1e-5) -> float:
    """-log det M with g = dy/dtheta by central differences of the PDE solution y at the sensors."""
    case = oed.load_case(case_path)
    times = np.asarray(case.solve().times)
    theta = np.asarray(case.theta, dtype=float)
    columns = []
    for i in range(theta.size):
        h = step * max(1.0, abs(theta[i]))
        ys = []
        for sign in (1.0, -1.0):
            shifted = theta.copy()
            shifted[i] += sign * h
            solution = case.model.solve(shifted, case.horizon, case.actuators)
            ys.append(np.array([solution.evaluate(s.path.position(times), times).y / s.sigma for s in case.sensors]))
        columns.append((ys[0] - ys[1]) / (2 * h))
    g = np.stack(columns, axis=-1)  # (sensors, times, parameters)
    fim = np.trapezoid(np.einsum("sti,stj->tij", g, g), times, axis=0)
    return -np.linalg.slogdet(fim)[1]


def test_plugins_and_evaluate_work_without_pyomo_cvxpy_and_casadi():
    listing = _blocked("plugins")
    assert listing.returncode == 0, listing.stderr
    assert "pyomo_dae" in listing.stdout and "static_convex" in listing.stdout  # listed, not imported
    evaluate = _blocked("evaluate", "cases/fig2a.toml", "--json")
    assert evaluate.returncode == 0, evaluate.stderr
    out = json.loads(evaluate.stdout.splitlines()[0])
    # Independent truth: the FIM of Fig. 2a's starts from central finite differences of y (no sensitivity
    # equations), eq. 8 by the trapezoidal rule on the solution's nodes; agrees to 1e-8 (FD error O(h^2))
    assert out["criteria"]["D"] == pytest.approx(_fd_psi_d(ROOT / "cases" / "fig2a.toml"), abs=1e-6)
    assert evaluate.stdout.splitlines()[-1] == "HEAVY []"


def test_a_run_without_pyomo_names_the_missing_package_in_one_line():
    run = _blocked("run", "cases/fig2a.toml", "-q", "-o", "/nonexistent/never-written")
    assert run.returncode == 1 and "Traceback" not in run.stderr
    (line,) = run.stderr.strip().splitlines()
    assert "needs the Python package 'pyomo'" in line and "pip install pyomo" in line


def test_import_oed_is_light():
    done = subprocess.run([sys.executable, "-c", "import sys, oed; print(sorted(m for m in ('numpy', 'scipy', "
                           "'pyomo', 'cvxpy', 'matplotlib', 'casadi') if m in sys.modules))"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "[]", done.stdout + done.stderr


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.strip() == f"oed {oed.__version__}"


def test_python_dash_m_oed_is_the_command_line():
    """``python -m oed`` answers as the ``oed`` script does, with the version pip installed."""
    done = subprocess.run([sys.executable, "-m", "oed", "--version"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == f"oed {version('oed')}", done.stderr


def test_case_evaluate_and_result_round_trip(tmp_path):
    case = oed.load_case(ROOT / "cases" / "fig2a_static.toml")
    evaluation = oed.evaluate(case)
    # independent truth: the FIM from central finite differences of y (no sensitivity equations), eq. 8
    assert evaluation.criteria["D"] == pytest.approx(_fd_psi_d(ROOT / "cases" / "fig2a_static.toml"), abs=1e-6)
    problem = oed.design_problem(case)
    assert problem.names == ("s1", "s2", "s3") and problem.criterion.name == "D"
    result = oed.optimize(problem, oed.build_planner(case))
    assert result.error is not None and set(result.error.criteria) == set(result.plan.criteria_hifi)
    result.save(tmp_path)
    again = oed.load_result(tmp_path)
    assert again.plan.criteria_hifi == result.plan.criteria_hifi
    assert again.error.criteria == result.error.criteria  # the re-check's error bars are saved with it
    np.testing.assert_array_equal(again.plan.positions, result.plan.positions)
    assert again.plan.names == result.plan.names and again.plan.window == result.plan.window


def test_result_json_is_strict(tmp_path, capsys):
    """A sensor on the boundary x1 = 0, where y is held by the boundary condition, sees no sensitivity: M = 0,
    so D, A and Turing are infinite. They are written as null, never as the invalid JSON token Infinity."""
    case = tmp_path / "edge.toml"
    case.write_text('[model]\nname = "diffusion2d"\nnx = 8\nnt = 8\n[[sensors]]\nstatic = [0.0, 0.5]\n')
    assert main(["evaluate", str(case), "--json"]) == 0
    out = json.loads(capsys.readouterr().out, parse_constant=lambda token: pytest.fail(f"{token} in the JSON"))
    assert np.array_equal(out["fim"], np.zeros((3, 3))) and out["singular"] and out["fim_rank"] == 0
    assert {name: out["criteria"][name] for name in ("A", "D", "turing")} == {"A": None, "D": None, "turing": None}


SPEC_CASE = """
[model]
name = "diffusion2d"
nx = 12
nt = 12

[[sensors]]
static = [0.3, 0.4]
sigma = 0.5

[[sensors]]
static = [0.7, 0.2]

[design]
criterion = "A"
window = [0.25, 0.75]
keep_out = [{centre = [0.5, 0.5], radius = 0.1}]
min_distance = 0.05
"""


def test_a_case_is_frozen_and_its_design_table_reads_into_a_design_spec():
    import dataclasses

    from oed.cases.case import read_design

    case = oed.parse_case(SPEC_CASE)
    with pytest.raises(dataclasses.FrozenInstanceError):
        case.title = "changed"
    assert case.registry is oed.plugins.default_registry()  # the registry is part of how the case was built
    spec = read_design(case, case.registry)
    assert spec.criterion.name == "A" and (spec.window.t0, spec.window.tf) == (0.25, 0.75)
    assert [v.sigma for v in spec.designed] == [0.5, 1.0] and spec.distances.sensors == 0.05
    assert spec.keep_out == [((0.5, 0.5), 0.1)] and spec.prior_fim is None
    assert spec.describe() == "design 2 sensors for Psi_A on [0.25, 0.75] (2 vehicles in all, 1 keep-out discs)"
    problem = spec.problem()
    assert problem.criterion.name == "A" and problem.names == ("s1", "s2")
    renamed = dataclasses.replace(case, design=dataclasses.replace(case.design, criterion="D"))
    assert read_design(renamed, case.registry).criterion.name == "D" and case.design.criterion == "A"


def test_oed_online_stays_the_function_once_an_online_case_is_loaded():
    """`oed.online` is the Python interface's function; no submodule of that name may shadow it once the
    online machinery is imported (loading an online case imports it)."""
    import oed

    oed.load_case(ROOT / "cases" / "fig10.toml")
    import oed.closedloop.experiment  # noqa: F401  (the [online] table's module)

    assert callable(oed.online) and oed.online.__module__ == "oed.api"
