"""Tests of the stationary-sensor baseline, transcription `static_convex` (plugins/oed_convex).

Truths used, independent of the plugin's own code paths:
- the candidate FIMs against `oed.core.fim.fisher_information` of one static sensor per point;
- the equivalence theorem of Kiefer & Wolfowitz for D (max_k tr(M(xi)^-1 M_k) <= m,
  equality on the support) and its A analogue (max_k tr(M^-2 M_k) <= tr M^-1),
  checked from the reported weights and our own M_k;
- the relaxation contains every stationary design on the grid, so its optimum is
  no worse than any of them (each candidate repeated N times, random triples, the
  rounded design);
- the design's high-fidelity criteria against `criteria_values(fisher_information(...))`.
Fig. 2a's setting (theta (0.1, 0.6, 0.8), wave forcing, 3 sensors, sigma 1) on a
small grid (nx = 20, nt = 40).
"""

from __future__ import annotations

from pathlib import Path as FilePath

import numpy as np
import pytest

from oed.cases.case import design_problem, load_case, planner_from_case
from oed.core.fim import fisher_information
from oed.core.fleet import Path, Sensor
from oed.errors import InputError
from oed_convex.static import StaticConvexPlanner, efficient_rounding
from oed_diffusion.model import Diffusion2D
from support import REGISTRY, criteria_values, planner, run, sensor_problem

ROOT = FilePath(__file__).resolve().parent.parent
N, M_PARAMS, GRID = 3, 3, 21
STARTS = [[0.1, 0.1], [0.1, 0.5], [0.1, 0.9]]


@pytest.fixture(scope="module")
def model():
    return Diffusion2D(nx=20, nt=40)


@pytest.fixture(scope="module")
def solution(model):
    return model.solve([0.1, 0.6, 0.8], 1.0)


@pytest.fixture(scope="module")
def grid():
    axis = np.linspace(0.0, 1.0, GRID)
    return np.array([[a, b] for a in axis for b in axis])  # first axis slowest, as the plugin's grid


@pytest.fixture(scope="module")
def fims(solution, grid):
    """Our own M_k: eq. 8 for one static sensor (sigma 1) at each candidate, one by one."""
    return np.array([fisher_information(solution, [Sensor(Path.static(p), 1.0)]) for p in grid])


def make_problem(model, solution, criterion="D", sigmas=1.0, starts=STARTS, **kw):
    return sensor_problem(model, starts, criterion, vehicle_options={"max_speed": 0.7}, solution=solution,
                          sigmas=sigmas, fixed_start=False, **kw)


class Design:
    """A plan as these tests read it (the old result's names)."""

    def __init__(self, result):
        plan = result.plan
        self.result, self.plan = result, plan
        self.status, self.optimal, self.iterations = plan.status, plan.optimal, plan.iterations
        self.info, self.fim_nlp, self.fim_hifi = plan.info, plan.fim_model, plan.fim_hifi
        self.criteria_hifi, self.positions, self.times = plan.criteria_hifi, plan.positions, plan.times
        self.controls = np.array(plan.controls)


def optimize(problem, **options):
    return Design(run(problem, StaticConvexPlanner(**options)))


@pytest.fixture(scope="module")
def designs(model, solution):
    out = {}
    for criterion in ("D", "A", "E"):
        calls = []
        # on the grid: these tests check the relaxation and the rounding
        result = run(make_problem(model, solution, criterion), StaticConvexPlanner(refine=False),
                     on_start=lambda plan, report: calls.append((plan, report)))
        out[criterion] = (Design(result), calls)
    return out


def weights_on_grid(design, grid):
    """The relaxed weights (sensor counts, sum N) as a vector over our grid."""
    w = np.zeros(len(grid))
    for entry in design.info["relaxation"]["support"]:
        k = int(np.flatnonzero(np.all(np.abs(grid - entry["point"]) < 1e-9, axis=1))[0])
        w[k] = entry["weight"]
    return w


def neg_logdet(m):
    sign, logdet = np.linalg.slogdet(m)
    return -logdet if sign > 0 else np.inf


def test_candidate_fims_equal_fisher_information(solution, grid, fims):
    vectorized = StaticConvexPlanner.candidate_fims(solution, grid)
    np.testing.assert_allclose(vectorized, fims, rtol=1e-11, atol=1e-13 * np.abs(fims).max())


