"""The pyomo.dae sensor-trajectory planner against independent checks.

Small settings throughout (PDE nx=30, 8 Radau elements of 2 points, surrogate
degree 16) so each solve takes a few seconds; the published cases run with the
defaults in the slow reproduction tests.
"""


import numpy as np
import pytest

from oed.cases.case import case_from_dict, design_problem, planner_from_case
from oed.cli import main
from oed.core.fim import fisher_information
from oed.core.fleet import Path, Sensor
from oed.core.geometry import Box, Window
from oed.errors import InputError
from oed_diffusion.model import Diffusion2D
from oed_pyomo.planner import PyomoDaePlanner
from oed_pyomo.surrogate import ChebyshevField
from support import REGISTRY, criteria_values, run, sensor_problem

FIG2_STARTS = np.array([[0.1, 0.1], [0.1, 0.5], [0.1, 0.9]])  # section 6.1
FAST = dict(nfe=8, ncp=2, degree=16, starts=1)
MODEL = Diffusion2D(nx=30, nt=60)


@pytest.fixture(scope="module")
def solution():
    return MODEL.solve((0.1, 0.6, 0.8), 1.0)


def problem(solution, criterion="D", vehicle="single_integrator", **kw):
    return sensor_problem(MODEL, kw.pop("starts", FIG2_STARTS), criterion, vehicle, kw.pop("vehicle_options", {}),
                          solution=solution, **kw)


class Design:
    """A run's best plan as these tests read it."""

    def __init__(self, result):
        plan = result.plan
        self.result, self.plan, self.starts = result, plan, result.starts
        self.status, self.optimal, self.iterations = plan.status, plan.optimal, plan.iterations
        self.info, self.fim_nlp, self.fim_hifi = plan.info, plan.fim_model, plan.fim_hifi
        self.criteria_nlp, self.criteria_hifi = plan.criteria_model, plan.criteria_hifi
        self.positions, self.times = plan.positions, plan.times
        self.controls, self.states = np.array(plan.controls), np.array(plan.states)


def optimize(problem, **options):
    return Design(run(problem, PyomoDaePlanner(REGISTRY, **{**FAST, **options})))


@pytest.fixture(scope="module")
def d_design(solution):
    return optimize(problem(solution))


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


def test_hifi_recheck_is_eq_8_along_the_planned_paths(solution, d_design):
    # eq. 8 written out here: the planned positions interpolated linearly to the PDE's time nodes, g there
    # from the PDE solution, the trapezoidal rule in time, then Psi_D = -log det M and Psi_A = tr M^-1
    t = np.asarray(solution.times)
    fim = np.zeros((3, 3))
    for path in d_design.positions:
        x = np.column_stack([np.interp(t, d_design.times, path[:, k]) for k in range(2)])
        g = solution.evaluate(x, t).g
        rate = g[:, :, None] * g[:, None, :]
        fim += ((rate[1:] + rate[:-1]) / 2 * np.diff(t)[:, None, None]).sum(axis=0)
    np.testing.assert_allclose(d_design.fim_hifi, fim, rtol=1e-10)
    assert d_design.criteria_hifi["D"] == pytest.approx(-np.linalg.slogdet(fim)[1], rel=1e-10)
    assert d_design.criteria_hifi["A"] == pytest.approx(np.trace(np.linalg.inv(fim)), rel=1e-10)


@pytest.mark.parametrize("criterion", ["A", "E", "turing"])
def test_each_criterion_design_is_at_least_as_good_as_the_d_design_in_its_own_criterion(solution, d_design, criterion):
    # cold: from the sensors at rest, as `oed run` starts, not from the D optimum
    design = optimize(problem(solution, criterion))
    assert design.optimal and design.status == "Solve_Succeeded", design.starts
    assert design.criteria_hifi[criterion] <= d_design.criteria_hifi[criterion] + 1e-6
    # measured: A 26.75 vs 27.55, E -0.0692 vs -0.0567, turing 7.81 vs 27.9
    # the NLP's smooth form is the criterion: the two agree up to the surrogate's error
    assert design.criteria_nlp[criterion] == pytest.approx(design.criteria_hifi[criterion], rel=3e-2)


def warm_plan(prob, warm, **options):
    planner = PyomoDaePlanner(REGISTRY, **{**FAST, **options})
    planner.setup(prob)
    return planner.make_step(prob.theta, prob.window, None, prob.prior_fim, warm)


def test_warm_start_from_the_optimum_returns_it(solution, d_design):
    again = warm_plan(problem(solution), d_design.plan)
    assert again.criteria_hifi["D"] == pytest.approx(d_design.criteria_hifi["D"], abs=1e-5)
    # Ipopt restarts its barrier, so not zero iterations, but fewer than from the cold start
    assert again.iterations < d_design.starts[0].iterations, (again.iterations, d_design.starts)


