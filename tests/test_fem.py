"""The finite-element model (plugins/oed_fem) against independent truth.

Manufactured solutions give the observed order in L2; sensitivities and the adjoint's actuator
gradients are checked against central finite differences of the solve itself; the basis against
scikit-fem's own evaluation; and on the unit square the FIM against the finite-difference model
within the two models' stated discretization errors.
"""

from pathlib import Path as FilePath

import numpy as np
import pytest

import oed
from oed.core.fim import fisher_information
from oed.core.fleet import Path, Sensor
from oed.errors import InputError
from oed_fem.model import FEMModel, GaussianSource

ROOT = FilePath(__file__).resolve().parents[1]  # the repository: case files are opened from here, not the cwd

THETA = np.array([0.1, 0.6, 0.8])
WIND = (0.3, -0.2)
REACTION = 0.5


def manufactured(theta, wind, reaction):
    """y = t sin(pi x1) sin(pi x2) and the f that makes it solve y_t + b . grad y = div(kappa grad y) - r y + f."""
    pi = np.pi

    def exact(x1, x2, t):
        return t * np.sin(pi * x1) * np.sin(pi * x2)

    def forcing(x1, x2, t):
        u = np.sin(pi * x1) * np.sin(pi * x2)
        u1, u2 = pi * np.cos(pi * x1) * np.sin(pi * x2), pi * np.sin(pi * x1) * np.cos(pi * x2)
        kappa = theta[0] + theta[1] * x1 + theta[2] * x2
        div = kappa * (-2 * pi**2 * u) + theta[1] * u1 + theta[2] * u2
        return u + t * (wind[0] * u1 + wind[1] * u2 - div + reaction * u)

    return exact, forcing


def l2_error(element, n, nt=20):
    exact, forcing = manufactured(THETA, WIND, REACTION)
    model = FEMModel(element=element, n=n, nt=nt, forcing=forcing, wind=list(WIND), reaction=REACTION)
    solution = model.solve(THETA)
    asm = model.assembled()
    # quadrature of degree 6 on every triangle (the assembly's points and weights)
    from skfem import Basis, ElementTriP1

    weights = Basis(model.mesh.mesh, ElementTriP1(), intorder=6).dx.ravel()
    x = asm.xq.T
    values = solution.evaluate(x, np.ones(x.shape[0])).y
    return np.sqrt(np.sum(weights * (values - exact(x[:, 0], x[:, 1], 1.0)) ** 2))


@pytest.mark.parametrize("element, order, meshes", [("P1", 2, (8, 16, 32)), ("P2", 3, (4, 8, 16))])
def test_manufactured_solution_converges_at_the_element_order_in_l2(element, order, meshes):
    # y is linear in t, which Crank-Nicolson integrates with no time error: the error is the space error
    errors = [l2_error(element, n) for n in meshes]
    observed = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert errors[-1] < errors[0] / 10
    np.testing.assert_allclose(observed[-1], order, atol=0.15)


def test_sensitivities_are_the_derivatives_of_the_discrete_solve():
    model = FEMModel(element="P2", n=5, nt=12, wind=[0.4, -0.3], reaction=0.7, unknown=["b1", "b2", "r"])
    source = model.actuator(Path.waypoints([[0.3, 0.6], [0.7, 0.4]], 0.0, 1.0), "a1", {}, "actuators[0]")
    p = np.array([0.1, 0.6, 0.8, 0.4, -0.3, 0.7])
    x = np.array([[0.2, 0.3], [0.55, 0.45], [0.8, 0.7], [0.5, 0.5]])
    t = np.array([0.3, 0.5, 0.75, 1.0])
    base = model.solve(p, actuators=(source,)).evaluate(x, t, gradient=True)
    for j in range(p.size):
        step = 1e-5 * max(1.0, abs(p[j]))
        up, down = p.copy(), p.copy()
        up[j] += step
        down[j] -= step
        hi = model.solve(up, actuators=(source,)).evaluate(x, t, gradient=True)
        lo = model.solve(down, actuators=(source,)).evaluate(x, t, gradient=True)
        scale = np.abs(base.g[:, j]).max()
        np.testing.assert_allclose(base.g[:, j], (hi.y - lo.y) / (2 * step), atol=1e-7 * scale)
        np.testing.assert_allclose(base.dg[:, j], (hi.dy - lo.dy) / (2 * step), atol=1e-6 * np.abs(base.dg[:, j]).max())


