"""Inputs of the third hostile round (benchmarks/hostile_inputs.py, its "third round: inputs" section), each
refused with an InputError naming its field, or handled right, where a test is cheap.

Truth: the stated ranges themselves, array sizes measured on the objects the code builds (a memory estimate
must cover them), and properties of the result (a finer h gives more triangles; a NaN never reaches a FIM).
"""

from __future__ import annotations

from pathlib import Path

import meshio
import numpy as np
import pytest

import oed
from oed.cases.case import case_from_dict
from oed.design.search import MAX_STARTS, Knots, SearchOptions, knots_memory
from oed.errors import InputError

CASE = {
    "model": {"name": "diffusion2d", "theta": [0.1, 0.6, 0.8], "nx": 8, "nt": 10},
    "horizon": {"tf": 1.0},
    "sensors": [{"name": "s1", "static": [0.1, 0.1]}, {"name": "s2", "static": [0.1, 0.9]}],
    "design": {"criterion": "D", "initial_positions": "fixed",
               "vehicle": {"name": "single_integrator", "max_speed": 0.7}},
}


# -- the global phase's sizes -------------------------------------------------------------------------------

def test_starts_beyond_the_bound_are_refused_with_the_range():
    SearchOptions(starts=MAX_STARTS)
    with pytest.raises(InputError, match=rf"search.starts: must be an integer in \[1, {MAX_STARTS}\]"):
        SearchOptions(starts=10**7)


def test_the_segments_estimate_covers_the_dense_rows_the_knots_hold():
    """The estimate of one SLSQP run covers at least the arrays `Knots` builds (rows, Jacobian), measured."""
    problem = oed.design_problem(case_from_dict(CASE))
    for segments in (5, 20, 60):
        space = Knots(problem, problem.window, segments)
        held = space.rows.nbytes + space.jacobian.nbytes
        estimate = knots_memory(len(problem.designed), 2, segments)
        assert held <= estimate <= 40 * held, (segments, held, estimate)


def test_segments_that_need_more_than_the_memory_limit_are_refused_before_allocating(monkeypatch):
    from oed.design.search import global_phase

    monkeypatch.setenv("OED_MEMORY_LIMIT", "64MiB")
    problem = oed.design_problem(case_from_dict(CASE))
    with pytest.raises(InputError, match=r"design.search.segments: .* needs about .* more than the memory limit "
                                         r"of 64 MiB"):
        global_phase(problem, SearchOptions(segments=3000, starts=1))


# -- the FEM model's meshes and sizes -----------------------------------------------------------------------

TRIANGLE = [[0.0, 0.0], [1.0, 0.0], [0.5, 0.9]]  # not axis-parallel: always meshed by Triangle


@pytest.mark.parametrize("h", [0.03, 0.015, 0.004])
def test_triangle_keeps_its_area_bound_below_the_exponent_switch(h):
    """Every triangle within the area bound sqrt(3)/4 h^2 (so at least area / bound of them), for h on both
    sides of 0.0152, where the bound's text once turned to an exponent Triangle does not read."""
    from oed_fem.mesh import polygon_mesh

    mesh = polygon_mesh(TRIANGLE, [], h, "model", mesher="triangle").mesh
    p = mesh.p[:, mesh.t]
    areas = 0.5 * np.abs((p[0, 1] - p[0, 0]) * (p[1, 2] - p[1, 0]) - (p[0, 2] - p[0, 0]) * (p[1, 1] - p[1, 0]))
    bound = np.sqrt(3.0) / 4.0 * h**2
    assert areas.max() <= bound * (1 + 1e-9)
    assert np.isclose(areas.sum(), 0.45) and mesh.t.shape[1] >= 0.45 / bound


def test_triangle_count_grows_as_h_falls():
    from oed_fem.mesh import polygon_mesh

    counts = [polygon_mesh(TRIANGLE, [], h, "model", mesher="triangle").mesh.t.shape[1]
              for h in (0.032, 0.016, 0.008)]
    assert all(3.0 < b / a < 5.0 for a, b in zip(counts, counts[1:])), counts  # ~ h^-2


