"""Vehicles in regions that are not boxes: the L-shaped domain, obstacle polygons, and who may plan there.

Truth is the Domain's own exact containment (`contains_path`: shapely's covered_by on every segment), which the
planner's signed-distance rows never call: a row set that admitted a corner-cutting path would fail here.
"""

from pathlib import Path as FilePath

import numpy as np
import pytest

import oed
from oed.core.geometry import Path, PolygonDomain, Window
from oed.errors import InputError

FEM_CASES = FilePath(__file__).resolve().parents[1] / "cases" / "fem"
L_SHAPE = [[0.0, 0.0], [1.0, 0.0], [1.0, 0.5], [0.5, 0.5], [0.5, 1.0], [0.0, 1.0]]


def coarse_lshape(extra: str = "", planner: str = 'name = "reduced_space"\nsolver = "slsqp"\nsegments = 4\nstarts = 1\nmax_iter = 40\n') -> str:
    text = (FEM_CASES / "lshape_actuator.toml").read_text()
    text = text.replace("h = 0.04", 'h = 0.12\nelement = "P1"\nnt = 40')
    head, _ = text.split("[design.planner]")
    return head.replace("[design.actuators]", extra + "[design.actuators]") + "[design.planner]\n" + planner


def feasible_set(problem, segments=4, subdivisions=4):
    from oed_adjoint.feasible import FeasibleSet

    starts = problem.starts()
    return FeasibleSet(problem, Window(0.0, 1.0), segments, subdivisions, np.ones(len(starts), bool), starts)


def test_a_path_cutting_the_corner_of_the_l_breaks_the_region_rows_and_one_inside_keeps_them():
    problem = oed.design_problem(oed.parse_case(coarse_lshape()))
    feasible = feasible_set(problem)
    domain = PolygonDomain(L_SHAPE)
    # knots all inside the L, but the segment (0.4, 0.9) -> (0.9, 0.4) crosses the missing quarter
    cutting = np.array([[0.25, 0.9], [0.4, 0.9], [0.9, 0.4], [0.9, 0.2], [0.6, 0.2]])
    assert domain.contains(cutting).all() and not domain.contains_path(cutting).all()
    assert feasible.wall_values(cutting.ravel()).min() < 0
    around = np.array([[0.25, 0.9], [0.25, 0.6], [0.3, 0.3], [0.6, 0.25], [0.9, 0.25]])
    assert domain.contains_path(around).all() and feasible.wall_values(around.ravel()).min() >= 0
    # soundness on random paths: rows satisfied => every knot and segment inside (exact containment)
    rng = np.random.default_rng(3)
    admitted = 0
    for _ in range(300):
        knots = np.vstack([[0.25, 0.9], rng.uniform(0, 1, (4, 2))])
        if feasible.wall_values(knots.ravel()).min() >= 0:
            admitted += 1
            assert domain.contains_path(knots).all()
    assert admitted > 0


def test_the_region_rows_jacobian_matches_finite_differences():
    feasible = feasible_set(oed.design_problem(oed.parse_case(coarse_lshape())))
    z = np.array([[0.25, 0.9], [0.3, 0.62], [0.42, 0.45], [0.7, 0.33], [0.8, 0.1]]).ravel()
    jac = feasible.wall_jacobian(z)
    step = 1e-6
    numeric = np.column_stack([(feasible.wall_values(z + step * e) - feasible.wall_values(z - step * e)) / (2 * step)
                               for e in np.eye(z.size)])
    np.testing.assert_allclose(jac, numeric, atol=1e-6)


def test_any_guess_is_made_admissible_in_the_l_for_the_planner_and_the_global_phase():
    from oed.design.search import Knots

    problem = oed.design_problem(oed.parse_case(coarse_lshape()))
    domain = PolygonDomain(L_SHAPE)
    feasible = feasible_set(problem)
    space = Knots(problem, Window(0.0, 1.0), 4)
    rng = np.random.default_rng(5)
    for _ in range(20):
        guess = np.vstack([[0.25, 0.9], rng.uniform(0, 1, (4, 2))])
        repaired = feasible.positions(feasible.admissible(guess.ravel()))[0]
        assert domain.contains_path(repaired).all() and feasible.wall_values(repaired.ravel()).min() >= 0
        assert domain.contains_path(space.feasible(guess[None])[0]).all()


def test_the_reduced_space_plan_in_the_l_stays_inside_on_every_knot_and_segment():
    # the actuator starts in the upper leg and a sensor sits at the far end of the lower one: the plan has to
    # go round the corner (the straight way from its start to its end crosses the missing quarter)
    text = coarse_lshape(planner='name = "reduced_space"\nsolver = "slsqp"\nsegments = 8\nstarts = 1\nmax_iter = 60\n')
    text = text.replace("[[0.25, 0.9], [0.25, 0.25], [0.9, 0.25]]", "[[0.45, 0.7], [0.25, 0.25]]")
    text = text.replace("static = [0.2, 0.8]", "static = [0.9, 0.1]")
    plan = oed.optimize(oed.parse_case(text), search=None).plan
    knots = plan.positions[0]
    domain = PolygonDomain(L_SHAPE)
    assert plan.optimal and domain.contains_path(knots, 1e-8).all()
    assert not domain.contains_path(knots[[0, -1]]).all()  # the shortcut would leave the L
    assert plan.info["reduced_space"]["active_constraints"]["region"] >= 1  # it presses against the corner
    # checked densely too: at 2001 times the distance outside is at most the feasibility tolerance
    assert plan.info["constraints"]["feasible"] and plan.info["constraints"]["segments_inside"]
    assert plan.info["reduced_space"]["psi"] < plan.info["reduced_space"]["psi_start"]


