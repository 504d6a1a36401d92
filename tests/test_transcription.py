"""The pyomo.dae sensor-trajectory transcription against independent checks.

Small settings throughout (PDE nx=30, 8 Radau elements of 2 points, surrogate
degree 16) so each solve takes a few seconds; the published cases run with the
defaults in the slow reproduction tests.
"""

import shutil

import numpy as np
import pytest

from oed.case import case_from_dict
from oed.cli import main
from oed.design import SensorDesignProblem, problem_from_case
from oed.errors import InputError
from oed.evaluation import criteria_values
from oed.fim import fisher_information
from oed.fleet import Path, Sensor
from oed.model import Box
from oed.plugins import registry
from oed_diffusion.model import Diffusion2D
from oed_pyomo.surrogate import ChebyshevField
from oed_pyomo.transcription import SensorTrajectoryOptimizer

FIG2_STARTS = np.array([[0.1, 0.1], [0.1, 0.5], [0.1, 0.9]])  # section 6.1
FAST = dict(nfe=8, ncp=2, degree=16, starts=1, progress=False)


@pytest.fixture(scope="module")
def solution():
    return Diffusion2D(nx=30, nt=60).solve((0.1, 0.6, 0.8), 1.0)


def problem(solution, criterion="D", vehicle="single_integrator", **kw):
    vehicle = registry().create("vehicles", vehicle, "vehicle", **kw.pop("vehicle_options", {}))
    return SensorDesignProblem(solution, Box((0, 0), (1, 1)), vehicle, kw.pop("starts", FIG2_STARTS), np.ones(3),
                               criterion, **kw)


@pytest.fixture(scope="module")
def d_design(solution):
    return SensorTrajectoryOptimizer(**FAST).optimize(problem(solution))


def test_d_optimal_trajectories_beat_staying_put_and_respect_the_constraints(solution, d_design):
    static = fisher_information(solution, [Sensor(Path.static(p)) for p in FIG2_STARTS])
    assert d_design.optimal and d_design.status == "Solve_Succeeded" and d_design.iterations > 0
    assert d_design.criteria_hifi["D"] < criteria_values(static)["D"] - 3  # measured: 3.72 against 10.5
    # eq. 51: |u_k| <= 0.7 (Ipopt relaxes bounds by 1e-8 relative) ...
    assert np.abs(d_design.controls).max() <= 0.7 * (1 + 1e-7)
    # ... so no coordinate moves faster than 0.7 between collocation points (pyomo.dae
    # stores the points rounded to 6 decimals, hence the 1e-5 slack)
    speed = np.abs(np.diff(d_design.positions, axis=1)) / np.diff(d_design.times)[None, :, None]
    assert speed.max() <= 0.7 + 1e-5
    assert np.all(d_design.positions >= -1e-8) and np.all(d_design.positions <= 1 + 1e-8)
    np.testing.assert_allclose(d_design.positions[:, 0], FIG2_STARTS, atol=1e-12)  # fixed starts


def test_nlp_criterion_matches_the_high_fidelity_recheck(d_design):
    # The NLP integrates the surrogate (error ~1e-3) by Radau quadrature; the
    # re-check integrates the PDE solution along the same path by the trapezoidal rule.
    assert d_design.criteria_nlp["D"] == pytest.approx(d_design.criteria_hifi["D"], abs=0.02)
    np.testing.assert_allclose(d_design.fim_nlp, d_design.fim_hifi, rtol=2e-2)


def test_hifi_recheck_is_the_evaluate_path(solution, d_design):
    sensors = [Sensor(Path(d_design.times, d_design.positions[j])) for j in range(3)]
    assert criteria_values(fisher_information(solution, sensors)) == d_design.criteria_hifi