def test_minimum_distance_holds_at_every_collocation_time(solution):
    design = optimize(problem(solution, min_distance=0.3))
    assert design.optimal
    for i in range(3):
        for j in range(i + 1, 3):
            gap = np.linalg.norm(design.positions[i] - design.positions[j], axis=-1)
            assert gap.min() >= 0.3 - 1e-6


def test_free_starts_are_at_least_as_good_as_fixed(solution, d_design):
    free = warm_plan(problem(solution, fixed_start=False), d_design.plan)
    assert free.optimal and free.criteria_hifi["D"] <= d_design.criteria_hifi["D"] + 1e-6


def test_prior_fim_enters_the_objective(solution, d_design):
    # A prior that already knows theta1 well: the optimum must move to learn theta2 and theta3,
    # so, started from the prior-free optimum, it strictly improves -log det(M + prior) and the paths change.
    prior = np.diag([20 * d_design.fim_hifi[0, 0], 0.0, 0.0])
    design = warm_plan(problem(solution, prior_fim=prior), d_design.plan)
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
    design = optimize(prob)
    assert design.optimal
    # Independent check of the collocated dynamics: integrate the optimal
    # piecewise-constant controls with RK4 and compare the positions.
    dyn = prob.designed[0].dynamics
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
            from oed.core.model import FieldValues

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
    ({"design": {"transcription": {"progress": "yes"}}}, "design.transcription.progress"),  # no such option
    ({"design": {"planner": {"nfe": 0}}}, "design.planner.nfe"),
    ({"design": {"planner": {"nfe": 4}, "transcription": {"nfe": 4}}}, "design.transcription"),
    ({"design": {"optimize": ["vehicles"]}}, "design.optimize"),
    ({"design": {"optimize": ["actuators"]}}, "design.optimize"),  # the case has none
    ({"design": {"window": [0.5, 2.0]}}, "design.window"),
    ({"design": {"transcription": "pyomo_dae"}}, "design.transcription"),
    ({"design": {"vehicle": {"name": "hovercraft"}}}, "design.vehicle.name"),
    ({"design": {"transcription": {"nfe": 0}}}, "design.transcription.nfe"),
    ({"design": {"transcription": {"colour": 1}}}, "design.transcription.colour"),
])
def test_bad_design_input_names_the_field(change, field):
    data = {**CASE, "design": {**CASE["design"], **change["design"]}}
    with pytest.raises(InputError) as info:
        case = case_from_dict(data)
        design_problem(case, REGISTRY)
        planner_from_case(case, REGISTRY)
    assert info.value.field == field