def test_d_optimal_relaxation_satisfies_kiefer_wolfowitz(designs, grid, fims):
    design, calls = designs["D"]
    relax = design.info["relaxation"]
    assert design.status == "optimal" and design.optimal and relax["status"] == "optimal"
    assert design.iterations > 0
    w = weights_on_grid(design, grid)
    assert abs(w.sum() - N) < 1e-4  # only weights < 1e-6 N are left out of the report
    xi = np.einsum("k,kij->ij", w / N, fims)  # the normalized information matrix M(xi)
    d = np.einsum("ij,kij->k", np.linalg.inv(xi), fims)  # the variance function tr(M(xi)^-1 M_k)
    assert d.max() <= M_PARAMS * (1 + 1e-3), d.max()
    support = w > 1e-3 * N
    assert np.all(d[support] >= M_PARAMS * (1 - 1e-3)), d[support]
    # the reported relaxed FIM and value are those of the weights
    np.testing.assert_allclose(design.fim_nlp, N * xi, rtol=1e-5)
    assert relax["psi_relaxed"] == pytest.approx(neg_logdet(design.fim_nlp), abs=1e-12)
    assert relax["psi_relaxed"] == pytest.approx(neg_logdet(N * xi), abs=1e-4)  # weights < 1e-6 N unreported
    assert relax["equivalence"]["max_ratio"] == pytest.approx(d.max() / M_PARAMS, abs=1e-4)
    assert len(calls) == 1 and calls[0][0] is design.plan and calls[0][1].status == "optimal"


def test_relaxation_bounds_every_stationary_design(designs, grid, fims):
    design, _ = designs["D"]
    relax = design.info["relaxation"]
    psi = relax["psi_relaxed"]
    repeated = np.array([neg_logdet(N * f) for f in fims])  # one candidate, N sensors there
    assert psi <= repeated.min() + 1e-9
    rng = np.random.default_rng(1)
    for triple in rng.integers(0, len(grid), size=(300, N)):
        assert psi <= neg_logdet(fims[triple].sum(axis=0)) + 1e-9
    assert psi <= design.criteria_hifi["D"] + 1e-9
    assert relax["rounding_loss"] == pytest.approx(design.criteria_hifi["D"] - psi)
    assert 0 < relax["efficiency"] <= 1 + 1e-9
    assert relax["efficiency"] > 0.99  # measured 0.9996 on this grid
    # the rounded design beats Fig. 2a's starts kept static (what `oed evaluate cases/fig2a.toml` rates)
    starts = [int(np.flatnonzero(np.all(np.abs(grid - p) < 1e-12, axis=1))[0]) for p in STARTS]
    assert design.criteria_hifi["D"] < neg_logdet(fims[starts].sum(axis=0))


def test_rounded_design_hifi_criteria_are_eq8_directly(designs, solution, grid):
    for criterion, (design, _) in designs.items():
        assert design.positions.shape == (N, 2, 2) and design.controls.shape == (N, 2, 0)
        np.testing.assert_array_equal(design.positions[:, 0], design.positions[:, 1])  # stationary
        np.testing.assert_array_equal(design.times, [0.0, 1.0])
        for p in design.positions[:, 0]:  # on the candidate grid
            assert np.any(np.all(np.abs(grid - p) < 1e-12, axis=1))
        sensors = [Sensor(Path.static(p), 1.0) for p in design.positions[:, 0]]
        fim = fisher_information(solution, sensors)
        np.testing.assert_allclose(design.fim_hifi, fim, rtol=1e-12, atol=1e-15)
        direct = criteria_values(fim)
        for name, value in direct.items():
            assert design.criteria_hifi[name] == pytest.approx(value, rel=1e-12), (criterion, name)
        assert design.info["relaxation"]["psi_design"] == design.criteria_hifi[criterion]


def test_a_and_e_optimal_and_better_than_naive(designs, solution, grid, fims):
    centre = criteria_values(fisher_information(solution, [Sensor(Path.static([0.5, 0.5]))] * N))
    starts = criteria_values(fisher_information(solution, [Sensor(Path.static(p)) for p in STARTS]))
    for criterion in ("A", "E"):
        design, _ = designs[criterion]
        relax = design.info["relaxation"]
        assert design.optimal and relax["status"] == "optimal"
        assert relax["psi_relaxed"] <= design.criteria_hifi[criterion] + 1e-9
        assert design.criteria_hifi[criterion] < centre[criterion]
        assert design.criteria_hifi[criterion] < starts[criterion]
        # no better than the relaxation: any candidate repeated N times
        repeated = [criteria_values(N * f, [criterion])[criterion] for f in fims[:: 7]]
        assert relax["psi_relaxed"] <= min(v for v in repeated if v is not None) + 1e-9
        # the equivalence theorem via the plugin's gradient / dual matrix: loosely
        assert relax["equivalence"]["max_ratio"] <= 1 + 1e-3
        assert relax["equivalence"]["support_ratio_min"] >= 1 - 1e-3
    # A, independently: max_k tr(M(xi)^-2 M_k) <= tr M(xi)^-1, equality on the support
    design, _ = designs["A"]
    w = weights_on_grid(design, grid)
    inv = np.linalg.inv(np.einsum("k,kij->ij", w / N, fims))
    d = np.einsum("ij,kij->k", inv @ inv, fims)
    assert d.max() <= np.trace(inv) * (1 + 1e-3)
    assert np.all(d[w > 1e-3 * N] >= np.trace(inv) * (1 - 1e-3))