ROOM = dict(domain="polygon", polygon=[[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]],
            holes=[[[0.6, 0.3], [0.8, 0.3], [0.8, 0.5], [0.6, 0.5]]], nt=4, element="P1")


@pytest.mark.parametrize("options", [dict(n=6, nt=4), dict(h=0.2, nt=4, element="P1"), dict(ROOM, h=0.2),
                                     dict(ROOM, h=0.1, mesher="triangle", element="P2")])
def test_the_estimate_before_meshing_matches_the_mesh(options):
    """Before the mesh is built: the unit square's estimate is the built mesh's (its counts are exact); a
    polygon's is a lower estimate within a factor 2 of the built mesh's (Triangle makes more triangles)."""
    from oed_fem.model import FEMModel

    model = FEMModel(**options)
    before = FEMModel.estimate_before_meshing(model.options, model.spacing).bytes
    after = model.memory_estimate().bytes
    if options.get("domain") != "polygon":
        assert before == after
    else:
        assert 0.5 * after <= before <= 1.05 * after, (before, after)


@pytest.mark.parametrize("options, field", [(dict(n=2000), "model.n"), (dict(ROOM, h=1e-6), "model.h"),
                                            (dict(ROOM, h=2e-3, mesher="triangle"), "model.h")])
def test_a_mesh_beyond_the_memory_limit_is_refused_before_it_is_built(monkeypatch, options, field):
    from oed_fem import mesh as meshes
    from oed_fem.model import FEMModel

    def never(*args, **kwargs):
        raise AssertionError("meshed before the estimate refused it")

    for name in ("unit_square", "polygon_mesh"):
        monkeypatch.setattr(meshes, name, never)
    monkeypatch.setenv("OED_MEMORY_LIMIT", "1GiB")
    with pytest.raises(InputError, match=rf"^{field}, model.nt, model.element: .* estimated before meshing.* more "
                                         rf"than the memory limit of 1 GiB"):
        FEMModel(**options)


def _mesh_file(path):
    """The unit square in 2 x 4 x 4 triangles, written by meshio."""
    from oed_fem.mesh import unit_square

    mesh = unit_square(4).mesh
    meshio.write(path, meshio.Mesh(np.vstack([mesh.p, np.zeros(mesh.p.shape[1])]).T, [("triangle", mesh.t.T)]))
    return mesh.t.shape[1]


FILE_CASE = """\
[model]
name = "fem"
domain = "file"
mesh_file = "{mesh}"
element = "P1"
nt = 4
[[sensors]]
static = [0.5, 0.5]
"""


def test_a_relative_mesh_file_is_read_from_the_case_files_folder(tmp_path, monkeypatch):
    (tmp_path / "case").mkdir()
    (tmp_path / "elsewhere").mkdir()
    triangles = _mesh_file(tmp_path / "case" / "square.vtk")
    (tmp_path / "case" / "c.toml").write_text(FILE_CASE.format(mesh="square.vtk"))
    monkeypatch.chdir(tmp_path / "elsewhere")
    case = oed.load_case(tmp_path / "case" / "c.toml")
    assert case.model.mesh.mesh.t.shape[1] == triangles == 32
    assert case.model_options["mesh_file"] == str(tmp_path / "case" / "square.vtk")  # rebuilt from any folder


def test_a_fifo_as_mesh_file_is_refused_unread(tmp_path):
    import os

    os.mkfifo(tmp_path / "mesh.vtk")
    (tmp_path / "c.toml").write_text(FILE_CASE.format(mesh="mesh.vtk"))
    with pytest.raises(InputError, match=r"model.mesh_file: cannot read .*mesh.vtk.*: it is not a regular file"):
        oed.load_case(tmp_path / "c.toml")


def test_a_reaction_beyond_the_coefficient_bound_is_refused_with_the_range():
    from oed_fem.model import FEMModel

    with pytest.raises(InputError, match=r"model.reaction: must be a finite number >= -1000000.0 and <= 1000000.0 "):
        FEMModel(n=4, nt=4, reaction=1e308)
    with pytest.raises(InputError, match=r"model.wind\[0\]: must be a finite number >= -1000000.0 and <= 1000000.0 "):
        FEMModel(n=4, nt=4, wind=[-2e6, 0.0])


