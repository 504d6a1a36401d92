"""The Pyomo.dae planners in regions that are not boxes: the log-sum-exp rows and the plans they make.

Truth is shapely's: the exact distance to each convex piece of the region's complement, and exact containment
of every knot and segment (`PolygonDomain.contains_path`), which the rows never call.
"""

from pathlib import Path

import numpy as np
import pytest
import shapely

import oed
from oed.core.geometry import PolygonDomain
from oed_pyomo.regions import RegionRows, checked_in_regions, exterior_pieces

L_SHAPE = [[0.0, 0.0], [1.0, 0.0], [1.0, 0.5], [0.5, 0.5], [0.5, 1.0], [0.0, 1.0]]
ANGLES = np.linspace(0.0, 2 * np.pi, 7)[:-1] + 0.1
HEXAGON = PolygonDomain(0.5 + 0.5 * np.column_stack([np.cos(ANGLES), np.sin(ANGLES)]),
                        [[[0.35, 0.4], [0.65, 0.38], [0.5, 0.65]]])
# a notch that is not convex: its pieces come from a triangulation
ROOT = Path(__file__).resolve().parents[1]
# the planners' own NLPs are what these tests check: the global phase is off
NO_SEARCH = "\n[design.search]\nenabled = false\n"
NOTCHED = PolygonDomain([[0, 0], [4, 0], [4, 4], [3, 4], [3, 1.5], [2, 3], [1, 1.5], [1, 4], [0, 4]])


@pytest.mark.parametrize("region", [PolygonDomain(L_SHAPE), HEXAGON, NOTCHED], ids=["L", "hexagon", "notched"])
def test_the_rows_imply_the_margin_in_shapely_distance_and_the_pieces_are_the_complement(region):
    pieces = exterior_pieces(region)
    box = shapely.box(*region.lower, *region.upper)
    union = shapely.union_all([p.polygon for p in pieces])
    assert union.symmetric_difference(box.difference(region.polygon)).area < 1e-12
    assert all(p.polygon.convex_hull.area - p.polygon.area < 1e-12 for p in pieces)
    margin = 0.02 * np.linalg.norm(np.array(region.upper) - np.array(region.lower))
    rows = RegionRows.of(region, margin)
    rng = np.random.default_rng(0)
    x = np.array(region.lower) + (np.array(region.upper) - np.array(region.lower)) * rng.random((4000, 2))
    values = rows.values(x)
    for k, piece in enumerate(pieces):
        distance = shapely.distance(piece.polygon, shapely.points(x))
        top = piece.values(x).max(axis=1)
        lse = values[:, k] + margin + np.log(piece.normals.shape[0]) / rows.rho
        # the log-sum-exp lies within log(n)/rho above the max, and the max below the distance to the piece
        assert np.all(lse >= top - 1e-12) and np.all(lse <= top + np.log(piece.normals.shape[0]) / rows.rho + 1e-12)
        outside = distance > 0
        assert np.all(top[outside] <= distance[outside] + 1e-12)
        assert np.all(top[~outside] <= 1e-12)
        # a satisfied row keeps the margin: the implication the planners rely on
        admitted = values[:, k] >= 0
        assert admitted.sum() > 100 and np.all(distance[admitted] >= margin - 1e-12)
    # all rows with margin 0 (and no smoothing) are the region itself
    tops = np.array([p.values(x).max(axis=1) for p in pieces]).T
    clear = np.abs(region.signed_distance(x)) > 1e-9
    np.testing.assert_array_equal((tops.min(axis=1) >= 0)[clear], region.contains(x)[clear])


FIG2A = open(ROOT / "cases/fig2a.toml").read() + ('\n[design.planner]\nname = "pyomo_dae"\nnfe = 10\nncp = 2\nstarts = 1\n'
                                           'cache = false\n') + NO_SEARCH
TRIANGLE = [[0.3, 0.55], [0.5, 0.5], [0.45, 0.72]]  # on the way of two of Fig. 2a's sensors


def crosses(positions, polygon) -> bool:
    segments = shapely.linestrings(np.stack([positions[:-1], positions[1:]], axis=1))
    return bool(np.any(shapely.intersects(segments, polygon.buffer(-1e-9))))


def test_pyomo_dae_keeps_fig2a_sensors_out_of_a_slanted_obstacle_on_every_segment():
    obstacle = shapely.Polygon(TRIANGLE)
    free = oed.optimize(oed.parse_case(FIG2A)).plan
    assert any(crosses(p, obstacle) for p in free.positions)  # without it, the sensors drive through
    text = FIG2A.replace("[design.vehicle]", f"[[design.obstacles]]\npolygon = {TRIANGLE}\n\n[design.vehicle]")
    plan = oed.optimize(oed.parse_case(text)).plan
    assert plan.optimal and plan.info["region"]["segments_inside"]
    assert not any(crosses(p, obstacle) for p in plan.positions)
    distance = min(shapely.distance(obstacle, shapely.points(p)).min() for p in plan.positions)
    # the rows press against it: the nearest collocation point at about the margin (half the longest step at
    # speed 0.7 sqrt 2, 0.033) plus the smoothing (log 3 / rho, 0.008)
    assert 0.033 <= distance <= 0.05
    assert plan.value_hifi > free.value_hifi  # the obstacle costs information


