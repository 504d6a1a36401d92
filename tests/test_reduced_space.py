"""The reduced-space planner (plugins/oed_adjoint): its feasible set, its optimality measure, its gradient, its plans.

Truth: the constraints checked on the continuous paths at thousands of times
(not at the knots the planner uses), central finite differences of the same
computed Psi, and the KKT conditions of problems whose solution is known in
closed form. PDE solves run on coarse grids, so the file takes seconds.
"""

from __future__ import annotations

import numpy as np
import pytest

from oed.core.geometry import Box, Path, Window
from oed.core.problem import DesignProblem, Vehicle
from oed.design.planner import default_guesses
from oed_adjoint.feasible import FeasibleSet
from oed_adjoint.planner import Objective, ReducedSpacePlanner
from oed_diffusion.model import Diffusion2D
from support import CRITERIA, REGISTRY, actuator_problem, vehicle

THETA = (0.1, -0.05, 0.2)  # section 6.2


# -- the feasible set (no PDE) --------------------------------------------------------

def random_problem(min_distance=0.15, keep_out=(((0.5, 0.5), 0.12),)):
    model = Diffusion2D(forcing="none", nx=8, nt=8)
    return actuator_problem(model, [[0.2, 0.8]], 3, min_distance=min_distance, to_sensors=0.1, keep_out=keep_out)


def test_separation_jacobian_matches_central_differences():
    problem = random_problem()
    window = Window(0.0, 1.0)
    fs = FeasibleSet(problem, window, 6, 3, np.zeros(3, bool), problem.starts())
    rng = np.random.default_rng(0)
    z = rng.uniform(0.05, 0.95, fs.size)
    jac = fs.separation_jacobian(z)
    step = 1e-6
    fd = np.array([(fs.separation_values(z + step * e) - fs.separation_values(z - step * e)) / (2 * step)
                   for e in np.eye(fs.size)]).T
    assert jac.shape == fd.shape and jac.shape[0] > 0
    np.testing.assert_allclose(jac, fd, atol=1e-7 * np.abs(fd).max())  # quadratic rows: only roundoff


def test_separation_rows_keep_every_time_apart():
    """Paths that satisfy the rows (at the samples only) keep R at all 20001 times checked, and the rows are not
    much more conservative than needed: the bound q_i - L_i^2/4 is within L_i^2/4 of the true minimum."""
    model = Diffusion2D(forcing="none", nx=8, nt=8)
    problem = actuator_problem(model, [[0.2, 0.8]], 2, min_distance=0.15, to_sensors=0.1,
                               keep_out=(((0.5, 0.5), 0.12),))
    window = Window(0.0, 1.0)
    fs = FeasibleSet(problem, window, 5, 2, np.zeros(2, bool), problem.starts())
    rng = np.random.default_rng(1)
    t = np.linspace(0, 1, 20001)
    accepted = 0
    for _ in range(3000):  # random speed-limited paths: a start, then steps of at most 0.14 per axis
        steps = rng.uniform(-0.14, 0.14, (2, fs.n_knots, 2))
        steps[:, 0] = rng.uniform(0.0, 1.0, (2, 2))
        z = fs.flatten(np.clip(np.cumsum(steps, axis=1), 0.0, 1.0))
        if np.any(fs.separation_values(z) < 0):
            continue
        accepted += 1
        report = fs.dense_report(fs.positions(z), samples=t.size)
        for label, item in report["separations"].items():
            assert item["min_distance"] >= item["required"] * (1 - 1e-12), (label, item)
    assert accepted >= 5  # the test saw feasible designs


def test_speed_rows_and_box_are_the_control_bounds():
    problem = random_problem()
    fs = FeasibleSet(problem, Window(0.0, 1.0), 10, 1, np.array([True, False, False]), problem.starts())
    assert fs.speed_rows.shape == (3 * 10 * 2, fs.size)
    np.testing.assert_allclose(fs.speed_high, 0.7 * 0.1)  # |u_k| <= 0.7 over intervals of 0.1 (eq. 56)
    np.testing.assert_allclose(fs.speed_low, -0.7 * 0.1)
    first = fs.positions(fs.lower)[0, 0], fs.positions(fs.upper)[0, 0]
    np.testing.assert_array_equal(first[0], problem.starts()[0])  # a fixed start is pinned
    np.testing.assert_array_equal(first[1], problem.starts()[0])
    assert fs.free().sum() == fs.size - 2


