"""The `oed` command line: evaluate, plot, and one clear line for bad input.

Most calls run `oed.cli.main([...])` in-process (fast); a few run
`python -m oed.cli` in a subprocess, end to end, where a traceback or the exit
status of the real process is what is checked.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from oed.cli import main

ROOT = Path(__file__).resolve().parent.parent
STATIC_CENTER = ROOT / "cases" / "static_center.toml"
CRITERIA = ("D", "A", "E", "turing")


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "oed.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          env=dict(os.environ), timeout=timeout)


@pytest.fixture(scope="module")
def evaluate_json() -> dict:
    """`oed evaluate cases/static_center.toml --json`, end to end in a subprocess."""
    result = _run("evaluate", "cases/static_center.toml", "--json")
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1, "--json must print one JSON object and nothing else"
    out = json.loads(lines[0])
    assert isinstance(out, dict)
    return out


# -- evaluate ---------------------------------------------------------------------

def test_evaluate_json_fim_is_symmetric_3x3(evaluate_json):
    fim = evaluate_json["fim"]
    assert isinstance(fim, list) and len(fim) == 3
    assert all(isinstance(row, list) and len(row) == 3 for row in fim)
    assert all(isinstance(v, float) and np.isfinite(v) for row in fim for v in row)
    m = np.array(fim)
    np.testing.assert_allclose(m, m.T, rtol=1e-12, atol=0)
    assert np.all(np.linalg.eigvalsh(m) > 0)  # one sensor, three parameters: identifiable here


def test_evaluate_json_criteria_match_the_printed_fim(evaluate_json):
    criteria = evaluate_json["criteria"]
    assert set(CRITERIA) <= set(criteria)
    m = np.array(evaluate_json["fim"])
    lam = np.linalg.eigvalsh(m)
    # Independent recomputations from the printed FIM (eigenvalues, not the plugin's formulas).
    assert abs(criteria["D"] - (-np.sum(np.log(lam)))) <= 1e-9
    sign, logdet = np.linalg.slogdet(m)
    assert sign > 0 and abs(criteria["D"] + logdet) <= 1e-9
    assert criteria["A"] == pytest.approx(np.sum(1.0 / lam), rel=1e-8)
    assert criteria["E"] == pytest.approx(-lam[0], rel=1e-8)
    assert criteria["turing"] == pytest.approx(np.sqrt(np.sum(lam**2) * np.sum(lam**-2.0)) / 3, rel=1e-8)


def test_evaluate_json_names_case_and_discretization(evaluate_json):
    assert evaluate_json["case"] == "static_center"
    assert "nx=60" in evaluate_json["discretization"] and "nt=120" in evaluate_json["discretization"]


def test_evaluate_text_shows_fim_criteria_and_discretization(evaluate_json, capsys):
    assert main(["evaluate", str(STATIC_CENTER)]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""
    out = captured.out
    assert "One static sensor in the centre" in out  # the case title
    discretization = next(line for line in out.splitlines() if line.startswith("discretization:"))
    assert "nx=60" in discretization and "nt=120" in discretization  # the case's [grid]
    # The FIM: a header and three rows, the same numbers as --json to the 7 digits printed.
    lines = out.splitlines()
    start = lines.index("FIM =")
    rows = [[float(v) for v in re.findall(r"[-+]?\d\.\d+e[-+]\d+", line)] for line in lines[start + 1:start + 4]]
    np.testing.assert_allclose(np.array(rows), np.array(evaluate_json["fim"]), rtol=1e-6)
    for name in CRITERIA:
        match = re.search(rf"^\s+Psi_{re.escape(name)}\s+= (\S+) \+- (\S+)$", out, re.MULTILINE)
        assert match, f"criterion {name} missing from:\n{out}"
        assert float(match.group(1)) == pytest.approx(evaluate_json["criteria"][name], rel=1e-5)
        assert float(match.group(2)) == pytest.approx(evaluate_json["error"]["criteria"][name], rel=0.05)


# -- bad input: exit status 2, one line naming the field --------------------------

GOOD = """\
[model]
name = "diffusion2d"
theta = [0.1, 0.6, 0.8]
forcing = "wave"

[grid]
nx = 8
nt = 8

[horizon]
tf = 1.0