def test_reduced_space_segments_beyond_the_memory_limit_are_refused_at_setup(monkeypatch):
    from oed_adjoint.planner import ReducedSpacePlanner

    monkeypatch.setenv("OED_MEMORY_LIMIT", "256MiB")
    problem = oed.design_problem(case_from_dict(CASE))
    ReducedSpacePlanner(segments=20).setup(problem)
    with pytest.raises(InputError, match=r"design.planner.segments: 100000 segments of 2 vehicle\(s\) need about "
                                         r".* more than the memory limit of 256 MiB"):
        ReducedSpacePlanner(segments=100000).setup(problem)


# -- plugins that break their contract ----------------------------------------------------------------------

TESTS = Path(__file__).resolve().parent
STATIC_CASE = """\
[model]
name = "{model}"
nx = 8
nt = 10
[[sensors]]
static = [0.3, 0.4]
"""


@pytest.fixture
def broken_import(monkeypatch):
    """An entry point whose module fails to import (tests/plugin_broken), beside the real ones."""
    import sys
    from importlib.metadata import EntryPoint, entry_points

    import oed.plugins

    monkeypatch.syspath_prepend(str(TESTS / "plugin_broken"))
    monkeypatch.setattr(sys, "dont_write_bytecode", True)
    real = list(entry_points(group="oed"))
    fake = EntryPoint(name="broken_import", value="oed_broken_plugin.import_fails", group="oed")
    monkeypatch.setattr(oed.plugins, "entry_points", lambda group: [*real, fake] if group == "oed" else [])
    oed.plugins.default_registry.cache_clear()
    yield
    oed.plugins.default_registry.cache_clear()
    for module in [m for m in sys.modules if m.startswith("oed_broken_plugin")]:
        del sys.modules[module]