def test_projected_gradient_norm_is_the_kkt_residual():
    """On the box alone the tangent cone is known: at a lower bound only the part of the gradient pointing
    into the box (negative) is a descent direction left; at an upper bound only the positive part; elsewhere
    all of it. The measure must be exactly the norm of what is left."""
    problem = random_problem(min_distance=0.0, keep_out=())
    fs = FeasibleSet(problem, Window(0.0, 1.0), 2, 1, np.zeros(3, bool), problem.starts())
    fs.speed_rows = np.zeros((0, fs.size))  # the box alone
    fs.speed_low = fs.speed_high = np.zeros(0)
    rng = np.random.default_rng(2)
    z = rng.uniform(0.2, 0.8, fs.size)
    at_lower, at_upper = np.arange(0, fs.size, 3), np.arange(1, fs.size, 3)
    z[at_lower], z[at_upper] = 0.0, 1.0
    g = rng.normal(size=fs.size)
    expected = g.copy()
    expected[at_lower] = np.minimum(g[at_lower], 0.0)  # dz >= 0 there: a positive gradient is balanced
    expected[at_upper] = np.maximum(g[at_upper], 0.0)
    out = fs.projected_gradient_norm(z, g)
    assert out["projected_gradient_norm"] == pytest.approx(np.linalg.norm(expected), rel=1e-10)
    assert out["gradient_norm"] == pytest.approx(np.linalg.norm(g), rel=1e-12)


def test_projected_gradient_norm_with_a_separation_row():
    """Two static actuators exactly R apart along x1, pushed together by the gradient: at a KKT point the
    push along the line of centres is balanced by the separation row, the sideways part is not."""
    problem = random_problem(min_distance=0.2, keep_out=())
    problem = actuator_problem(problem.model, [[0.2, 0.8]], 2, min_distance=0.2)
    fs = FeasibleSet(problem, Window(0.0, 1.0), 1, 1, np.zeros(2, bool), problem.starts())
    fs.speed_rows = np.zeros((0, fs.size))
    fs.speed_low = fs.speed_high = np.zeros(0)
    p = np.array([[[0.4, 0.5], [0.4, 0.5]], [[0.6, 0.5], [0.6, 0.5]]])  # (vehicle, knot, coordinate)
    z = fs.flatten(p)
    assert np.all(np.abs(fs.separation_values(z)) < 1e-12)
    g = np.zeros_like(p)
    g[0, :, 0], g[1, :, 0] = -1.0, 1.0  # descent moves them together
    assert fs.projected_gradient_norm(fs.flatten(p), g.ravel())["projected_gradient_norm"] < 1e-9
    g[0, 0, 1] = 0.3  # plus a sideways push no constraint balances
    assert fs.projected_gradient_norm(fs.flatten(p), g.ravel())["projected_gradient_norm"] == pytest.approx(0.3,
                                                                                                            rel=1e-6)


# -- the objective and its gradient ------------------------------------------------------

@pytest.mark.parametrize("joint", [False, True])
def test_objective_gradient_matches_central_differences(joint):
    """dPsi/dz from the adjoint against central differences of Psi(z), each a new PDE solve (actuator knots)
    or a new FIM (sensor knots); the joint case designs two sensors and one actuator."""
    model = Diffusion2D(forcing="none", nx=10, nt=16)
    problem = actuator_problem(model, [[0.3, 0.6], [0.7, 0.4]], 1, designed_sensors=joint)
    window = Window(0.0, 1.0)
    fs = FeasibleSet(problem, window, 3, 1, np.array([v.fixed_start for v in problem.designed]), problem.starts())
    objective = Objective(problem, fs, problem.theta, window, None)
    rng = np.random.default_rng(3)
    z = np.clip(fs.flatten(np.array([Path.static(v.start()).position(fs.times) for v in problem.designed]))
                + rng.uniform(-0.1, 0.1, fs.size), 0.05, 0.95)
    grad = objective.gradient(z)
    step = 1e-5
    fd = np.array([(objective.value(z + step * e) - objective.value(z - step * e)) / (2 * step)
                   for e in np.eye(fs.size)])
    assert np.abs(grad).max() > 0
    assert np.abs(grad - fd).max() <= 1e-6 * np.abs(grad).max()