[[sensors]]
sigma = 0.01
static = [0.5, 0.5]
"""

BAD = {
    # id: (replace this, by this, the field named in the error)
    "unknown-model": ('name = "diffusion2d"', 'name = "difusion2d"', "model.name"),
    "sensor-outside": ("static = [0.5, 0.5]", "static = [1.5, 0.5]", "sensors[0].static"),
    "sigma-zero": ("sigma = 0.01", "sigma = 0.0", "sensors[0].sigma"),
    "sigma-negative": ("sigma = 0.01", "sigma = -1.0", "sensors[0].sigma"),
    "kappa-not-positive": ("theta = [0.1, 0.6, 0.8]", "theta = [0.1, -0.6, 0.0]", "model.theta"),
    "unknown-top-level-key": ("[model]", 'colour = "red"\n\n[model]', "colour"),
    "unknown-model-option": ('forcing = "wave"', 'forcing = "wave"\nnxx = 3', "model.nxx"),
    # wrong types and non-finite values: refused, never converted or ignored
    "sigma-string": ("sigma = 0.01", 'sigma = "0.01"', "sensors[0].sigma"),
    "amplitude-string": ('forcing = "wave"', 'forcing = "wave"\nwave_amplitude = "big"', "model.wave_amplitude"),
    "amplitude-nan": ('forcing = "wave"', 'forcing = "wave"\nwave_amplitude = nan', "model.wave_amplitude"),
    "forcing-number": ('forcing = "wave"', "forcing = 3", "model.forcing"),
    "nominal-not-array": ('forcing = "wave"', 'forcing = "wave"\nnominal = 3', "model.nominal"),
    "theta-overflow": ("theta = [0.1, 0.6, 0.8]", "theta = [1e308, 1e308, 1e308]", "model.theta[0]"),
    "grid-option-twice": ('forcing = "wave"', 'forcing = "wave"\nnx = 8', "grid.nx"),
    "duplicate-sensor-name": ('static = [0.5, 0.5]', 'static = [0.5, 0.5]\n\n[[sensors]]\nname = "s1"\nstatic = [0.2, 0.2]', "sensors[1].name"),
    "points-without-times": ('static = [0.5, 0.5]', 'static = [0.5, 0.5]\npoints = [[0.1, 0.1]]', "sensors[0].points"),
    "online-unknown-key": ('static = [0.5, 0.5]', 'static = [0.5, 0.5]\n\n[online]\nrounds = 3', "online.rounds"),
    # [design] is checked by evaluate too
    "design-criterion": ('static = [0.5, 0.5]', 'static = [0.5, 0.5]\n\n[design]\ncriterion = "Q"', "design.criterion"),
    "design-vehicle-not-a-table": ('static = [0.5, 0.5]', 'static = [0.5, 0.5]\n\n[design]\nvehicle = "single_integrator"', "design.vehicle"),
    "design-speed-bool": ('static = [0.5, 0.5]', 'static = [0.5, 0.5]\n\n[design.vehicle]\nname = "single_integrator"\nmax_speed = true', "design.vehicle.max_speed"),
    "design-region-short": ('static = [0.5, 0.5]', 'static = [0.5, 0.5]\n\n[design]\nregion = {lower = [0.0], upper = [1.0, 1.0]}', "design.region.lower"),
    "design-region-empty": ('static = [0.5, 0.5]', 'static = [0.5, 0.5]\n\n[design]\nregion = {lower = [0.6, 0.0], upper = [0.4, 1.0]}', "design.region"),
    "design-prior-ragged": ('static = [0.5, 0.5]', 'static = [0.5, 0.5]\n\n[design]\nprior_fim = [[1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]', "design.prior_fim[0]"),
    "design-keep-out-radius-string": ('static = [0.5, 0.5]', 'static = [0.5, 0.5]\n\n[[design.keep_out]]\ncentre = [0.2, 0.2]\nradius = "big"', "design.keep_out[0].radius"),
    "design-tol-negative": ('static = [0.5, 0.5]', 'static = [0.5, 0.5]\n\n[design.transcription]\ntol = -1.0', "design.transcription.tol"),
    "design-seed-string": ('static = [0.5, 0.5]', 'static = [0.5, 0.5]\n\n[design.transcription]\nseed = "x"', "design.transcription.seed"),
}


def _error_line(capsys) -> str:
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "Traceback" not in captured.err
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("oed: error: ")
    return lines[0]


def test_good_case_of_the_bad_ones_evaluates(tmp_path, capsys):
    path = tmp_path / "good.toml"
    path.write_text(GOOD)
    assert main(["evaluate", str(path), "--json"]) == 0
    assert set(CRITERIA) <= set(json.loads(capsys.readouterr().out)["criteria"])


@pytest.mark.parametrize("case", sorted(BAD), ids=sorted(BAD))
def test_bad_input_names_the_field(case, tmp_path, capsys):
    old, new, field = BAD[case]
    assert GOOD.count(old) == 1
    path = tmp_path / f"{case}.toml"
    path.write_text(GOOD.replace(old, new))
    assert main(["evaluate", str(path)]) == 2
    line = _error_line(capsys)
    assert line.startswith(f"oed: error: {field}: "), line


def test_malformed_toml(tmp_path, capsys):
    path = tmp_path / "malformed.toml"
    path.write_text(GOOD.replace("[grid]", "[grid"))
    assert main(["evaluate", str(path)]) == 2
    line = _error_line(capsys)
    assert str(path) in line and "malformed TOML" in line and "line 6" in line, line  # [grid is line 6


def test_missing_case_file(tmp_path, capsys):
    path = tmp_path / "no-such-case.toml"
    assert main(["evaluate", str(path)]) == 2
    line = _error_line(capsys)
    assert str(path) in line and "cannot read" in line, line


def test_bad_input_end_to_end_has_no_traceback(tmp_path):
    path = tmp_path / "sigma.toml"
    path.write_text(GOOD.replace("sigma = 0.01", "sigma = 0.0"))
    result = _run("evaluate", str(path))
    assert result.returncode == 2
    assert result.stdout == ""
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == ["oed: error: sensors[0].sigma: must be > 0.0, got 0.0"]


# -- plot -------------------------------------------------------------------------

def test_plot_writes_a_png(tmp_path, capsys):
    out = tmp_path / "x.png"
    assert main(["plot", str(ROOT / "cases" / "table1_case4.toml"), "-o", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 10_000


def test_a_case_file_that_is_not_utf8_is_named(tmp_path, capsys):
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe\x00model")
    assert main(["evaluate", str(path)]) == 2
    line = _error_line(capsys)
    assert str(path) in line and "UTF-8" in line, line


def test_plot_time_outside_the_horizon_names_the_option(tmp_path, capsys):
    path = tmp_path / "good.toml"
    path.write_text(GOOD)
    assert main(["plot", str(path), "--time", "5", "-o", str(tmp_path / "x.png")]) == 2
    assert _error_line(capsys).startswith("oed: error: --time: must lie in [0, 1.0]")


def test_plot_creates_the_output_folder(tmp_path, capsys):
    path = tmp_path / "good.toml"
    path.write_text(GOOD)
    out = tmp_path / "new" / "folder" / "x.png"
    assert main(["plot", str(path), "-o", str(out)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_run_into_an_existing_file_names_the_option(tmp_path, capsys):
    path = tmp_path / "good.toml"
    path.write_text(GOOD)
    taken = tmp_path / "taken"
    taken.write_text("")
    assert main(["run", "--no-search", str(path), "-q", "-o", str(taken)]) == 2
    assert _error_line(capsys).startswith("oed: error: --output: ")


def test_run_criterion_override_is_validated(tmp_path, capsys):
    path = tmp_path / "good.toml"
    path.write_text(GOOD)
    assert main(["run", "--no-search", str(path), "-q", "--criterion", "Q", "-o", str(tmp_path / "out")]) == 2
    assert _error_line(capsys).startswith("oed: error: design.criterion: unknown criterion 'Q'")


def test_a_plans_details_are_the_planners_lines_and_its_other_tables_follow(capsys):
    """`oed run` prints the planner's own lines on the plan (`Plan.details`) and then each other table of its info,
    not the tables its lines already tell."""
    from oed.cli import _print_plan_info
    from oed.core.geometry import Window
    from oed.design.planner import Plan
    from oed_pyomo.planner import plan_details

    info = {"region": {"inside": True}, "nlp_size": {"variables": 120, "constraints": 80},
            "collocation": {"scheme": "LAGRANGE-RADAU", "nfe": 6, "ncp": 3, "points": 19}, "solver": "ipopt"}
    details = plan_details(info)
    assert details.told == {"nlp_size", "collocation", "solver"}
    plan = Plan(Window(0.0, 1.0), np.linspace(0, 1, 3), ("s1",), ("sensor",), (np.zeros((3, 2)),),
                (np.zeros((3, 2)),), np.zeros((1, 3, 2)), np.ones(3), "D", "ok", True, 1, np.eye(3), np.eye(3),
                {}, {}, info=info, details=details)
    _print_plan_info(plan)
    printed = capsys.readouterr().out.splitlines()
    assert printed == ["collocation: LAGRANGE-RADAU, 6 elements x 3 points",
                       "NLP: 120 variables, 80 constraints (ipopt)", "region: inside True"]