def test_cap_and_unequal_sigmas(model, solution):
    problem = make_problem(model, solution, "D", starts=[[0.5, 0.5]] * 6)
    free = optimize(problem)
    capped = optimize(problem, max_per_point=1)
    points = capped.positions[:, 0]
    assert len({tuple(p) for p in points}) == 6  # at most one sensor a point
    assert all(e["weight"] <= 1 + 1e-6 for e in capped.info["relaxation"]["support"])
    assert free.info["relaxation"]["psi_relaxed"] <= capped.info["relaxation"]["psi_relaxed"] + 1e-9
    noisy = optimize(make_problem(model, solution, "D", sigmas=[0.5, 1.0, 2.0]))
    assert noisy.optimal
    assert noisy.info["relaxation"]["psi_relaxed"] <= noisy.criteria_hifi["D"] + 1e-9
    sensors = [Sensor(Path.static(p), s) for p, s in zip(noisy.positions[:, 0], [0.5, 1.0, 2.0])]
    np.testing.assert_allclose(noisy.fim_hifi, fisher_information(solution, sensors), rtol=1e-12)


def test_keep_out_removes_candidates(model, solution, designs):
    free, _ = designs["D"]
    disc = ((0.3, 0.55), 0.12)  # around a support point of the unconstrained optimum
    design = optimize(make_problem(model, solution, "D", keep_out=(disc,)))
    points = [e["point"] for e in design.info["relaxation"]["support"]] + design.positions[:, 0].tolist()
    assert all(np.linalg.norm(np.subtract(p, disc[0])) >= disc[1] for p in points)
    assert design.info["relaxation"]["candidates"] < GRID**2
    assert design.info["relaxation"]["psi_relaxed"] > free.info["relaxation"]["psi_relaxed"]  # it was binding


def test_efficient_rounding():
    np.testing.assert_array_equal(efficient_rounding(np.array([1.0, 1.0, 1.0, 0.0]), 3), [1, 1, 1, 0])
    # more support points than sensors: the lightest ones give way
    np.testing.assert_array_equal(efficient_rounding(np.array([1.0, 0.95, 0.86, 0.11, 0.08]), 3), [1, 1, 1, 0, 0])
    np.testing.assert_array_equal(efficient_rounding(np.array([4.2, 1.8]), 6), [4, 2])
    np.testing.assert_array_equal(efficient_rounding(np.array([3.0, 0.0, 0.0]), 3, cap=1), [1, 1, 1])
    assert efficient_rounding(np.array([2.9, 0.1]), 3).sum() == 3


def test_refusals(model, solution):
    with pytest.raises(InputError) as err:
        optimize(make_problem(model, solution, "turing"))
    assert err.value.field == "design.criterion"
    with pytest.raises(InputError) as err:  # a case's unknown option: named by the registry, from `Options`
        planner("static_convex", bogus=1)
    assert err.value.field == "design.planner.bogus"
    assert "allowed: candidates, solver, max_per_point, polish, refine" in str(err.value)
    for key, value in (("candidates", 1), ("candidates", 2.5), ("max_per_point", 0), ("polish", "yes")):
        with pytest.raises(InputError) as err:
            StaticConvexPlanner(**{key: value})
        assert err.value.field == f"design.planner.{key}"
    missing = StaticConvexPlanner(solver="NO_SUCH_SOLVER")
    assert "not installed" in missing.unavailable_reason()  # `oed run` asks before solving the PDE
    with pytest.raises(InputError) as err:
        run(make_problem(model, solution, "D"), missing)
    assert err.value.field == "design.planner"
    fixed = sensor_problem(model, STARTS, "D", solution=solution, fixed_start=True)
    with pytest.raises(InputError) as err:
        run(fixed, StaticConvexPlanner())
    assert err.value.field == "design.initial_positions"