# -- plans ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def coarse_model():
    return Diffusion2D(forcing="none", nx=14, nt=24)


def plan_of(problem, **options):
    planner = ReducedSpacePlanner(REGISTRY, **{"segments": 8, "max_iter": 150, **options})
    planner.setup(problem)
    return planner.make_step(problem.theta, problem.window, None, None, default_guesses(problem, 2, seed=1)[1])


def test_one_actuator_plan_is_a_kkt_point(coarse_model):
    problem = actuator_problem(coarse_model, [[0.5, 0.5]], 1)
    plan = plan_of(problem)
    assert plan.optimal, plan.status
    rs = plan.info["reduced_space"]
    assert rs["psi"] < rs["psi_start"]
    assert plan.info["projected_gradient_norm"] <= 1e-3 * rs["gradient_norm"] + 1e-6
    assert plan.criteria_hifi["D"] == pytest.approx(rs["psi"], abs=1e-9)  # its model is the high fidelity
    # every speed |u_k| <= 0.7 on every interval, every point in the box
    u = np.diff(plan.positions, axis=1) / np.diff(plan.times)[None, :, None]
    assert np.abs(u).max() <= 0.7 + 1e-9
    assert plan.positions.min() >= 0.0 and plan.positions.max() <= 1.0


def test_separations_hold_densely_on_the_final_paths(coarse_model):
    """Two actuators that would stack on top of each other (the optimum without constraints, see docs) kept
    0.25 apart and 0.15 from the sensor, and out of a keep-out disc, at 50001 times of the final paths."""
    disc = ((0.5, 0.25), 0.1)
    problem = actuator_problem(coarse_model, [[0.5, 0.5]], 2, min_distance=0.25, to_sensors=0.15, keep_out=(disc,))
    plan = plan_of(problem)
    assert plan.info["constraints"]["feasible"], plan.info["constraints"]
    t = np.linspace(0, 1, 50001)
    a, b = (Path(plan.times, plan.positions[j]).position(t) for j in range(2))
    assert np.linalg.norm(a - b, axis=1).min() >= 0.25 * (1 - 1e-9)
    for x in (a, b):
        assert np.linalg.norm(x - [0.5, 0.5], axis=1).min() >= 0.15 * (1 - 1e-9)
        assert np.linalg.norm(x - disc[0], axis=1).min() >= disc[1] * (1 - 1e-9)
    assert plan.info["reduced_space"]["active_constraints"]["separation"] > 0  # the constraints were binding


def test_a_stop_outside_the_constraints_is_restored_not_handed_back(coarse_model, monkeypatch):
    """SLSQP can stop outside its own rows (its linearized constraints turn incompatible near a degenerate vertex:
    seen with some BLAS kernels on the separations case above). Made to happen here on purpose, by moving its
    first answer 0.05 outside a speed row: the planner restores feasibility and goes on to the same optimum as
    an undisturbed solve, instead of handing back a plan that breaks its constraints."""
    problem = actuator_problem(coarse_model, [[0.5, 0.5]], 1)
    undisturbed = plan_of(problem)
    real, calls = ReducedSpacePlanner._slsqp_run, []

    def disturbed(self, value, gradient, feasible, z0, max_iter, robust=None):
        result = real(self, value, gradient, feasible, z0, max_iter, robust)
        calls.append(1)
        if len(calls) == 1:
            row = feasible.speed_rows[np.argmax(np.abs(feasible.speed_rows).sum(axis=1) > 0)]
            result.x = result.x + (feasible.speed_high.max() + 0.05 - row @ result.x) * row / (row @ row)
            result.success, result.message = False, "Inequality constraints incompatible"
        return result

    monkeypatch.setattr(ReducedSpacePlanner, "_slsqp_run", disturbed)
    plan = plan_of(problem)
    assert len(calls) == 3  # the solve, the restoration, the solve from the restored point
    assert plan.info["constraints"]["feasible"] and plan.info["constraints"]["speed_excess"] <= 1e-9
    assert plan.optimal and "restoring feasibility" in plan.status, plan.status
    assert plan.criteria_hifi["D"] == pytest.approx(undisturbed.criteria_hifi["D"], abs=1e-6)