@pytest.mark.parametrize("criterion", ["A", "E", "turing"])
def test_each_criterion_design_is_at_least_as_good_as_the_d_design_in_its_own_criterion(solution, d_design, criterion):
    # cold: from the sensors at rest, as `oed run` starts, not from the D optimum
    design = SensorTrajectoryOptimizer(**FAST).optimize(problem(solution, criterion))
    assert design.optimal and design.status == "Solve_Succeeded", design.starts
    assert design.criteria_hifi[criterion] <= d_design.criteria_hifi[criterion] + 1e-6
    # measured: A 26.75 vs 27.55, E -0.0692 vs -0.0567, turing 7.81 vs 27.9
    # the NLP's smooth form is the criterion: the two agree up to the surrogate's error
    assert design.criteria_nlp[criterion] == pytest.approx(design.criteria_hifi[criterion], rel=3e-2)


def test_warm_start_from_the_optimum_returns_it(solution, d_design):
    again = SensorTrajectoryOptimizer(**{**FAST, "starts": 1}).optimize(problem(solution), warm_start=d_design)
    assert again.starts[0]["criterion_hifi"] == pytest.approx(d_design.criteria_hifi["D"], abs=1e-5)
    # Ipopt restarts its barrier, so not zero iterations, but fewer than from the cold start
    assert again.starts[0]["iterations"] < d_design.starts[0]["iterations"], (again.starts, d_design.starts)


def test_minimum_distance_holds_at_every_collocation_time(solution):
    design = SensorTrajectoryOptimizer(**FAST).optimize(problem(solution, min_distance=0.3))
    assert design.optimal
    for i in range(3):
        for j in range(i + 1, 3):
            gap = np.linalg.norm(design.positions[i] - design.positions[j], axis=-1)
            assert gap.min() >= 0.3 - 1e-6


def test_free_starts_are_at_least_as_good_as_fixed(solution, d_design):
    free = SensorTrajectoryOptimizer(**{**FAST, "starts": 2}).optimize(problem(solution, fixed_initial=False),
                                                                       warm_start=d_design)
    assert free.criteria_hifi["D"] <= d_design.criteria_hifi["D"] + 1e-6


def test_prior_fim_enters_the_objective(solution, d_design):
    # A prior that already knows theta1 well: the optimum must move to learn theta2 and theta3,
    # so, started from the prior-free optimum, it strictly improves -log det(M + prior) and the paths change.
    prior = np.diag([20 * d_design.fim_hifi[0, 0], 0.0, 0.0])
    design = SensorTrajectoryOptimizer(**FAST).optimize(problem(solution, prior_fim=prior), warm_start=d_design)
    assert design.optimal
    sensors = [Sensor(Path(design.times, design.positions[j])) for j in range(3)]
    np.testing.assert_allclose(design.fim_hifi, fisher_information(solution, sensors) + prior, rtol=1e-12)
    with_prior = criteria_values(d_design.fim_hifi + prior)["D"]
    assert design.criteria_hifi["D"] < with_prior - 1e-3  # measured -1.384 against -1.131
    assert np.abs(design.positions - d_design.positions).max() > 1e-2  # measured 0.15


@pytest.mark.parametrize("vehicle, options", [
    ("double_integrator", {"max_acceleration": 5.0, "max_speed": 0.7}),
    ("differential_drive", {"max_speed": 0.7, "max_turn_rate": 10.0}),
])
def test_other_vehicles_solve_and_obey_their_dynamics(solution, vehicle, options):
    prob = problem(solution, vehicle=vehicle, vehicle_options=options)
    design = SensorTrajectoryOptimizer(**FAST).optimize(prob)
    assert design.optimal
    # Independent check of the collocated dynamics: integrate the optimal
    # piecewise-constant controls with RK4 and compare the positions.
    dyn = prob.vehicle
    for j in range(3):
        element_ends = design.times[:: FAST["ncp"]]
        controls = np.array([design.controls[j, np.searchsorted(design.times, t) + 1] for t in element_ends[:-1]])
        fine_times = np.linspace(0, 1, 8 * 40 + 1)
        fine_controls = controls[np.minimum((fine_times[:-1] * 8).astype(int), 7)]
        states = dyn.simulate(design.states[j, 0], fine_times, fine_controls)
        ends = states[::40][:, list(dyn.position_indices)]
        np.testing.assert_allclose(ends, design.positions[j, :: FAST["ncp"]], atol=2e-3)
    if vehicle == "double_integrator":
        speed = np.abs(design.states[:, :, 2:4])
        assert speed.max() <= 0.7 + 1e-6
        np.testing.assert_allclose(design.states[:, 0, 2:4], 0.0, atol=1e-12)  # starts at rest