def coarse_lshape_sensors() -> str:
    """cases/fem/lshape_sensors.toml on a coarse P1 mesh, fewer collocation points, one start."""
    text = open(ROOT / "cases/fem/lshape_sensors.toml").read()
    text = text.replace("h = 0.05", 'h = 0.1\nelement = "P1"\nnt = 40')
    head = text.split("[design.planner]")[0]
    planner = 'name = "pyomo_dae"\nnfe = 8\nncp = 2\ndegree = 12\nrank = 6\nstarts = 1\ncache = false\n'
    return head + "[design.planner]\n" + planner + NO_SEARCH


def test_pyomo_dae_plans_fem_sensors_inside_the_l_from_a_surrogate_fitted_inside_it():
    # the FEM solution exists on the mesh only (evaluating it outside raises): the surrogate's fit and its error
    # use points inside the L, and the plan stays inside on every knot and segment
    case = oed.parse_case(coarse_lshape_sensors())
    plan = oed.optimize(case).plan
    domain = PolygonDomain(L_SHAPE)
    assert plan.optimal
    for positions in plan.positions:
        assert domain.contains_path(positions, 1e-8).all()
    assert plan.info["region"]["segments_inside"] and plan.info["region"]["min_distance_dense"] >= 0
    surrogate = plan.info["surrogate"]
    grid = (np.arange(37) + 0.5) / 37
    inside = domain.contains(np.array([[a, b] for a in grid for b in grid]), 0.0).sum()
    assert surrogate["check_points"] == inside * (8 * 2 + 1)  # every check point in the L, at the 17 collocation times
    assert plan.value_hifi == pytest.approx(plan.value_model, abs=0.2)  # the NLP's Psi against the FEM's


def test_pyomo_modal_keeps_a_free_actuator_out_of_an_obstacle_polygon():
    text = open(ROOT / "cases/table1/case3_1act.toml").read()
    text = text.replace("actuator_width = 50.0        # eq. 54", "actuator_width = 50.0\nnx = 12\nnt = 20")
    text = text.replace('[design.planner]\nname = "pyomo_modal"',
                        '[design.planner]\nname = "pyomo_modal"\nmodes = 12\nnfe = 6\nstarts = 1\npolish = ""')
    wedge = [[0.3, 0.45], [0.5, 0.4], [0.42, 0.6]]  # on the way the actuator takes without it
    text = text.replace("[design.actuators]\n", f"[[design.obstacles]]\npolygon = {wedge}\n\n[design.actuators]\n")
    plan = oed.optimize(oed.parse_case(text)).plan
    assert plan.optimal and plan.info["region"]["segments_inside"]
    assert not crosses(plan.positions[0], shapely.Polygon(wedge))
    assert shapely.distance(shapely.Polygon(wedge), shapely.points(plan.positions[0][:1]))[0] > 0.05  # free start too


def test_the_online_loop_re_plans_by_pyomo_dae_inside_the_l(tmp_path):
    # every re-plan starts where the vehicles are (the start rows switched off) and stays inside the L
    import json

    from oed.cli import main

    text = open(ROOT / "cases/fem/online_lshape.toml").read()
    head, rest = text.split("[design.planner]")
    text = (head + '[design.search]\nstarts = 12\nsegments = 5\nconverge = 3\nhops = 0\n\n'  # a small first global phase
            + '[design.planner]\nname = "pyomo_dae"\nnfe = 8\nncp = 2\ndegree = 12\nrank = 6\nstarts = 1\n\n'
            + rest[rest.index("[online]"):])
    case = tmp_path / "online_l.toml"
    case.write_text(text)
    assert main(["online", str(case), "-o", str(tmp_path / "out"), "--no-plot", "-q"]) == 0
    record = json.loads((tmp_path / "out" / "online.json").read_text())
    statuses = [plan["status"] for plan in record["plans"]]  # the first plan and the three re-plans
    assert len(statuses) == 4 and all(s == "Solve_Succeeded" for s in statuses)
    data = np.load(tmp_path / "out" / "online.npz")
    domain = PolygonDomain(L_SHAPE)
    for path in data["path_positions"]:  # the executed paths, knots and segments
        assert domain.contains_path(path, 1e-8).all()


def test_a_plan_cutting_the_corner_between_collocation_points_is_reported_and_rechecked_inside():
    from types import SimpleNamespace

    domain = PolygonDomain(L_SHAPE)
    vehicle = SimpleNamespace(name="s1", region=domain)
    times = np.array([0.0, 0.5, 1.0])
    positions = np.array([[[0.25, 0.9], [0.45, 0.6], [0.6, 0.45]]])  # knots inside, the last segment cuts the corner
    assert domain.contains(positions[0]).all() and not domain.contains_path(positions[0]).all()
    result = SimpleNamespace(status="Solve_Succeeded", optimal=True)
    along, report, status, optimal = checked_in_regions([vehicle], times, positions, result)
    assert report["knots_inside"] and not report["segments_inside"] and report["vehicles_outside"] == ["s1"]
    assert not optimal and "leaves its region by up to" in status and report["min_distance_dense"] < 0
    assert domain.contains(along.positions[0], 1e-9).all()  # the re-check reads the field inside only
    inside = positions.copy()
    inside[0, 2] = [0.45, 0.3]
    along, report, status, optimal = checked_in_regions([vehicle], times, inside, result)
    assert report["segments_inside"] and optimal and status == "Solve_Succeeded"
    np.testing.assert_array_equal(along.positions, inside)  # re-checked as planned