def test_case_file(solution):
    case = load_case(ROOT / "cases" / "fig2a_static.toml")
    planner = planner_from_case(case, REGISTRY)
    assert isinstance(planner, StaticConvexPlanner) and planner.options.candidates == 21
    problem = design_problem(case, REGISTRY)
    assert problem.criterion.name == "D" and not any(v.fixed_start for v in problem.designed)
    assert [v.sigma for v in problem.designed] == [1.0, 1.0, 1.0]


def test_old_table_name_is_still_named_in_errors(tmp_path):
    text = (ROOT / "cases" / "fig2a_static.toml").read_text().replace("candidates = 21", "candidates = 1")
    (tmp_path / "c.toml").write_text(text)
    with pytest.raises(InputError) as err:
        planner_from_case(load_case(tmp_path / "c.toml"), REGISTRY)
    assert err.value.field == "design.transcription.candidates"


@pytest.mark.parametrize("criterion", ["D", "A"])
def test_off_grid_refinement_reaches_a_stationary_point(model, solution, designs, criterion):
    grid_design, _ = designs[criterion]
    design = optimize(make_problem(model, solution, criterion))
    refine = design.info["relaxation"]["refine"]
    assert refine["success"], refine
    assert refine["psi_grid"] == pytest.approx(grid_design.criteria_hifi[criterion], rel=1e-12)
    assert design.criteria_hifi[criterion] <= grid_design.criteria_hifi[criterion]
    assert design.criteria_hifi[criterion] == pytest.approx(refine["psi_refined"], rel=1e-12)
    # first-order optimality, checked by central differences of the criterion of eq. 8:
    # zero derivative in every coordinate not held at a bound of the region
    points, h = design.positions[:, 0].copy(), 1e-5
    for j in range(N):
        for k in range(2):
            if min(points[j, k], 1 - points[j, k]) < 1e-6:
                continue
            step = np.zeros_like(points)
            step[j, k] = h
            up, down = (criteria_values(fisher_information(solution, [Sensor(Path.static(p)) for p in q]),
                                        [criterion])[criterion] for q in (points + step, points - step))
            assert abs(up - down) / (2 * h) < 1e-3 * max(1.0, abs(design.criteria_hifi[criterion])), (j, k)


def test_a_criterion_enters_through_its_convex_form_not_its_name(model, solution, designs):
    """A third party's criterion with the D form under another name gives the D design; one without a convex
    form is refused by name, with the criteria that have one."""
    from oed.core.problem import DesignProblem
    from oed_criteria import CRITERIA, DOptimal, Turing
    from support import vehicle

    class Volume(DOptimal):
        name = "volume"

    class Balance(Turing):
        name = "balance"

    def problem_with(criterion):
        problem = DesignProblem.for_sensors(model, STARTS, criterion, vehicle("single_integrator", max_speed=0.7),
                                            theta=(0.1, 0.6, 0.8),
                                            criteria={**{n: c() for n, c in CRITERIA.items()}, criterion.name: criterion},
                                            fixed_start=False)
        problem.remember(solution)
        return problem

    renamed = Design(run(problem_with(Volume()), StaticConvexPlanner(refine=False)))
    reference = designs["D"][0]
    np.testing.assert_allclose(renamed.positions, reference.positions, atol=1e-12)
    assert renamed.info["relaxation"]["psi_relaxed"] == pytest.approx(reference.info["relaxation"]["psi_relaxed"],
                                                                      rel=1e-9)
    assert renamed.info["relaxation"]["equivalence"] == pytest.approx(reference.info["relaxation"]["equivalence"])
    with pytest.raises(InputError) as err:
        run(problem_with(Balance()), StaticConvexPlanner())
    assert err.value.field == "design.criterion"
    assert "'balance' has none" in err.value.message and "criteria with one: A, D, E" in err.value.message


def test_batch_values_of_the_criteria_are_their_values():
    """Criterion.values (the vectorized Psi the rounding uses) against value() matrix by matrix, inf where
    singular."""
    from oed_criteria import CRITERIA

    rng = np.random.default_rng(3)
    a = rng.standard_normal((20, 3, 3))
    mats = np.concatenate([a @ a.transpose(0, 2, 1) + 1e-3 * np.eye(3), np.zeros((1, 3, 3))])
    for name in ("D", "A", "E"):
        criterion = CRITERIA[name]()
        batch = criterion.values(mats)
        one_by_one = [criterion.value(m) for m in mats[:-1]]
        np.testing.assert_allclose(batch[:-1], one_by_one, rtol=1e-9)
        assert batch[-1] == (0.0 if name == "E" else np.inf)