def test_compression_keeps_the_measured_error_within_tolerance(solution):
    times = np.linspace(0.1, 1.0, 5)
    field, err = ChebyshevField.fit_to_tolerance(solution, times, Box((0, 0), (1, 1)), tolerance=2e-3)
    assert err["rank"] < err["degree"] + 1 and err["max_rel_error"] <= 2e-3
    # re-measured independently on a finer grid of points than the fit's check grid
    x = np.random.default_rng(2).random((400, 2))
    for k, t in enumerate(times):
        exact = solution.evaluate(x, np.full(400, t)).g
        approx = field.evaluate(x, np.full(400, k))
        assert np.abs(approx - exact).max() <= 3e-3 * np.abs(exact).max()


def test_surrogate_error_is_measured_and_falls_with_degree(solution):
    times = np.linspace(0.1, 1.0, 5)
    errors = [ChebyshevField.fit(solution, times, p, Box((0, 0), (1, 1))).error(solution)["max_rel_error"]
              for p in (8, 12, 16, 24)]
    assert errors[-1] < 2e-3
    assert all(b < a for a, b in zip(errors, errors[1:]))


def test_surrogate_is_exact_on_a_polynomial_field():
    """A field that is itself a polynomial of degree <= p is reproduced to roundoff."""

    class PolynomialSolution:
        times = np.array([0.0, 1.0])
        parameter_names = ("a",)

        def evaluate(self, x, t):
            from oed.model import FieldValues

            x = np.atleast_2d(x)
            g = (x[:, 0] ** 3 * x[:, 1] - 2 * x[:, 1] ** 4 + 0.5) * np.asarray(t)
            return FieldValues(y=g, g=g[:, None])

    field = ChebyshevField.fit(PolynomialSolution(), np.array([0.5]), 6, Box((0, 0), (1, 1)))
    x = np.random.default_rng(1).random((20, 2))
    exact = (x[:, 0] ** 3 * x[:, 1] - 2 * x[:, 1] ** 4 + 0.5) * 0.5
    np.testing.assert_allclose(field.evaluate(x, np.zeros(20, int))[:, 0], exact, atol=1e-13)
    # and the form written into the NLP (modes and weights by Horner's rule) agrees, also at low rank
    for f in (field, field.compressed(3)):
        nlp_form = [f.field_expressions(f.mode_expressions(f.reference(p[0], 0), 0), f.reference(p[1], 1), 0)[0]
                    for p in x]
        np.testing.assert_allclose(nlp_form, f.evaluate(x, np.zeros(20, int))[:, 0], atol=1e-12)
    # x1^3 x2 - 2 x2^4 + 0.5 has rank 2 as a bilinear form in (powers of x1, powers of x2)
    np.testing.assert_allclose(field.compressed(2).evaluate(x, np.zeros(20, int))[:, 0], exact, atol=1e-12)


# -- bad input: one clear line naming the field ---------------------------------

CASE = {
    "model": {"name": "diffusion2d", "theta": [0.1, 0.6, 0.8], "nx": 12, "nt": 12},
    "sensors": [{"static": [0.1, 0.1]}, {"static": [0.1, 0.5]}, {"static": [0.1, 0.9]}],
    "design": {"criterion": "D", "vehicle": {"name": "single_integrator", "max_speed": 0.7}},
}