def test_spatial_gradients_are_the_derivatives_of_the_values():
    solution = FEMModel(element="P2", n=6, nt=10).solve()
    x = np.array([[0.21, 0.33], [0.62, 0.47], [0.83, 0.71]])
    t = np.full(3, 0.6)
    out = solution.evaluate(x, t, gradient=True)
    for d in range(2):
        e = np.zeros(2)
        e[d] = 1e-6
        hi, lo = solution.evaluate(x + e, t), solution.evaluate(x - e, t)
        np.testing.assert_allclose(out.dy[:, d], (hi.y - lo.y) / 2e-6, rtol=1e-6)
        np.testing.assert_allclose(out.dg[:, :, d], (hi.g - lo.g) / 2e-6, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("element", ["P1", "P2"])
def test_point_values_match_scikit_fems_own_basis(element):
    from skfem import Basis, ElementTriP1, ElementTriP2

    model = FEMModel(element=element, n=7, nt=4)
    asm = model.assembled()
    x = np.random.default_rng(3).random((40, 2))
    cells, values, _ = asm.locate(x)
    basis = Basis(model.mesh.mesh, ElementTriP2() if element == "P2" else ElementTriP1())
    u = np.random.default_rng(4).standard_normal(basis.N)
    np.testing.assert_allclose(np.einsum("pk,pk->p", u[asm.element_dofs[:, cells].T], values),
                               basis.probes(x.T) @ u, atol=1e-12)


def test_adjoint_actuator_gradient_matches_finite_differences():
    model = FEMModel(element="P2", n=6, nt=16, forcing="none", nominal=[0.1, -0.05, 0.2], wind=[0.5, 0.2],
                     unknown=["b1"])
    path = Path(np.array([0.0, 0.5, 1.0]), np.array([[0.3, 0.7], [0.5, 0.5], [0.7, 0.35]]))
    sources = (model.actuator(path, "a1", {}, "a"), model.actuator(Path.static([0.6, 0.6]), "a2", {"width": 30.0}, "b"))
    x = np.array([[0.2, 0.3], [0.5, 0.6], [0.8, 0.4], [0.4, 0.45]])
    t = np.array([0.25, 0.5, 0.8, 1.0])
    rng = np.random.default_rng(0)
    g_bar, y_bar = rng.standard_normal((4, 4)), rng.standard_normal(4)

    def objective(actuators):
        out = model.solve(actuators=actuators).evaluate(x, t)
        return float(np.sum(g_bar * out.g) + y_bar @ out.y)

    gradients = model.solve(actuators=sources).pullback(x, t, g_bar, y_bar)
    for a, gradient in enumerate(gradients):
        points = sources[a].path.points
        assert gradient.shape == points.shape
        for i in range(points.shape[0]):
            for d in range(2):
                moved = [s for s in sources]
                for sign in (1, -1):
                    shifted = points.copy()
                    shifted[i, d] += sign * 1e-5
                    moved[a] = sources[a].moved(Path(sources[a].path.times, shifted))
                    if sign == 1:
                        hi = objective(tuple(moved))
                    else:
                        lo = objective(tuple(moved))
                np.testing.assert_allclose(gradient[i, d], (hi - lo) / 2e-5, rtol=2e-5,
                                           atol=1e-7 * np.abs(gradient).max())


def test_fem_and_fd_fims_agree_within_their_stated_errors_on_the_unit_square():
    # docs/convergence.md: the FD default grid's worst FIM entry error in this setting is 2.87e-3;
    # docs/fem.md: the FEM default mesh's is below 1e-3 (benchmarks/fem_convergence.py)
    from oed_diffusion.model import Diffusion2D

    sensors = [Sensor(Path.static(p)) for p in ([0.1, 0.1], [0.1, 0.5], [0.1, 0.9])]
    sensors.append(Sensor(Path.waypoints([[0.1, 0.5], [0.9, 0.5]], 0.0, 1.0)))
    fem = fisher_information(FEMModel().solve(THETA), sensors)
    fd = fisher_information(Diffusion2D().solve(THETA), sensors)
    scale = np.maximum(np.abs(fd), 1e-3 * np.abs(fd).max())
    assert np.max(np.abs(fem - fd) / scale) < 2.87e-3 + 1e-3


def test_a_diffusion2d_case_runs_on_fem_by_changing_the_model_name():
    text = (ROOT / "cases" / "fig2a.toml").read_text().replace('name = "diffusion2d"', 'name = "fem"')
    fem = oed.evaluate(oed.parse_case(text))
    fd = oed.evaluate(oed.parse_case((ROOT / "cases" / "fig2a.toml").read_text()))
    assert "P2 triangles" in fem.discretization
    # D = -log det M: FD's default grid is within 5.7e-3 of its converged value (docs/convergence.md)
    assert abs(fem.criteria["D"] - fd.criteria["D"]) < 1e-2


@pytest.mark.parametrize("options, field", [
    ({"element": "P3"}, "model.element"),
    ({"n": 1}, "model.n"),
    ({"nt": 0}, "model.nt"),
    ({"unknown": ["wind"]}, "model.unknown"),
    ({"neumann": ["north"]}, "model.neumann"),
    ({"nominal": [-1.0, 0.0, 0.0]}, "model.nominal"),
    ({"domain": "polygon", "polygon": [[0, 0], [1, 0], [0.5, 1], [0, 1]], "h": 0.1, "mesher": "grid"},
     "model.polygon"),  # a slanted edge: Triangle meshes it, the structured grid does not
    ({"domain": "disc"}, "model.domain"),
])
def test_bad_options_name_their_field(options, field):
    with pytest.raises(InputError) as info:
        FEMModel(**options)
    assert info.value.field == field


def test_neumann_walls_conserve_the_injected_mass():
    # zero flux everywhere, no reaction: d/dt int y = int f, so int y(1) = int_0^1 int f (exact for the scheme)
    model = FEMModel(element="P1", n=8, nt=10, forcing="none", neumann=["left", "right", "bottom", "top"])
    source = GaussianSource(Path.static([0.4, 0.6]), amplitude=3.0, width=20.0)
    solution = model.solve(actuators=(source,))
    from skfem import Basis, ElementTriP1

    weights = Basis(model.mesh.mesh, ElementTriP1(), intorder=6).dx.ravel()
    xq = model.assembled().xq
    total = weights @ solution.evaluate(xq.T, np.ones(xq.shape[1])).y
    np.testing.assert_allclose(total, weights @ source.forcing(0.0, xq), rtol=1e-10)


def test_memory_estimate_counts_the_fields_of_the_solve():
    # the fields y, g_1..g_m at every dof and step are held whole: the estimate must cover at least them
    # (the rest, per triangle, is measured by `python benchmarks/bench_fem.py --memory`)
    model = FEMModel(n=10, nt=30, unknown=["r"])
    solution = model.solve()
    estimate = model.memory_estimate()
    assert estimate.options == {"nt": 30, "element": "P2", "n": 10}
    assert solution.fields.nbytes == 8 * 5 * 31 * model.n_dofs
    assert estimate.bytes > solution.fields.nbytes


def test_fig2a_optimal_design_scored_by_both_models_differs_by_less_than_one_percent_in_det_m():
    # tests/data/fig2a_design.json: written by `oed run cases/fig2a.toml` (the FD model's optimum)
    import json

    from oed_diffusion.model import Diffusion2D

    design = json.loads((ROOT / "tests" / "data" / "fig2a_design.json").read_text())
    times = np.array(design["trajectories"]["times"])
    sensors = [Sensor(Path(times, np.array(points))) for points in design["trajectories"]["sensors"].values()]
    det_fem = np.linalg.det(fisher_information(FEMModel().solve(THETA), sensors))
    det_fd = np.linalg.det(fisher_information(Diffusion2D().solve(THETA), sensors))
    assert abs(det_fem / det_fd - 1) < 0.01


def test_box_and_polygon_domains_agree_with_geometry():
    from oed.core.geometry import Box, PolygonDomain

    box = Box((0.0, 0.0), (1.0, 1.0))
    np.testing.assert_allclose(box.signed_distance(np.array([[0.5, 0.4], [1.3, 0.5], [1.3, 1.4], [0.1, 0.9]])),
                               [0.4, -0.3, -0.5, 0.1])
    room = PolygonDomain([[0, 0], [2, 0], [2, 1], [0, 1]], [[[0.6, 0.3], [0.8, 0.3], [0.8, 0.5], [0.6, 0.5]]])
    np.testing.assert_allclose(room.signed_distance(np.array([[0.7, 0.4], [0.7, 0.7], [2.5, 0.5]])), [-0.1, 0.2, -0.5])
    # a segment through the pillar leaves the domain although both its ends are inside
    assert list(room.contains_path(np.array([[0.5, 0.4], [0.9, 0.4], [0.9, 0.9]]))) == [True, False, True]
    assert not Box((0.5, 0.2), (0.9, 0.6)).inside(room) and Box((0.9, 0.1), (1.9, 0.9)).inside(room)
    samples = room.sample(4000, np.random.default_rng(1))
    assert room.contains(samples).all()
    # uniform: the fraction left of x1 = 1 is its share of the area (0.96 of 1.96)
    assert abs(np.mean(samples[:, 0] < 1.0) - 0.96 / 1.96) < 0.03


def test_the_room_case_meshes_the_floor_plan_and_keeps_sensors_out_of_the_pillars():
    text = (ROOT / "cases" / "fem" / "room.toml").read_text()
    case = oed.parse_case(text)
    model = case.model
    from skfem import Basis, ElementTriP1

    area = Basis(model.mesh.mesh, ElementTriP1()).dx.sum()
    np.testing.assert_allclose(area, 2.0 - 2 * 0.04, rtol=1e-12)
    door = model.mesh.mesh.p[:, model.mesh.mesh.facets[:, model.mesh.boundaries["door"]]]
    assert np.all(door[0] == 2.0) and door[1].min() == 0.4 and door[1].max() == 0.7
    through_pillar = text.replace("[[0.5, 0.6], [1.0, 0.45], [1.6, 0.4]]", "[[0.5, 0.4], [1.0, 0.4], [1.6, 0.4]]")
    with pytest.raises(InputError) as info:
        oed.parse_case(through_pillar)
    assert info.value.field == "sensors[2].waypoints" and "segment" in str(info.value)


def test_a_closed_room_with_an_open_door_loses_mass_only_through_the_door():
    # d/dt int y = int f - (flux out through the door): with the door closed (a Neumann piece too) the
    # mass at t is exactly t int f, for the scheme as for the PDE; open, the wind carries mass out
    def total(wind, tf, closed):
        model = FEMModel(domain="polygon", polygon=[[0, 0], [2, 0], [2, 1], [0, 1]], h=0.1, element="P1",
                         holes=[[[0.6, 0.3], [0.8, 0.3], [0.8, 0.5], [0.6, 0.5]]], pieces={"door": [[2, 0.4], [2, 0.7]]},
                         neumann=["outer", "hole1"] + (["door"] if closed else []), basis="constant", nominal=[0.01], wind=wind, forcing="none", nt=20)
        source = GaussianSource(Path.static([0.3, 0.6]), amplitude=1.0, width=200.0)
        solution = model.solve(actuators=(source,), horizon=tf)
        from skfem import Basis, ElementTriP1

        xq = model.assembled().xq
        weights = Basis(model.mesh.mesh, ElementTriP1(), intorder=6).dx.ravel()
        return weights @ solution.evaluate(xq.T, np.full(xq.shape[1], tf)).y, tf * (weights @ source.forcing(0.0, xq))

    # walls and pillars keep everything in, with or without wind; the open door lets it out
    for wind in ([0.0, 0.0], [1.0, 0.3]):
        mass, injected = total(wind, 2.0, closed=True)
        np.testing.assert_allclose(mass, injected, rtol=1e-10)
    mass, injected = total([1.0, 0.0], 2.0, closed=False)
    assert mass < 0.9 * injected


def test_planning_in_a_polygon_domain_needs_a_planner_that_keeps_paths_in_it_or_a_box_region():
    text = (ROOT / "cases" / "fem" / "room.toml").read_text()
    without_region = text.replace("[design.region]\nlower = [0.05, 0.05]\nupper = [0.55, 0.95]\n", "")
    problem = oed.design_problem(oed.parse_case(without_region))
    assert not problem.designed[0].region.is_convex_box()  # the room itself, pillars and all
    from oed_adjoint.planner import ReducedSpacePlanner

    class BoxOnly(ReducedSpacePlanner):  # a third party's planner that keeps vehicles in a box only
        keeps_paths_in_nonconvex_regions = False

    with pytest.raises(InputError) as info:
        BoxOnly().check_regions(problem)
    assert info.value.field == "design.region" and "keeps_paths_in_nonconvex_regions" in str(info.value)
    over_a_pillar = text.replace("upper = [0.55, 0.95]", "upper = [0.9, 0.95]")
    with pytest.raises(InputError) as info:
        oed.design_problem(oed.parse_case(over_a_pillar))
    assert info.value.field == "design.region"
    assert oed.design_problem(oed.parse_case(text)).designed[0].region.inside(oed.parse_case(text).model.domain)


def test_a_pickled_solution_evaluates_as_the_original():
    import pickle

    solution = FEMModel(n=6, nt=10).solve()
    x, t = np.array([[0.3, 0.4], [0.71, 0.52]]), np.array([0.5, 0.95])
    copy = pickle.loads(pickle.dumps(solution))
    np.testing.assert_array_equal(copy.evaluate(x, t, gradient=True).dg, solution.evaluate(x, t, gradient=True).dg)


def test_static_sensors_in_the_room_stay_off_the_pillars_and_out_of_the_walls():
    """static_convex in a polygon with holes: candidates inside the room only, the off-grid refinement held
    inside by signed-distance rows. Truth: shapely's containment of every point in the floor plan, and the
    plan's Psi against eq. 8 of an independent solve at those points."""
    import shapely

    from oed.core.fim import fisher_information
    from oed.core.geometry import Path

    text = (ROOT / "cases" / "fem" / "room.toml").read_text()
    text = text.replace("[design.region]\nlower = [0.05, 0.05]\nupper = [0.55, 0.95]\n", "")
    text = text.replace('initial_positions = "fixed"', 'initial_positions = "free"')
    text = text.split("[design.planner]")[0] + '[design.planner]\nname = "static_convex"\ncandidates = 11\n'
    text = text.replace("h = 0.05", "h = 0.1\nnt = 40", 1)  # a coarse mesh: the test is about the region
    case = oed.parse_case(text)
    problem = oed.design_problem(case)
    plan = oed.optimize(case).plan
    room = problem.model.domain.polygon
    points = plan.positions[:, 0]
    assert all(shapely.covers(room.buffer(1e-9), shapely.Point(p)) for p in points)
    refine = plan.info["relaxation"]["refine"]
    assert refine["psi_refined"] <= refine["psi_grid"]
    solution = problem.model.solve(problem.theta, problem.horizon, tuple(v.input() for v in problem.of_role("actuator")))
    sensors = [v.sensor(Path(np.array([0.0, problem.horizon]), np.array([p, p]))) for v, p in zip(problem.designed, points)]
    assert plan.value_hifi == pytest.approx(problem.criterion.value(fisher_information(solution, sensors)), rel=1e-9)