def test_bad_design_input_exits_2_with_one_line(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text('[model]\nname = "diffusion2d"\nnx = 12\nnt = 12\n[[sensors]]\nstatic = [0.5, 0.5]\n'
                    '[design.vehicle]\nname = "single_integrator"\nmax_speed = 0\n')
    assert main(["run", "--no-search", str(path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "design.vehicle.max_speed" in err[0] and "> 0" in err[0]


def test_keep_out_disc_is_avoided(solution, d_design):
    # the D-optimal paths cross the centre region; a disc there must be avoided (eq. 14)
    centre, radius = (0.45, 0.45), 0.15
    assert np.linalg.norm(d_design.positions - np.array(centre), axis=-1).min() < radius  # the constraint binds
    design = optimize(problem(solution, keep_out=((centre, radius),)), starts=2)
    assert design.optimal
    gaps = np.linalg.norm(design.positions - np.array(centre), axis=-1)
    assert gaps.min() >= radius - 1e-6
    assert design.criteria_hifi["D"] >= d_design.criteria_hifi["D"] - 1e-6  # a constraint cannot help


def test_free_starts_with_an_unreachable_minimum_distance_name_the_field(solution):
    # 3 sensors 1.3 apart pass the area bound but cannot fit in the unit square (at most sqrt(6) - sqrt(2) =
    # 1.035): refused when the problem is built (oed/core/packing.py), before the solver is asked
    with pytest.raises(InputError) as info:
        optimize(problem(solution, fixed_start=False, min_distance=1.3))
    assert info.value.field == "design.min_distance" and "at most 1.035 apart" in info.value.message


def test_an_unavailable_solver_is_reported_before_any_work(tmp_path, capsys, monkeypatch):
    # a machine whose CasADi has no Ipopt: the solver says so, and `oed run` refuses before any work
    import oed_pyomo.nlsolve

    monkeypatch.setattr(oed_pyomo.nlsolve.CasadiIpopt, "unavailable_reason",
                        staticmethod(lambda: "this CasADi was built without Ipopt"), raising=False)
    optimizer = PyomoDaePlanner(REGISTRY)
    assert optimizer.unavailable_reason() == "'casadi-ipopt' cannot run here: this CasADi was built without Ipopt"

    path = tmp_path / "case.toml"
    path.write_text('[model]\nname = "diffusion2d"\nnx = 12\nnt = 12\n[[sensors]]\nstatic = [0.5, 0.5]\n'
                    '[design.transcription]\nsolver = "casadi-ipopt"\n')
    assert main(["evaluate", str(path)]) == 0  # evaluate does not need the solver
    capsys.readouterr()
    assert main(["run", "--no-search", str(path), "-q", "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("oed: error: design.transcription.solver: 'casadi-ipopt' cannot run")
    assert not (tmp_path / "out").exists()  # refused before the PDE solve and any output


def test_an_unknown_solver_names_the_installed_ones(tmp_path, capsys):
    path = tmp_path / "case.toml"
    path.write_text('[model]\nname = "diffusion2d"\nnx = 12\nnt = 12\n[[sensors]]\nstatic = [0.5, 0.5]\n'
                    '[design.transcription]\nsolver = "ipopt"\n')
    assert main(["run", "--no-search", str(path), "-q", "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("oed: error: design.transcription.solver:") and "casadi-ipopt" in err and "\n" not in err


# -- the lifecycle: built once, re-planned over the rest of the window ----------------

def test_replan_from_the_vehicles_states_over_the_rest_of_the_window(solution, d_design):
    prob = problem(solution)
    planner = PyomoDaePlanner(REGISTRY, **FAST)
    planner.setup(prob)
    nlp = planner.solver
    first = planner.make_step(prob.theta, prob.window)
    assert first.optimal and first.criteria_hifi["D"] == pytest.approx(d_design.criteria_hifi["D"], abs=1e-6)
    # half way: the vehicles are where the first plan put them; the information of [0, 0.5] is the prior
    t = 0.5
    states = first.state_at(t)
    past = fisher_information(solution, [Sensor(first.path(n)) for n in first.names], Window(0.0, t))
    second = planner.make_step(prob.theta, Window(t, 1.0), states, past, warm=first)
    assert planner.solver is nlp  # re-planned without a new NLP
    assert second.optimal and second.window == Window(t, 1.0)
    assert second.times[0] == pytest.approx(t) and second.times[-1] == pytest.approx(1.0)
    np.testing.assert_allclose(second.positions[:, 0], np.array(states), atol=1e-9)  # starts where they are
    # the re-plan's high-fidelity FIM is the past plus eq. 8 over [0.5, 1] along its paths
    future = fisher_information(solution, [Sensor(second.path(n)) for n in second.names], Window(t, 1.0))
    np.testing.assert_allclose(second.fim_hifi, past + future, rtol=1e-10)
    # nothing to gain by re-planning at the same theta: the first plan's rest is (near) optimal already
    assert second.criteria_hifi["D"] <= first.criteria_hifi["D"] + 2e-3
    assert second.criteria_hifi["D"] >= first.criteria_hifi["D"] - 2e-2
    # a new theta: a PDE solve, a refit, a warm solve -- and the plan moves
    moved = planner.make_step([0.12, 0.55, 0.85], Window(t, 1.0), states, past, warm=second)
    assert moved.optimal and planner.solver is nlp
    assert np.abs(moved.positions - second.positions).max() > 1e-3


def test_replan_agrees_with_a_fresh_build_for_that_window(solution):
    # an independent route to the same optimum: a new planner whose problem starts at t = 0.4
    t, starts = 0.4, np.array([[0.3, 0.2], [0.35, 0.5], [0.3, 0.8]])
    prob = problem(solution, starts=starts)
    planner = PyomoDaePlanner(REGISTRY, **FAST, rank=8)  # one surrogate structure for both
    planner.setup(prob)
    replan = planner.make_step(prob.theta, Window(t, 1.0), list(starts), None)
    fresh_problem = problem(solution, starts=starts, window=Window(t, 1.0))
    fresh = run(fresh_problem, PyomoDaePlanner(REGISTRY, **FAST, rank=8)).plan
    assert replan.optimal and fresh.optimal
    assert replan.criteria_hifi["D"] == pytest.approx(fresh.criteria_hifi["D"], abs=1e-6)


def test_a_criterion_without_a_declared_nlp_form_is_refused_naming_the_capability():
    from oed.core.criteria import Criterion
    from oed.core.problem import DesignProblem
    from oed_pyomo.modal import PyomoModalPlanner
    from support import CRITERIA, vehicle

    class TraceOnly(Criterion):  # no smooth NLP form declared
        name, description = "trace_only", "-trace M"

        def value(self, fim):
            return -float(np.trace(fim))

        def gradient(self, fim):
            return -np.eye(len(fim))

    plain = DesignProblem.for_sensors(MODEL, FIG2_STARTS, TraceOnly(), vehicle("single_integrator"), criteria=CRITERIA)
    for planner in (PyomoDaePlanner(REGISTRY, **FAST), PyomoModalPlanner(REGISTRY)):
        with pytest.raises(InputError) as err:
            planner.check(plain)
        assert err.value.field == "design.criterion"
        assert "trace_only" in str(err.value) and "nlp_form" in str(err.value) and "TraceOnly" in str(err.value)
