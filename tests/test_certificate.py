"""Certificates of sensor designs (`oed.certificate`): every number checked against an independent truth.

- the sweep's minimum against brute force over every path of a tiny grid, and the grid's moves against sampled
  continuous moves;
- the error term against the spline itself, sampled (g^T G g at points of each cell's box), and the spline's
  second-derivative bounds against finite differences;
- the bound below every design the planners and the global phase find (Fig. 2a, Fig. 2b, a slow vehicle), and
  below random admissible designs;
- at max_speed 0 with fixed starts at cell centres the gap is the error term alone;
- a worse design has a larger gap; a refined grid never a lower bound; bad options refused in one line.

The cases run on the coarse grid nx = 30, nt = 60 (the bound's validity does not depend on the grid).
"""

import dataclasses
import itertools
import json
import re
from pathlib import Path

import numpy as np
import pytest

import oed
from oed.certificate import CertifyOptions, certify
from oed.certificate.bound import _Level, reach_of
from oed.certificate.field import CellField
from oed.certificate.grid import CellGrid, Layers, Reach
from oed.certificate.sweep import sweep
from oed.errors import InputError
from oed.core.fim import quadrature_nodes, trapezoid_weights
from oed.core.problem import Trajectories
from oed.design.search import SearchOptions

ROOT = Path(__file__).resolve().parents[1]
FIG2A = (ROOT / "cases" / "fig2a.toml").read_text()
FIG2B = (ROOT / "cases" / "fig2b.toml").read_text()
COARSE = "[grid]\nnx = 30\nnt = 60\n\n[horizon]"
SEARCH = SearchOptions(starts=24, followed=6)


def coarse_case(text: str, name: str, speed: float | None = None, extra: str = ""):
    text = text.replace("[horizon]", COARSE, 1)
    text = re.sub(r"\[design.transcription\][^\[]*", "", text)  # the planner's own settings: the defaults here
    if speed is not None:
        text = re.sub(r"max_speed = 0\.7", f"max_speed = {speed}", text)
    return oed.parse_case(text + extra, name=name)


def psi_of(problem, times, positions) -> float:
    return problem.recheck(Trajectories(np.asarray(times), np.asarray(positions))).criteria[problem.criterion.name]


def random_designs(problem, count: int, rng, segments: int = 12):
    """Admissible designs: piecewise-constant velocities within the bound per axis, from the fixed starts (or random
    starts in the region), each step cut at the region's box (which only shortens it)."""
    vehicles = problem.designed
    times = np.linspace(problem.window.t0, problem.window.tf, segments + 1)
    speed = reach_of(vehicles[0]).speed
    out = []
    for _ in range(count):
        paths = []
        for v in vehicles:
            point = v.start() if v.fixed_start else v.region.sample(1, rng)[0]
            points = [point]
            for dt in np.diff(times):
                point = np.clip(point + rng.uniform(-1, 1, 2) * speed * dt, v.region.lower, v.region.upper)
                points.append(point)
            paths.append(np.array(points))
        out.append((times, np.array(paths)))
    return out


@pytest.fixture(scope="module")
def fig2a():
    case = coarse_case(FIG2A, "fig2a_coarse")
    problem = oed.design_problem(case)
    result = oed.optimize(problem, oed.build_planner(case), search=SEARCH)
    return case, problem, result, certify(problem, result, CertifyOptions(cells=85))


# -- the sweep ----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["box", "disc", "still"])
@pytest.mark.parametrize("start", [None, (1, 2)])
def test_sweep_is_the_brute_force_minimum_over_grid_paths(kind, start):
    rng = np.random.default_rng(7)
    shape, layers = (3, 4), 4
    spacing = np.array([1.0, 1.0])
    reach = {"box": Reach(1.2, per_axis=True, exact=True), "disc": Reach(1.1, per_axis=False, exact=False),
             "still": Reach(0.0, per_axis=True, exact=True)}[kind]
    footprints = [reach.footprint(1.0, spacing) for _ in range(layers - 1)]
    allowed = np.ones(shape, bool)
    allowed[0, 3] = False
    costs = rng.normal(size=(layers,) + shape)
    value, cells = sweep(costs, footprints, allowed, start)
    cells_all = [(i, j) for i in range(shape[0]) for j in range(shape[1])]
    q = footprints[0].shape[0] // 2, footprints[0].shape[1] // 2
    best = np.inf
    for path in itertools.product(cells_all, repeat=layers):
        if start is not None and path[0] != start or not all(allowed[c] for c in path):
            continue
        moves = [(b[0] - a[0], b[1] - a[1]) for a, b in zip(path, path[1:])]
        if all(abs(d1) <= q[0] and abs(d2) <= q[1] and footprints[0][d1 + q[0], d2 + q[1]] for d1, d2 in moves):
            best = min(best, sum(costs[b][c] for b, c in enumerate(path)))
    assert value == pytest.approx(best, abs=1e-12)
    assert sum(costs[b][tuple(c)] for b, c in enumerate(cells)) == pytest.approx(value, abs=1e-12)
    if start is not None:
        assert tuple(cells[0]) == start