OBSTACLE = '[[design.obstacles]]\npolygon = [[0.1, 0.4], [0.4, 0.4], [0.4, 0.45], [0.1, 0.45]]\n\n'


def test_an_obstacle_polygon_is_cut_out_of_the_region_and_a_box_only_planner_refuses_it():
    from oed_adjoint.planner import ReducedSpacePlanner

    class BoxOnly(ReducedSpacePlanner):  # a third party's planner that keeps vehicles in a box only
        keeps_paths_in_nonconvex_regions = False

    text = coarse_lshape(OBSTACLE, planner='name = "reduced_space"\n')
    problem = oed.design_problem(oed.parse_case(text))
    region = problem.designed[0].region
    assert not region.contains(np.array([[0.2, 0.42]]))[0] and region.contains(np.array([[0.2, 0.3]]))[0]
    with pytest.raises(InputError) as info:
        BoxOnly().check_regions(problem)
    assert info.value.field == "design.actuators.region"
    assert "BoxOnly" in str(info.value) and "keeps_paths_in_nonconvex_regions" in str(info.value)
    # pyomo_modal keeps paths in such regions, but fits its reduced model on the region's bounding box, where
    # the FEM model has no field: refused, naming the region and the planner to use
    modal = coarse_lshape(OBSTACLE, planner='name = "pyomo_modal"\n')
    with pytest.raises(InputError) as info:
        oed.optimize(oed.parse_case(modal))
    assert info.value.field in ("design.planner", "design.actuators.region") and "reduced_space" in str(info.value)
    ipopt = coarse_lshape(OBSTACLE, planner='name = "reduced_space"\nsolver = "ipopt"\n')
    with pytest.raises(InputError) as info:
        oed.optimize(oed.parse_case(ipopt), search=None)
    assert info.value.field == "design.planner.solver" and "slsqp" in str(info.value)


@pytest.mark.parametrize("polygon, field, words", [
    ("[[0.1, 0.1], [0.2, 0.1]]", "design.obstacles[0].polygon", "at least 3"),
    ("[[0.1, 0.1], [0.3, 0.3], [0.3, 0.1], [0.1, 0.3]]", "design.obstacles[0].polygon", "simple polygon"),
    ("[[2.0, 2.0], [3.0, 2.0], [3.0, 3.0]]", "design.obstacles[0].polygon", "outside"),
    ("[[0.2, -0.1], [0.3, -0.1], [0.3, 1.1], [0.2, 1.1]]", "design.obstacles", "connected"),
])
def test_bad_obstacles_name_their_field(polygon, field, words):
    text = coarse_lshape(f"[[design.obstacles]]\npolygon = {polygon}\n\n")
    with pytest.raises(InputError) as info:
        oed.design_problem(oed.parse_case(text))
    assert info.value.field == field and words in str(info.value)


#: a small global phase for the first plan (the case's default is `oed run`'s, 200 starts): the test stays short
SMALL_SEARCH = "[design.search]\nstarts = 12\nsegments = 5\nconverge = 3\nhops = 0\n\n"


def test_the_online_loop_in_the_l_keeps_its_mobile_sensors_inside(tmp_path):
    from oed.cli import main

    text = (FEM_CASES / "online_lshape.toml").read_text().replace("[design.planner]", SMALL_SEARCH + "[design.planner]")
    (tmp_path / "online_l.toml").write_text(text)
    assert main(["online", str(tmp_path / "online_l.toml"), "-o", str(tmp_path / "out"), "--no-plot", "-q"]) == 0
    data = np.load(tmp_path / "out" / "online.npz")
    domain = PolygonDomain(L_SHAPE)
    for path in data["path_positions"]:  # the executed paths, knots and segments
        assert domain.contains_path(path, 1e-8).all()
    assert domain.contains(data["data_positions"]).all()


def test_the_reduced_space_plan_keeps_out_of_an_obstacle_polygon_on_its_way():
    import shapely

    # a wall across the left leg between the actuator's start and the lower leg, open on its right
    wall = [[0.0, 0.45], [0.35, 0.45], [0.35, 0.5], [0.0, 0.5]]
    text = coarse_lshape(f"[[design.obstacles]]\npolygon = {wall}\n\n",
                         planner='name = "reduced_space"\nsolver = "slsqp"\nsegments = 8\nstarts = 1\nmax_iter = 60\n')
    text = text.replace("[[0.25, 0.9], [0.25, 0.25], [0.9, 0.25]]", "[[0.15, 0.7], [0.25, 0.25]]")
    text = text.replace("static = [0.2, 0.8]", "static = [0.1, 0.1]")
    plan = oed.optimize(oed.parse_case(text), search=None).plan
    knots = plan.positions[0]
    obstacle = shapely.Polygon(wall)
    segments = shapely.linestrings(np.stack([knots[:-1], knots[1:]], axis=1))
    assert not np.any(shapely.intersects(segments, obstacle.buffer(-1e-9)))  # no segment enters the wall
    assert PolygonDomain(L_SHAPE).contains_path(knots, 1e-8).all() and plan.info["constraints"]["feasible"]
    assert plan.info["reduced_space"]["active_constraints"]["region"] >= 1  # it goes round the end of the wall
