"""Table 1's case files, the joint cases, `oed run` on actuator designs, and bad input before any solve.

The case files are checked against section 6.2 as printed (sensor setups,
theta^0, eq. 54, eqs. 55-56); the arc of setup 5 against its own definition
(our choice: a quarter circle at constant speed). One cell runs end to end
through `oed run` on a coarse grid in the default suite; the full cells are
slow tests, checked against the structure of the exact FIM (stacked actuators).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

import oed
from oed.cases.case import read_design
from oed.cli import main
from support import given_actuators_case, modal_g_error

ROOT = Path(__file__).resolve().parent.parent
TABLE1 = ROOT / "cases" / "table1"
SETUP_SENSORS = {1: [[0.5, 0.5]], 2: [[0.2, 0.8]], 3: [[0.1, 0.7], [0.5, 0.2], [0.6, 0.4]]}


@pytest.mark.parametrize("setup", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("actuators", [1, 2, 3])
def test_table1_case_files_are_section_6_2(setup, actuators):
    case = oed.load_case(TABLE1 / f"case{setup}_{actuators}act.toml")
    np.testing.assert_array_equal(case.theta, [0.1, -0.05, 0.2])
    assert case.model.forcing == "none" and case.horizon == 1.0
    assert len(case.actuators) == actuators
    assert all(a.amplitude == 1000.0 and a.width == 50.0 for a in case.actuators)  # eq. 54
    assert case.design.optimize == ("actuators",)
    designed = [v for v in read_design(case, case.registry).vehicles if v.designed]
    assert len(designed) == actuators and all(v.role == "actuator" and not v.fixed_start for v in designed)
    assert all(type(v.dynamics).__name__ == "SingleIntegrator" and v.dynamics.max_speed == 0.7 for v in designed)
    assert all(s.sigma == 1.0 for s in case.sensors)
    if setup in SETUP_SENSORS:
        assert [s.path.points[0].tolist() for s in case.sensors] == SETUP_SENSORS[setup]
        assert all(s.path.is_static for s in case.sensors)
    else:
        line = case.sensors[0].path
        np.testing.assert_allclose(line.position([0.0, 0.5, 1.0]), [[0.1, 0.2], [0.35, 0.45], [0.6, 0.7]])
        assert len(case.sensors) == (1 if setup == 4 else 2)


def test_setup_5_arc_is_a_quarter_circle_at_constant_speed():
    arc = oed.load_case(TABLE1 / "case5_1act.toml").sensors[1].path
    radius = np.linalg.norm(arc.points - 0.5, axis=1)
    np.testing.assert_allclose(radius, 0.4, atol=1e-12)
    np.testing.assert_allclose(arc.points[0], [0.9, 0.5], atol=1e-12)
    np.testing.assert_allclose(arc.points[-1], [0.5, 0.9], atol=1e-12)
    angle = np.unwrap(np.arctan2(arc.points[:, 1] - 0.5, arc.points[:, 0] - 0.5))
    np.testing.assert_allclose(np.diff(angle) / np.diff(arc.times), math.pi / 2, rtol=1e-9)  # counter-clockwise
    # the chord between samples stays within 0.4 (1 - cos(pi/200)) of the circle
    mid = (arc.points[1:] + arc.points[:-1]) / 2
    assert 0.4 - np.linalg.norm(mid - 0.5, axis=1).min() <= 0.4 * (1 - math.cos(math.pi / 200)) + 1e-12


def test_generator_reproduces_the_committed_case_files(tmp_path, monkeypatch):
    sys.path.insert(0, str(TABLE1))
    try:
        import generate
    finally:
        sys.path.remove(str(TABLE1))
    monkeypatch.setattr(generate, "HERE", tmp_path)
    generate.main()
    for path in TABLE1.glob("case*_*act.toml"):
        assert (tmp_path / path.name).read_text() == path.read_text(), path.name


@pytest.mark.parametrize("name", ["fig2a_sensors_1act", "fig2a_sensors_2act", "wave_1act"])
def test_joint_cases_design_both_roles(name):
    case = oed.load_case(ROOT / "cases" / "joint" / f"{name}.toml")
    problem = oed.design_problem(case)
    roles = [v.role for v in problem.designed]
    assert roles.count("sensor") == 3 and roles.count("actuator") >= 1
    np.testing.assert_allclose([v.start() for v in problem.of_role("sensor")], [[0.1, 0.1], [0.1, 0.5], [0.1, 0.9]])
    assert all(v.fixed_start for v in problem.of_role("sensor")) and not any(
        v.fixed_start for v in problem.of_role("actuator"))


# -- oed run, end to end -----------------------------------------------------------------------

def coarse_cell(tmp_path, setup=1, actuators=2, planner='name = "pyomo_modal"\nmodes = 12\nnfe = 4\nstarts = 2\n'
                'polish_segments = 6', extra_design=""):
    text = (TABLE1 / f"case{setup}_{actuators}act.toml").read_text()
    text = text.replace('actuator_width = 50.0        # eq. 54', 'actuator_width = 50.0\nnx = 12\nnt = 20')
    text = text.replace('[design.planner]\nname = "pyomo_modal"', "[design.planner]\n" + planner)
    text = text.replace('[design.actuators]\n', '[design.actuators]\n' + extra_design)
    path = tmp_path / f"cell{setup}_{actuators}.toml"
    path.write_text(text)
    return path


def test_oed_run_one_cell_end_to_end(tmp_path, capsys):
    path = coarse_cell(tmp_path)
    code = main(["run", "--no-search", str(path), "-o", str(tmp_path / "out"), "--json", "-q"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert out["status"] == "Solve_Succeeded" and out["optimal"]
    assert set(out["trajectories"]["actuators"]) == {"a1", "a2"}  # the designed actuators, in the JSON
    assert out["trajectories"]["sensors"] == {}
    assert out["projected_gradient_norm"] is not None
    assert out["projected_gradient_norm"] <= 1e-3 * out["info"]["reduced_space"]["gradient_norm"]
    # the design's paths as given paths of a case, through `oed evaluate` (the model's own solve and eq. 8,
    # no planner): the same Psi_D as the run's high-fidelity value
    given = given_actuators_case(path, out["trajectories"], tmp_path / "given.toml")
    assert main(["evaluate", str(given), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["criteria"]["D"] == pytest.approx(out["criteria_hifi"]["D"], rel=1e-9)
    # the reported truncation error of the 12-mode model, measured again here along the final paths (the report's
    # are the NLP's paths before the polish): the same size, and more modes make it smaller
    reported = out["info"]["reduced_model"]["modal_g_error"]
    measured = {modes: modal_g_error(given, modes) for modes in (12, 48)}
    assert 0.5 < measured[12] / reported < 2 and measured[48] < measured[12] / 5, (reported, measured)
    assert out["info"]["spread"]["distinct_optima"] >= 1
    # the design the run folder keeps (design.json, what a later `oed evaluate` or report reads) is the design
    # reported: its paths, through the model's own solve and eq. 8, give the run's Psi_D
    saved = json.loads((tmp_path / "out" / "design.json").read_text())["trajectories"]
    kept = given_actuators_case(path, saved, tmp_path / "kept.toml")
    assert main(["evaluate", str(kept), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["criteria"]["D"] == pytest.approx(out["criteria_hifi"]["D"], rel=1e-9)


def test_oed_run_prints_the_reduced_model_error_and_the_gradient_norm(tmp_path, capsys):
    path = coarse_cell(tmp_path, setup=2, actuators=1)
    assert main(["run", "--no-search", str(path), "-o", str(tmp_path / "out")]) == 0
    text = capsys.readouterr().out
    assert "projected_gradient_norm:" in text
    assert "reduced_model: formulation balanced" in text and "nlp_g_error" in text and "fim_error" in text
    assert "distinct local optima" in text


def test_oed_run_reduced_space_with_constraints(tmp_path, capsys):
    """min_distance between actuators and to the sensor, checked by the run at 2001 times and here at 20001."""
    path = coarse_cell(tmp_path, planner='name = "reduced_space"\nsegments = 6\nstarts = 1\nsolver = "ipopt"',
                       extra_design="min_distance = 0.3\nmin_distance_to_sensors = 0.2\n")
    assert main(["run", "--no-search", str(path), "-o", str(tmp_path / "out"), "--json", "-q"]) == 0
    out = json.loads(capsys.readouterr().out)
    traj = out["trajectories"]
    t = np.linspace(0, 1, 20001)
    a1, a2 = (oed.core.geometry.Path(traj["times"], traj["actuators"][n]).position(t) for n in ("a1", "a2"))
    assert np.linalg.norm(a1 - a2, axis=1).min() >= 0.3 * (1 - 1e-9)
    for a in (a1, a2):
        assert np.linalg.norm(a - [0.5, 0.5], axis=1).min() >= 0.2 * (1 - 1e-9)
    assert out["info"]["constraints"]["feasible"] is True


BAD = {
    "an actuator outside the domain": (('static = [0.3, 0.3]', 'static = [1.3, 0.3]'), "actuators[0].static"),
    "amplitude <= 0": (('name = "a1"\n', 'name = "a1"\namplitude = 0.0\n'), "actuators[0].amplitude"),
    "width <= 0": (('name = "a1"\n', 'name = "a1"\nwidth = -50.0\n'), "actuators[0].width"),
    "more actuators than the region separates": (
        ('[design.actuators]\n', '[design.actuators]\nmin_distance = 1.04\n'), "design.actuators.min_distance"),
    "a model amplitude <= 0": (('actuator_amplitude = 1000.0', 'actuator_amplitude = -1.0'), "model.actuator_amplitude"),
}


@pytest.mark.parametrize("what", list(BAD))
def test_bad_actuator_input_exits_2_naming_the_field_before_any_solve(what, tmp_path, capsys, monkeypatch):
    (old, new), field = BAD[what]
    text = (TABLE1 / "case1_3act.toml").read_text()
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))

    def no_solve(*args, **kwargs):
        raise AssertionError("a PDE solve started before the input was checked")

    monkeypatch.setattr("oed_diffusion.model.Diffusion2D.solve", no_solve)
    assert main(["run", "--no-search", str(path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"oed: error: {field}:"), err


# -- the full cells (slow) -------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("setup", [1, 2])
def test_full_cell_single_sensor_stacks_the_actuators(setup, tmp_path, capsys):
    """The full one-actuator cell: a stationary point of the full PDE's Psi (projected gradient), and two
    actuators on its path give M = 4 M_1 exactly (the field is linear in the source), so
    Psi_D(2 stacked) = Psi_D(1) - 3 log 4: checked by `oed evaluate` on the one-actuator design's path.
    (The two-actuator cell is not run here: its optimum is at least that good by construction, as its
    last start is that stacked design.)"""
    one = main(["run", "--no-search", str(TABLE1 / f"case{setup}_1act.toml"), "-o", str(tmp_path / "one"), "--json", "-q"])
    first = json.loads(capsys.readouterr().out)
    assert one == 0
    assert first["projected_gradient_norm"] <= 1e-3 * first["info"]["reduced_space"]["gradient_norm"]
    (a1_path,) = first["trajectories"]["actuators"].values()
    stacked = {"times": first["trajectories"]["times"], "actuators": {"a1": a1_path, "a2": a1_path}}
    given = given_actuators_case(TABLE1 / f"case{setup}_2act.toml", stacked, tmp_path / "stacked.toml")
    assert main(["evaluate", str(given), "--json"]) == 0
    psi_stacked = json.loads(capsys.readouterr().out)["criteria"]["D"]
    assert psi_stacked == pytest.approx(first["criteria_hifi"]["D"] - 3 * math.log(4), abs=1e-9)


def test_max_separation_known_values():
    """The largest minimum distance of n points in the unit square (known optima: Schaer 1965 and others)."""
    from oed.core.packing import max_separation

    known = {2: math.sqrt(2), 3: math.sqrt(6) - math.sqrt(2), 4: 1.0, 5: math.sqrt(2) / 2, 6: 0.600925212577}
    for n, value in known.items():
        assert max_separation([0, 0], [1, 1], n) == pytest.approx(value, rel=1e-6)
    assert max_separation([0, 0], [1, 1], 1) == math.inf
    # beyond MAX_EXACT only the (weaker) area bound: never below the true value (0.5176 for 8 points)
    assert max_separation([0, 0], [1, 1], 8) >= 0.5176


def test_pyomo_modal_designs_sensors_and_actuators_jointly(tmp_path, capsys):
    """The "modal" formulation: the collocated modal states carry the actuator's effect and the sensors read
    them at their positions. Checked against the full PDE: the plan's Psi_D at high fidelity beside the NLP's,
    the reduced model's errors, and the gain over the case as given (every vehicle at rest at its start)."""
    text = (ROOT / "cases" / "joint" / "fig2a_sensors_1act.toml").read_text()
    text = text.replace("actuator_width = 50.0        # eq. 54", "actuator_width = 50.0\nnx = 12\nnt = 20")
    text = text.replace('name = "reduced_space"\nsolver = "slsqp"',
                        'name = "pyomo_modal"\nmodes = 10\nnfe = 4\nstarts = 1\npolish = ""')
    path = tmp_path / "joint.toml"
    path.write_text(text)
    assert main(["evaluate", str(path), "--json"]) == 0
    at_rest = json.loads(capsys.readouterr().out)["criteria"]["D"]
    assert main(["run", "--no-search", str(path), "-o", str(tmp_path / "out"), "--json", "-q"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "Solve_Succeeded" and out["optimal"]
    model = out["info"]["reduced_model"]
    assert model["formulation"] == "modal" and 0 < model["fim_error"] < 0.1
    assert out["criteria_hifi"]["D"] == pytest.approx(out["criteria_nlp"]["D"], abs=0.1)  # measured 0.02
    assert out["criteria_hifi"]["D"] < at_rest - 10  # measured -30.4 against -11.5: e^19 times det M
    traj = out["trajectories"]
    for role, names in (("sensors", ("s1", "s2", "s3")), ("actuators", ("a1",))):
        assert set(traj[role]) == set(names)
        for name in names:
            points = np.asarray(traj[role][name])
            assert np.ptp(points, axis=0).max() > 0.05  # every vehicle moved
            velocity = np.diff(points, axis=0) / np.diff(traj["times"])[:, None]
            assert np.abs(velocity).max() <= 0.7 * (1 + 1e-5)  # |u_k| <= 0.7 (eqs. 51, 56), to Ipopt's tolerance