@pytest.mark.parametrize("change, field", [
    ({"design": {"vehicle": {"name": "single_integrator", "max_speed": 0.0}}}, "design.vehicle.max_speed"),
    ({"design": {"vehicle": {"name": "single_integrator", "max_speed": -1}}}, "design.vehicle.max_speed"),
    ({"design": {"criterion": "Q"}}, "design.criterion"),
    ({"design": {"min_distance": 2.0}}, "design.min_distance"),
    ({"design": {"min_distance": 0.5}}, "design.min_distance"),  # fixed starts only 0.4 apart
    ({"design": {"region": {"lower": [0.2, 0.0], "upper": [1.0, 1.0]}}}, "sensors[0]"),  # start outside
    ({"design": {"region": {"lower": [0.5, 0.0], "upper": [0.0, 1.0]}}}, "design.region"),  # empty
    ({"design": {"vehicle": {"name": "differential_drive", "reverse": "no"}}}, "design.vehicle.reverse"),
    ({"design": {"vehicle": {"name": "single_integrator", "max_speed": "0.7"}}}, "design.vehicle.max_speed"),
    ({"design": {"keep_out": [{"centre": [0.5, 0.5, 0.5], "radius": 0.1}]}}, "design.keep_out[0].centre"),
    ({"design": {"prior_fim": "identity"}}, "design.prior_fim"),
    ({"design": {"transcription": {"surrogate_tolerance": "x"}}}, "design.transcription.surrogate_tolerance"),
    ({"design": {"transcription": {"progress": "yes"}}}, "design.transcription.progress"),
    ({"design": {"transcription": "pyomo_dae"}}, "design.transcription"),
    ({"design": {"vehicle": {"name": "hovercraft"}}}, "design.vehicle.name"),
    ({"design": {"transcription": {"nfe": 0}}}, "design.transcription.nfe"),
    ({"design": {"transcription": {"colour": 1}}}, "design.transcription.colour"),
])
def test_bad_design_input_names_the_field(change, field):
    data = {**CASE, "design": {**CASE["design"], **change["design"]}}
    with pytest.raises(InputError) as info:
        case = case_from_dict(data)
        problem_from_case(case)
        from oed.design import optimizer_from_case

        optimizer_from_case(case)
    assert info.value.field == field


def test_bad_design_input_exits_2_with_one_line(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text('[model]\nname = "diffusion2d"\nnx = 12\nnt = 12\n[[sensors]]\nstatic = [0.5, 0.5]\n'
                    '[design.vehicle]\nname = "single_integrator"\nmax_speed = 0\n')
    assert main(["run", str(path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "design.vehicle.max_speed" in err[0] and "> 0" in err[0]


def test_keep_out_disc_is_avoided(solution, d_design):
    # the D-optimal paths cross the centre region; a disc there must be avoided (eq. 14)
    centre, radius = (0.45, 0.45), 0.15
    assert np.linalg.norm(d_design.positions - np.array(centre), axis=-1).min() < radius  # the constraint binds
    design = SensorTrajectoryOptimizer(**{**FAST, "starts": 2}).optimize(
        problem(solution, keep_out=((centre, radius),)))
    assert design.optimal
    gaps = np.linalg.norm(design.positions - np.array(centre), axis=-1)
    assert gaps.min() >= radius - 1e-6
    assert design.criteria_hifi["D"] >= d_design.criteria_hifi["D"] - 1e-6  # a constraint cannot help


def test_free_starts_with_an_unreachable_minimum_distance_name_the_field(solution):
    # 3 sensors 1.3 apart pass the area bound but cannot fit in the unit square (at most 1.035)
    with pytest.raises(InputError) as info:
        SensorTrajectoryOptimizer(**FAST).optimize(problem(solution, fixed_initial=False, min_distance=1.3))
    assert info.value.field == "design.min_distance" and "Ipopt" in info.value.message


@pytest.mark.skipif(shutil.which("ipopt") is not None, reason="an ipopt executable is on the PATH")
def test_an_unavailable_solver_is_reported_before_any_work(tmp_path, capsys):
    optimizer = SensorTrajectoryOptimizer(solver="ipopt")  # a valid choice, just not runnable here
    assert "PATH" in optimizer.unavailable_reason()

    path = tmp_path / "ipopt.toml"
    path.write_text('[model]\nname = "diffusion2d"\nnx = 12\nnt = 12\n[[sensors]]\nstatic = [0.5, 0.5]\n'
                    '[design.transcription]\nsolver = "ipopt"\n')
    assert main(["evaluate", str(path)]) == 0  # evaluate does not need the solver
    capsys.readouterr()
    assert main(["run", str(path), "-q", "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("oed: error: design.transcription.solver: 'ipopt' cannot run here")
    assert not (tmp_path / "out").exists()  # refused before the PDE solve and any output