@pytest.mark.parametrize("per_axis", [True, False])
def test_grid_moves_cover_every_continuous_move(per_axis):
    """A sensor anywhere in a cell that moves within its reach lands in a cell of the footprint (half-open cells)."""
    rng = np.random.default_rng(11)
    grid = CellGrid((0.0, 0.0), (1.0, 1.0), (37, 23))
    reach = Reach(0.7, per_axis=per_axis, exact=per_axis)
    for duration in (0.0, 0.003, 1 / 60, 0.05):
        footprint = reach.footprint(duration, grid.spacing)
        q = np.array(footprint.shape) // 2
        x = rng.uniform(0.2, 0.8, (20000, 2))
        step = rng.uniform(-1, 1, x.shape)
        if not per_axis:
            step /= np.maximum(1.0, np.linalg.norm(step, axis=1))[:, None]
        step[: x.shape[0] // 4] = np.sign(step[: x.shape[0] // 4])  # corners of the reach (per axis)
        if not per_axis:
            step[: x.shape[0] // 4] /= np.sqrt(2)
        offset = grid.cells_of(x + 0.7 * duration * step) - grid.cells_of(x)
        assert np.all(np.abs(offset) <= q)
        assert np.all(footprint[offset[:, 0] + q[0], offset[:, 1] + q[1]])


def test_cells_that_touch_the_region_are_kept():
    """Every admissible point's cell is kept (a polygon with a hole, a keep-out disc); cells wholly outside go."""
    from oed.certificate.grid import cell_mask
    from oed.core.geometry import PolygonDomain

    region = PolygonDomain([[0, 0], [1, 0], [1, 1], [0, 1]], [[[0.3, 0.3], [0.6, 0.3], [0.6, 0.6], [0.3, 0.6]]])
    keep_out = [((0.8, 0.2), 0.1)]
    grid = CellGrid((0.0, 0.0), (1.0, 1.0), (50, 50))
    mask = cell_mask(grid, region, keep_out)
    rng = np.random.default_rng(8)
    x = region.sample(200000, rng)
    x = x[np.linalg.norm(x - np.array(keep_out[0][0]), axis=1) >= keep_out[0][1]]
    edges = np.linspace(0.3, 0.6, 16)  # points on the hole's and the disc's boundaries are admissible too
    x = np.vstack([x, np.column_stack([edges, np.full(16, 0.3)]), [[0.8, 0.3], [0.7, 0.2]]])
    cells = grid.cells_of(x)
    assert np.all(mask[cells[:, 0], cells[:, 1]])
    assert not mask[22, 22] and not mask[40, 10]  # inside the hole, inside the disc
    assert mask.sum() <= 50 * 50 - 13 * 13 - 40  # the hole's 13 x 13 inner cells and most of the disc's go


# -- the error term -----------------------------------------------------------------------------------------------

def test_error_term_bounds_the_sampled_spline(fig2a):
    """g^T G g at sampled points of each node's box (corners included) never below c0 - e, for definite and
    indefinite G; and e is not vacuous: somewhere the samples use most of it."""
    _, problem, _, _ = fig2a
    solution = problem.solve()
    times = quadrature_nodes(solution, problem.window)
    rng = np.random.default_rng(5)
    grid = CellGrid((0.0, 0.0), (1.0, 1.0), (40, 31))
    half = np.tile(grid.spacing / 2, (times.size, 1))
    half[::3] += 0.7 * grid.spacing  # wider boxes: a node's reach from its layer
    field = CellField(solution, grid, times, half)
    c1, c2 = grid.centres()
    used = []
    for trial in range(4):
        a = rng.standard_normal((3, 3))
        gradient = -(a @ a.T) if trial % 2 == 0 else a + a.T
        c, e = field.costs(gradient)
        assert np.all(e >= 0)
        k = rng.integers(0, times.size, 3000)
        i, j = rng.integers(0, grid.shape[0], 3000), rng.integers(0, grid.shape[1], 3000)
        u = rng.uniform(-1, 1, (3000, 2))
        u[:1000] = np.sign(u[:1000])
        x = np.clip(np.column_stack([c1[i], c2[j]]) + u * half[k], 0.0, 1.0)
        g = solution.evaluate(x, times[k]).g
        value = np.einsum("pa,ab,pb->p", g, gradient, g)
        low = c[k, i, j] - e[k, i, j]
        assert np.all(value >= low - 1e-14 * (1 + np.abs(low)))
        inner = e[k, i, j] > 1e-12
        used.append(np.max((c[k, i, j] - value)[inner] / e[k, i, j][inner]))
    assert max(used) > 0.5  # the linear term is nearly attained at corners: the bound is not vacuous


def test_spline_second_derivative_bounds_hold(fig2a):
    """|d2g/dx_i dx_j| by central differences of dg/dx at random points, within the bound of their spline piece."""
    _, problem, _, _ = fig2a
    solution = problem.solve()
    times = solution.times[[0, 7, 30, 60]]
    bounds = solution.field_bounds(times, np.array([0.5]), np.array([0.5]))
    rng = np.random.default_rng(2)
    x = rng.uniform(0.02, 0.98, (2000, 2))
    step = 1e-5
    for q, t in enumerate(times):
        tt = np.full(x.shape[0], t)
        d = [[None, None], [None, None]]
        for axis in range(2):
            e = np.zeros(2)
            e[axis] = step
            plus = solution.evaluate(x + e, tt, gradient=True).dg
            minus = solution.evaluate(x - e, tt, gradient=True).dg
            for other in range(2):
                d[axis][other] = np.linalg.norm((plus[:, :, other] - minus[:, :, other]) / (2 * step), axis=1)
        piece1 = np.clip(np.searchsorted(bounds.edges1, x[:, 0]) - 1, 0, bounds.edges1.size - 2)
        piece2 = np.clip(np.searchsorted(bounds.edges2, x[:, 1]) - 1, 0, bounds.edges2.size - 2)
        bound = bounds.curvature[q, piece1, piece2]
        scale = 1e-5 * (1 + bounds.curvature[q].max())
        assert np.all(d[0][0] <= bound[:, 0] + scale)
        assert np.all(d[0][1] <= bound[:, 1] + scale)
        assert np.all(d[1][1] <= bound[:, 2] + scale)


def test_linear_minimum_lies_below_continuous_paths(fig2a):
    """The certified sweep's minimum for a random G, against the linear objective of admissible continuous paths
    evaluated at the spline itself (random ones and the design's)."""
    _, problem, result, _ = fig2a
    solution = problem.solve()
    times = quadrature_nodes(solution, problem.window)
    weights = trapezoid_weights(times)
    vehicles = list(problem.designed)
    reaches = [reach_of(v) for v in vehicles]
    grid = CellGrid((0.0, 0.0), (1.0, 1.0), (40, 40))
    level = _Level(problem, solution, grid, times, weights, Layers.every(times, 2), vehicles, reaches)
    rng = np.random.default_rng(9)
    a = rng.standard_normal((3, 3))
    gradient = -(a @ a.T)
    bounds, _, _ = level.node_bounds(gradient)
    layer_bounds = level.layer_sum(bounds)
    minimum = {g.names[0]: sweep(layer_bounds, g.footprints, g.allowed, g.start)[0] for g in level.groups}
    designs = random_designs(problem, 60, rng) + [(result.plan.times, result.plan.positions)]
    for path_times, positions in designs:
        for j, v in enumerate(vehicles):
            x = np.column_stack([np.interp(times, path_times, positions[j][:, d]) for d in range(2)])
            g = solution.evaluate(x, times).g
            value = float(np.sum(weights * np.einsum("ka,ab,kb->k", g, gradient, g)))
            assert minimum[v.name] <= value + 1e-12


# -- the bound against designs ------------------------------------------------------------------------------------

def test_bound_lies_below_every_design_found_on_fig2a(fig2a):
    case, problem, result, cert = fig2a
    found = [result.plan.value_hifi] + [psi_of(problem, o.times, o.knots) for o in result.landscape.optima]
    planner = oed.build_planner(coarse_case(FIG2A + '\n[design.planner]\nname = "reduced_space"\n', "rs"))
    found += [r.criterion_hifi for r in oed.optimize(problem, planner, search=None).starts]
    found += [psi_of(problem, t, p) for t, p in random_designs(problem, 20, np.random.default_rng(1))]
    assert cert.lower_bound < min(found)
    assert cert.psi == pytest.approx(result.plan.value_hifi, rel=1e-12)
    assert 0 < cert.gap < 0.3  # the coarse certificate grid (85 cells): a few tenths at most
    assert cert.gap == pytest.approx(cert.psi - cert.lower_bound)
    assert cert.ratio == pytest.approx(np.exp(cert.gap))
    assert cert.density.sum() == pytest.approx(3 * problem.window.duration)  # sensor-time of 3 sensors


@pytest.mark.parametrize("name, text, speed", [("fig2b", FIG2B, None), ("slow", FIG2A, 0.2)])
def test_bound_lies_below_every_design_found(name, text, speed):
    case = coarse_case(text, name, speed)
    problem = oed.design_problem(case)
    result = oed.optimize(problem, oed.build_planner(case), search=SEARCH)
    cert = certify(problem, result)
    found = [result.plan.value_hifi] + [psi_of(problem, o.times, o.knots) for o in result.landscape.optima]
    planner = oed.build_planner(coarse_case(text + '\n[design.planner]\nname = "reduced_space"\n', "rs", speed))
    found += [r.criterion_hifi for r in oed.optimize(problem, planner, search=None).starts]
    found += [psi_of(problem, t, p) for t, p in random_designs(problem, 20, np.random.default_rng(4))]
    assert cert.lower_bound < min(found)
    assert cert.gap < 0.5


def test_other_criteria_and_a_declared_plugin_criterion(fig2a):
    """A and E bound below the design's and random designs' values; a criterion that declares convex_in_fim is
    certified (2 Psi_D: the bound doubles, to the error of the iterates), one that does not is refused."""
    _, problem, result, cert_d = fig2a
    from oed.core.criteria import Criterion
    from oed_criteria import DOptimal, Turing

    designs = random_designs(problem, 10, np.random.default_rng(3)) + [(result.plan.times, result.plan.positions)]
    for name in ("A", "E"):
        other = dataclasses.replace(problem, criterion=problem.criteria[name], cache=None)
        cert = certify(other, result, CertifyOptions(cells=85))
        values = [problem.recheck(Trajectories(t, p)).criteria[name] for t, p in designs]
        assert cert.lower_bound < min(values)
        assert cert.psi == pytest.approx(result.plan.criteria_hifi[name])

    class TwiceD(Criterion):
        name, description, convex_in_fim = "twice_d", "2 (-log det M)", True

        def value(self, fim):
            return 2 * DOptimal().value(fim)

        def gradient(self, fim):
            return 2 * DOptimal().gradient(fim)

    twice = dataclasses.replace(problem, criterion=TwiceD(), cache=None)
    cert = certify(twice, result, CertifyOptions(cells=85))
    assert cert.lower_bound == pytest.approx(2 * cert_d.lower_bound, abs=0.02)
    assert cert.ratio is None
    refused = dataclasses.replace(problem, criterion=Turing(), cache=None)
    with pytest.raises(InputError, match="does not declare itself convex"):
        certify(refused, result)
    assert DOptimal.convex_in_fim and problem.criteria["A"].convex_in_fim and problem.criteria["E"].convex_in_fim
    assert not Turing.convex_in_fim


def test_a_prior_given_sensors_and_a_vehicle_known_by_its_speed_bound(fig2a):
    """A prior FIM and a given static sensor join M0; a differential drive is certified through its speed bound (a
    relaxation, said so): the bound lies below its driven random paths (its own dynamics, simulated)."""
    from oed.core.geometry import Path
    from oed.core.problem import DesignProblem, Vehicle
    from oed_vehicles import DifferentialDrive

    case, problem, _, _ = fig2a
    drive = DifferentialDrive(max_speed=0.7)
    designed = [Vehicle("sensor", f"s{j}", Path.static(p), drive, True, 1.0, None, case.model.domain, j)
                for j, p in enumerate([[0.1, 0.1], [0.1, 0.9]])]
    given = Vehicle("sensor", "fixed", Path.static([0.5, 0.5]), None, True, 1.0, None, None, 2)
    prior = np.diag([1.0, 0.5, 0.5])
    other = DesignProblem(case.model, designed + [given], problem.criterion, prior_fim=prior)
    rng = np.random.default_rng(6)
    times = np.linspace(0.0, 1.0, 41)
    driven = []
    for _ in range(12):
        paths = []
        for v in designed:
            controls = np.column_stack([rng.uniform(0, 0.7, 40), rng.uniform(-6, 6, 40)])
            states = drive.simulate(np.r_[v.start(), rng.uniform(0, 2 * np.pi)], times, controls)
            paths.append(np.clip(states[:, :2], 0.0, 1.0))  # the walls only shorten a move
        driven.append(np.array(paths))
    cert = certify(other, Trajectories(times, driven[0]), CertifyOptions(cells=85))
    assert cert.psi == pytest.approx(other.recheck(Trajectories(times, driven[0])).criteria["D"])
    assert cert.lower_bound < min(psi_of(other, times, p) for p in driven)
    assert any("relaxation of its dynamics" in a for a in cert.assumptions)
    without = DesignProblem(case.model, designed, problem.criterion)
    # the prior and the given sensor add information: a far lower Psi_D* (and bound) with them
    assert certify(without, Trajectories(times, driven[0]), CertifyOptions(cells=85)).lower_bound > cert.lower_bound + 1


def test_at_speed_zero_the_gap_is_the_error_term(fig2a):
    """max_speed = 0, fixed starts at cell centres: the relaxation holds one path, the design's, so the bound is
    Psi(design) minus the error term exactly."""
    from oed_vehicles import SingleIntegrator

    case, _, _, _ = fig2a
    still = SingleIntegrator()
    still.max_speed = 0.0  # the plugin refuses 0 from a case file; the certificate takes it
    problem = oed.core.problem.DesignProblem.for_sensors(case.model, [[0.1, 0.1], [0.1, 0.5], [0.1, 0.9]],
                                                    case.registry.criterion("D", "design.criterion"), still)
    static = Trajectories(np.array([0.0, 1.0]), np.repeat(problem.starts()[:, None, :], 2, axis=1))
    errors = []
    for cells in (25, 125):  # 0.1, 0.5 and 0.9 are cell centres on both
        cert = certify(problem, static, CertifyOptions(cells=cells))
        assert cert.relaxed_psi == pytest.approx(cert.psi, abs=1e-12)
        assert cert.error_term > 0
        assert cert.gap == pytest.approx(cert.error_term, rel=1e-8)
        errors.append(cert.error_term)
    assert errors[1] < errors[0] / 3  # first order in the spacing (5 times finer)


def test_a_worse_design_shows_a_larger_gap(fig2a):
    _, problem, result, cert = fig2a
    plan = result.plan
    slower = plan.positions[:, :1] + 0.5 * (plan.positions - plan.positions[:, :1])  # half the speed: admissible
    worse = certify(problem, Trajectories(plan.times, slower), CertifyOptions(cells=85))
    assert worse.psi > cert.psi + 0.3
    assert worse.gap > cert.gap + 0.3
    assert worse.lower_bound == pytest.approx(cert.lower_bound, abs=0.05)  # a property of the problem, nearly


def test_refining_never_lowers_the_bound(fig2a):
    _, problem, result, _ = fig2a
    cert = certify(problem, result, CertifyOptions(cells=43, refine=2, iterations=6))
    bounds = [r["lower_bound"] for r in cert.refinement]
    assert [r["cells"] for r in cert.refinement] == [[43, 43], [86, 86], [172, 172]]
    assert bounds[0] <= bounds[1] <= bounds[2] == cert.lower_bound
    assert cert.lower_bound < result.plan.value_hifi


# -- the command line and refusals --------------------------------------------------------------------------------

def write_case(tmp_path, text: str, name: str = "case") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(text.replace("[horizon]", COARSE, 1))
    return path


def test_oed_run_certify_json_design_json_and_plot(tmp_path, capsys):
    from oed.cli import main

    small = "\n[design.search]\nstarts = 12\nfollowed = 4\n\n[design.certify]\ncells = 60\n"
    path = write_case(tmp_path, FIG2A + small)
    assert main(["run", str(path), "-o", str(tmp_path / "out"), "--certify", "--json", "-q"]) == 0
    printed = json.loads(capsys.readouterr().out)["certificate"]
    saved = json.loads((tmp_path / "out" / "design.json").read_text())["certificate"]
    for key in ("lower_bound", "gap", "criterion", "grid", "relaxation", "assumptions", "iterations", "seconds"):
        assert key in printed and key in saved
    assert printed["lower_bound"] == saved["lower_bound"] < printed["psi"]
    assert printed["grid"]["cells"] == [60, 60]
    assert any("minimum distance" in a or "fixed starts" in a for a in printed["assumptions"])
    loaded = oed.load_result(tmp_path / "out").certificate
    assert loaded.lower_bound == saved["lower_bound"] and loaded.density.shape == (60, 60)
    assert main(["plot", str(path), "--certificate", "--result", str(tmp_path / "out"), "-o",
                 str(tmp_path / "cert.png")]) == 0
    assert (tmp_path / "cert.png").stat().st_size > 10_000
    assert main(["run", str(path), "-o", str(tmp_path / "plain"), "-q", "--certify-refine", "1"]) == 0
    line = [t for t in capsys.readouterr().out.splitlines() if t.startswith("certificate:")]
    assert len(line) == 1 and "120 x 120 cells" in line[0] and "gap" in line[0]


@pytest.mark.parametrize("extra, args, field, words", [
    ("", ["--certify"], "design.certify", "not linear in an actuator's position"),
    ("\n[design.certify]\ncells = 200000\n", [], "design.certify.cells", "allowed here: cells from 2 to"),
    ("\n[design.certify]\ncells = 1\n", [], "design.certify.cells", "integer >= 2"),
    ("\n[design.certify]\nrefine = 9\n", [], "design.certify.refine", "[0, 4]"),
    ("\n[design.certify]\nspacing = 0.1\n", [], "design.certify.spacing", "unknown option"),
    ("\n[design]\ncertify = \"yes\"\n", [], "design.certify", "true, false or a table"),
])
def test_bad_options_are_refused_in_one_line(tmp_path, capsys, extra, args, field, words):
    from oed.cli import main

    if field == "design.certify" and args:
        text = (ROOT / "cases" / "table1" / "case1_1act.toml").read_text()
        path = tmp_path / "act.toml"
        path.write_text(text)
    else:
        text = FIG2A.replace("[design]\n", "[design]\ncertify = \"yes\"\n") if "certify = " in extra else FIG2A + extra
        path = write_case(tmp_path, text)
    assert main(["run", str(path), "-o", str(tmp_path / "out"), "-q", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"oed: error: {field}") and words in err[0]
    assert not (tmp_path / "out" / "design.json").exists()


def test_turing_is_refused_before_the_design_runs(tmp_path, capsys):
    from oed.cli import main

    path = write_case(tmp_path, FIG2A)
    assert main(["run", str(path), "-o", str(tmp_path / "out"), "-q", "--certify", "--criterion", "turing"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no certificate: criterion 'turing'" in err[0]


@pytest.mark.slow
def test_fig2a_default_grid_bounds_the_planner_and_the_global_phase():
    """Fig. 2a as published (the default grid): the bound below the design of `oed run` (global phase) and of the
    Pyomo.dae planner's own starts, with a gap below 0.5 (the issue's goal)."""
    case = oed.load_case(ROOT / "cases" / "fig2a.toml")
    problem = oed.design_problem(case)
    found = oed.optimize(case)
    planned = oed.optimize(case, search=None)
    cert = certify(problem, found)
    assert cert.lower_bound < min(found.plan.value_hifi, planned.plan.value_hifi,
                                  *[r.criterion_hifi for r in planned.starts if r.criterion_hifi is not None])
    assert cert.gap < 0.5