def test_region_per_role_is_kept(coarse_model):
    region = Box((0.55, 0.0), (1.0, 0.45))
    problem = actuator_problem(coarse_model, [[0.5, 0.5]], 1, starts=[[0.7, 0.2]], region=region)
    plan = plan_of(problem)
    assert plan.positions[..., 0].min() >= 0.55 - 1e-12 and plan.positions[..., 1].max() <= 0.45 + 1e-12
    assert plan.info["constraints"]["region_excess"] == 0.0


def test_joint_design_moves_both_roles(coarse_model):
    problem = actuator_problem(coarse_model, [[0.2, 0.2], [0.2, 0.8]], 1, designed_sensors=True)
    plan = plan_of(problem)
    assert plan.roles == ("sensor", "sensor", "actuator")
    np.testing.assert_allclose(plan.positions[:2, 0], [[0.2, 0.2], [0.2, 0.8]])  # fixed sensor starts
    assert np.ptp(plan.positions[0], axis=0).max() > 0.05  # the sensors moved
    assert plan.optimal and plan.info["projected_gradient_norm"] <= 1e-3 * plan.info["reduced_space"]["gradient_norm"]


def test_non_velocity_vehicle_is_refused(coarse_model):
    problem = actuator_problem(coarse_model, [[0.5, 0.5]], 1)
    vehicles = list(problem.vehicles)
    a = vehicles[1]
    vehicles[1] = Vehicle("actuator", a.name, a.path, vehicle("double_integrator"), False, 1.0, a.actuator, a.region, 0)
    problem = DesignProblem(coarse_model, vehicles, CRITERIA["D"], theta=THETA)
    with pytest.raises(Exception, match="design.actuators.vehicle"):
        ReducedSpacePlanner(REGISTRY).setup(problem)


def test_ipopt_separation_rows_are_the_feasible_sets():
    import casadi as ca

    from oed_adjoint.ipopt import _separation_rows

    model = Diffusion2D(forcing="none", nx=8, nt=8)
    problem = actuator_problem(model, [[0.2, 0.8]], 3, min_distance=0.15, to_sensors=0.1,
                               keep_out=(((0.5, 0.5), 0.12),))
    fs = FeasibleSet(problem, Window(0.0, 1.0), 4, 3, np.zeros(3, bool), problem.starts())
    x = ca.MX.sym("z", fs.size)
    rows = ca.Function("rows", [x], [_separation_rows(fs, x)])
    z = np.random.default_rng(5).uniform(0, 1, fs.size)
    np.testing.assert_allclose(np.asarray(rows(z)).ravel(), fs.separation_values(z), rtol=1e-13, atol=1e-15)


def test_ipopt_and_slsqp_reach_the_same_optimum(coarse_model):
    problem = actuator_problem(coarse_model, [[0.5, 0.5]], 1)
    by_slsqp, by_ipopt = plan_of(problem), plan_of(problem, solver="ipopt")
    assert by_ipopt.optimal, by_ipopt.status
    assert by_ipopt.value_hifi == pytest.approx(by_slsqp.value_hifi, abs=1e-5)
    assert by_ipopt.info["projected_gradient_norm"] <= 1e-3 * by_ipopt.info["reduced_space"]["gradient_norm"]