def test_a_plugin_that_fails_to_import_stops_only_what_uses_it(broken_import, tmp_path, capsys):
    from oed.cli import main

    good, other = tmp_path / "good.toml", tmp_path / "other.toml"
    good.write_text(STATIC_CASE.format(model="diffusion2d"))
    other.write_text(STATIC_CASE.format(model="from_the_broken_plugin"))
    assert main(["evaluate", str(good), "--json"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len([line for line in err if "broken_import" in line]) == 1 and err[0].startswith("[oed] plugin ")
    assert main(["evaluate", str(other)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("oed: error: model.name: unknown model 'from_the_broken_plugin'")
    assert "broken_import" in err[0] and "ModuleNotFoundError" in err[0]


@pytest.fixture(scope="module")
def contract_registry():
    import sys

    sys.path.insert(0, str(TESTS / "plugin_broken"))
    try:
        from oed_broken_plugin import contract
    finally:
        sys.path.remove(str(TESTS / "plugin_broken"))
    return oed.plugins.discover(extra={"contract": contract})


@pytest.mark.parametrize("how, says", [
    ("nan", r"returned a non-finite g \(NaN or inf\) at (\d+) of \1 points"),
    ("shape", r"returned g of shape \(\d+, 2\), expected \(\d+, 3\)"),
    ("transposed", r"returned g of shape \(3, \d+\), expected \(\d+, 3\)"),
    ("dict", r"must return oed.core.model.FieldValues, got dict"),
    ("raises", r"solve raised KeyError: .a bug inside the plugin's solve."),
])
def test_a_model_that_breaks_the_contract_is_named_in_one_line(contract_registry, how, says):
    from oed.errors import PluginError

    case = case_from_dict({"model": {"name": f"{how}2d", "nx": 8, "nt": 10}, "sensors": [{"static": [0.3, 0.4]}]},
                          registry=contract_registry)
    with pytest.raises(PluginError, match=rf"^model '{how}2d' \(oed_broken_plugin.contract.{how.capitalize()}Model\)"
                                          rf": .*{says}") as info:
        oed.evaluate(case)
    assert "\n" not in str(info.value)


# -- the API --------------------------------------------------------------------------------------------------

def test_solution_evaluate_refuses_nan_points_and_points_of_another_dimension():
    solution = case_from_dict(CASE).solve()
    good = solution.evaluate(np.array([[0.5, 0.5]]), np.array([0.5]))
    assert np.all(np.isfinite(good.g))
    with pytest.raises(InputError, match=r"^x: must be finite"):
        solution.evaluate(np.array([[np.nan, 0.5]]), np.array([0.5]))
    with pytest.raises(InputError, match=r"^x: must be an array \(P, 2\) of points of the domain, got shape \(1, 3\)"):
        solution.evaluate(np.array([[0.5, 0.5, 0.5]]), np.array([0.5]))
    with pytest.raises(InputError, match=r"^t: must be an array \(1,\) of times"):
        solution.evaluate(np.array([[0.5, 0.5]]), np.array([0.5, 0.6]))


def test_a_wrongly_shaped_start_state_is_named():
    from oed_adjoint.planner import ReducedSpacePlanner

    problem = oed.design_problem(case_from_dict(CASE))
    planner = ReducedSpacePlanner(segments=4, max_iter=1)
    planner.setup(problem)
    with pytest.raises(InputError, match=r"^start_state: must give one state per designed vehicle \(2: s1, s2\), "
                                         r"got 1"):
        planner.make_step(problem.theta, problem.window, [np.zeros(2)])
    with pytest.raises(InputError, match=r"^start_state\[1\]: the state of s2 must be 2 finite numbers \(x1, x2\), "
                                         r"got shape \(3,\)"):
        planner.make_step(problem.theta, problem.window, [np.zeros(2), np.zeros(3)])


@pytest.mark.parametrize("call, says", [
    (lambda: oed.evaluate(None), r"^case: must be a Case \(oed.load_case, oed.parse_case\) or the path of a case "
                                 r"file, got NoneType"),
    (lambda: oed.optimize(3), r"^case: must be a Case .* got int"),
    (lambda: oed.parse_case(None), r"^text: must be the TOML text of a case \(a str\), got NoneType"),
    (lambda: oed.design_problem([1]), r"^case: must be a Case .* got list"),
])
def test_the_api_names_an_argument_of_the_wrong_kind(call, says):
    with pytest.raises(InputError, match=says):
        call()


def test_the_api_takes_the_path_of_a_case_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(STATIC_CASE.format(model="diffusion2d"))
    by_path, by_case = oed.evaluate(str(path)), oed.evaluate(oed.load_case(path))
    np.testing.assert_array_equal(by_path.fim, by_case.fim)


OPTIMIZE_CASE = dict(CASE, design={**CASE["design"], "planner": {"name": "reduced_space", "segments": 4,
                                                                  "max_iter": 50, "starts": 1}})


@pytest.mark.parametrize("progress", [True, False])
def test_optimize_shows_progress_on_stderr_unless_told_not_to(monkeypatch, capsys, progress):
    import logging

    monkeypatch.setattr(logging.getLogger(), "handlers", [])  # as in a plain script: no logging configured
    oed_log = logging.getLogger("oed")
    for key, value in (("handlers", []), ("level", logging.NOTSET), ("propagate", True)):
        monkeypatch.setattr(oed_log, key, value)
    result = oed.optimize(case_from_dict(OPTIMIZE_CASE), search=None, progress=progress)
    assert result.plan is not None
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("[oed] ")]
    assert (len(lines) >= 1) == progress, err
    assert not logging.getLogger("oed").handlers  # nothing left behind


# -- online ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("every, warned", [(0.001, True), (0.01, False)])
def test_many_online_segments_state_their_cost_before_the_first(caplog, monkeypatch, every, warned):
    import logging

    from oed.closedloop.experiment import build_experiment

    monkeypatch.setattr(logging.getLogger("oed"), "propagate", True)  # to caplog, whatever an earlier CLI test set

    data = dict(CASE, online={"theta_true": [0.15, 0.5, 0.7], "replan_every": every, "sample_every": 0.01})
    case = case_from_dict(data)
    with caplog.at_level(logging.WARNING, logger="oed"):
        build_experiment(case, case.registry, search=None)
    lines = [r.getMessage() for r in caplog.records if "segments, each a re-estimate" in r.getMessage()]
    assert bool(lines) == warned
    if warned:  # 1000 segments at the measured 0.3 to 3 s each
        assert lines[0].startswith("online: 1000 segments") and "expect about 5 to 50 minutes" in lines[0]