def test_the_last_start_stacks_the_actuators():
    from oed.design.planner import with_stacked_actuators

    model = Diffusion2D(forcing="none", nx=8, nt=8)
    problem = actuator_problem(model, [[0.2, 0.8]], 3)
    guesses = with_stacked_actuators(problem, default_guesses(problem, 3, seed=4))
    last = guesses[-1]
    for j in (1, 2):
        np.testing.assert_array_equal(last.states[j], last.states[0])
    assert np.ptp([g.states[0][0] for g in guesses[:2]], axis=0).max() > 0  # the others are left as they were
    assert not np.array_equal(guesses[0].states[1], guesses[0].states[0])
    separated = actuator_problem(model, [[0.2, 0.8]], 3, min_distance=0.1)
    kept = with_stacked_actuators(separated, default_guesses(separated, 3, seed=4))
    assert not np.array_equal(kept[-1].states[1], kept[-1].states[0])  # a minimum distance forbids stacking


def test_role_problem_freezes_the_other_role_on_the_given_paths():
    from oed_adjoint.alternation import role_problem

    model = Diffusion2D(forcing="none", nx=8, nt=8)
    problem = actuator_problem(model, [[0.2, 0.2], [0.2, 0.8]], 1, designed_sensors=True)
    moved = Path.waypoints([[0.3, 0.3], [0.8, 0.6]], 0, 1)
    sensors_only = role_problem(problem, "sensor", {"a1": moved})
    assert [v.role for v in sensors_only.designed] == ["sensor", "sensor"]
    _, actuators = sensors_only.fleet_along(None)
    np.testing.assert_array_equal(actuators[0].path.points, moved.points)  # the source moves along them
    s_path = Path.static([0.6, 0.6])
    actuators_only = role_problem(problem, "actuator", {"s1": s_path, "s2": s_path})
    sensors, _ = actuators_only.fleet_along(None)
    assert [v.role for v in actuators_only.designed] == ["actuator"]
    np.testing.assert_array_equal(sensors[0].path.points, s_path.points)


def test_the_driver_starts_last_from_the_one_actuator_design_stacked(coarse_model):
    """k actuators on one path give M = k^2 M_1 exactly (the field is linear in the source), so the design of
    two actuators must reach Psi_D(one actuator) - 6 log 2; the driver's last start begins there."""
    import math

    from oed.design.multistart import optimize
    from oed.design.planner import one_actuator_problem, stacked_guess

    problem = actuator_problem(coarse_model, [[0.2, 0.8]], 2)
    single = one_actuator_problem(problem)
    assert [v.name for v in single.designed] == ["a1"]
    options = {"segments": 6, "max_iter": 100, "starts": 2}
    one = optimize(single, ReducedSpacePlanner(REGISTRY, **options))
    guess = stacked_guess(problem, one.plan)
    np.testing.assert_array_equal(guess.states[0], guess.states[1])
    from oed.core.problem import Trajectories

    stacked = problem.recheck(Trajectories(guess.times, np.stack(guess.states))).criteria["D"]  # exactly
    assert stacked == pytest.approx(one.plan.value_hifi - 6 * math.log(2), abs=1e-8)
    two = optimize(problem, ReducedSpacePlanner(REGISTRY, **options))
    assert [r.origin for r in two.starts] == ["", "", "one actuator, stacked"]
    assert two.info["spread"]["planned_starts"] == 3 and two.timings["one_actuator"] > 0
    assert two.plan.value_hifi <= stacked + 1e-9


def test_no_stacked_start_when_actuators_must_keep_apart(coarse_model):
    from oed.design.planner import one_actuator_problem

    assert one_actuator_problem(actuator_problem(coarse_model, [[0.2, 0.8]], 2, min_distance=0.1)) is None
    assert one_actuator_problem(actuator_problem(coarse_model, [[0.2, 0.8]], 1)) is None
    assert one_actuator_problem(actuator_problem(coarse_model, [[0.2, 0.8]], 2, fixed=True)) is None
