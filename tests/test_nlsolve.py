"""Tests for the Pyomo -> NL -> CasADi/Ipopt solver layer.

Every check is against an independent truth: closed-form optima, analytic
optimal-control solutions, or Pyomo's own evaluation of the model.
"""

import math
import os
import tempfile

import casadi as ca
import numpy as np
import pyomo.environ as pyo
import pytest
from pyomo.common.collections import ComponentMap
from pyomo.dae import ContinuousSet, DerivativeVar
from pyomo.repn.plugins.nl_writer import NLWriter

from oed.errors import InputError
from oed_pyomo import nlsolve

solve = nlsolve.solve_casadi_ipopt
TIGHT = {"tol": 1e-10}


def rosenbrock(x0=-1.2, y0=1.0, xub=2.0):
    m = pyo.ConcreteModel()
    m.x = pyo.Var(initialize=x0, bounds=(-1.5, xub))
    m.y = pyo.Var(initialize=y0, bounds=(-0.5, 3.0))
    m.obj = pyo.Objective(expr=(1 - m.x) ** 2 + 100 * (m.y - m.x**2) ** 2)
    return m


def kkt_quadratic():
    """min sum a_i x_i^2 s.t. sum x_i = 1  ->  x_i = (1/a_i)/sum(1/a_j)."""
    a = {1: 1.0, 2: 2.0, 3: 3.0}
    m = pyo.ConcreteModel()
    m.I = pyo.RangeSet(3)
    m.x = pyo.Var(m.I, initialize=0.0)
    m.obj = pyo.Objective(expr=sum(a[i] * m.x[i] ** 2 for i in m.I))
    m.c = pyo.Constraint(expr=sum(m.x[i] for i in m.I) == 1)
    return m, a


def kkt_truth(a):
    s = sum(1 / v for v in a.values())
    x = {i: (1 / v) / s for i, v in a.items()}
    return x, 1 / s


# --- small NLPs with known optima -------------------------------------------


def test_rosenbrock_unconstrained_optimum():
    m = rosenbrock()
    r = solve(m, options=TIGHT)
    assert r.optimal and r.status == "Solve_Succeeded"
    assert m.x.value == pytest.approx(1.0, abs=1e-6)
    assert m.y.value == pytest.approx(1.0, abs=1e-6)
    assert r.objective == pytest.approx(0.0, abs=1e-10)
    assert r.iterations > 0
    assert set(r.timings) >= {"nl_write", "casadi_build", "ipopt"}
    assert all(t >= 0 for t in r.timings.values())
    assert (r.n_variables, r.n_constraints) == (2, 0)


def test_rosenbrock_active_bound():
    # With x <= 0.5 the optimum is y = x^2, x = 0.5, f = (1 - 0.5)^2.
    m = rosenbrock(x0=0.0, y0=0.0, xub=0.5)
    r = solve(m, options=TIGHT)
    assert r.optimal
    assert m.x.value == pytest.approx(0.5, abs=1e-6)
    assert m.y.value == pytest.approx(0.25, abs=1e-6)
    assert r.objective == pytest.approx(0.25, abs=1e-8)


def test_constrained_quadratic_kkt():
    m, a = kkt_quadratic()
    r = solve(m, options=TIGHT)
    x, f = kkt_truth(a)
    assert r.optimal and r.n_constraints == 1
    for i in m.I:
        assert m.x[i].value == pytest.approx(x[i], abs=1e-8)
    assert r.objective == pytest.approx(f, abs=1e-8)


def test_maximize_sense():
    # max x*y + 5 s.t. x + y = 2  ->  x = y = 1, objective +6 (not -6).
    m = pyo.ConcreteModel()
    m.x = pyo.Var(bounds=(0, None), initialize=0.5)
    m.y = pyo.Var(bounds=(0, None), initialize=0.5)
    m.c = pyo.Constraint(expr=m.x + m.y == 2)
    m.obj = pyo.Objective(expr=m.x * m.y + 5, sense=pyo.maximize)
    r = solve(m, options=TIGHT)
    assert r.optimal
    assert r.objective == pytest.approx(6.0, abs=1e-8)
    assert (m.x.value, m.y.value) == (pytest.approx(1, abs=1e-6), pytest.approx(1, abs=1e-6))


def test_fixed_variable_keeps_value():
    m = pyo.ConcreteModel()
    m.x = pyo.Var(initialize=0.0)
    m.y = pyo.Var(initialize=0.0)
    m.z = pyo.Var(initialize=0.7)
    m.z.fix()
    m.obj = pyo.Objective(expr=(m.x - m.z) ** 2 + (m.y - 2 * m.z) ** 2 + m.z**2)
    r = solve(m, options=TIGHT)
    assert r.optimal and r.n_variables == 2
    assert m.z.fixed and m.z.value == 0.7
    assert m.x.value == pytest.approx(0.7, abs=1e-8)
    assert m.y.value == pytest.approx(1.4, abs=1e-8)
    assert r.objective == pytest.approx(0.49, abs=1e-10)


def test_infeasible_reports_status():
    m = pyo.ConcreteModel()
    m.x = pyo.Var(initialize=0.1)
    m.y = pyo.Var(initialize=0.1)
    m.disk = pyo.Constraint(expr=m.x**2 + m.y**2 <= 1)
    m.far = pyo.Constraint(expr=m.x + m.y >= 3)
    m.obj = pyo.Objective(expr=m.x + m.y)
    r = solve(m)
    assert not r.optimal
    assert r.status == "Infeasible_Problem_Detected"


def test_max_iter_and_acceptable_are_not_optimal():
    r = solve(rosenbrock(), options={"max_iter": 3})
    assert r.status == "Maximum_Iterations_Exceeded" and not r.optimal
    assert r.iterations == 3
    # Only the acceptable test can be met (tol unreachable), acceptable is loose.
    r = solve(rosenbrock(), options={"tol": 1e-30, "acceptable_tol": 1e-2,
                                      "acceptable_iter": 1})
    assert r.status == "Solved_To_Acceptable_Level" and not r.optimal


def test_initial_guess_is_honoured():
    # (x^2 - 1)^2 has minima at +1 and -1; the start decides which one.
    for x0, xstar in [(0.8, 1.0), (-0.8, -1.0)]:
        m = pyo.ConcreteModel()
        m.x = pyo.Var(initialize=x0)
        m.obj = pyo.Objective(expr=(m.x**2 - 1) ** 2)
        assert solve(m).optimal
        assert m.x.value == pytest.approx(xstar, abs=1e-6)
    # With zero iterations Ipopt returns the start point itself.
    m = rosenbrock(x0=-0.3125, y0=0.625)
    m.x.setlb(None), m.y.setlb(None), m.x.setub(None), m.y.setub(None)
    solve(m, options={"max_iter": 0})
    assert (m.x.value, m.y.value) == (-0.3125, 0.625)


def test_linear_presolve_recovers_eliminated_variables():
    # y = 2x + 1 is eliminated by presolve; min (x-1)^2 + (y-1)^2
    # -> min (x-1)^2 + 4x^2 -> x = 0.2, y = 1.4, f = 0.8.
    m = pyo.ConcreteModel()
    m.x = pyo.Var(initialize=0.0)
    m.y = pyo.Var(initialize=0.0)
    m.link = pyo.Constraint(expr=m.y == 2 * m.x + 1)
    m.obj = pyo.Objective(expr=(m.x - 1) ** 2 + (m.y - 1) ** 2)
    r = solve(m, options=TIGHT, writer_config={"linear_presolve": True})
    assert r.optimal and r.n_variables == 1 and r.n_constraints == 0
    assert m.x.value == pytest.approx(0.2, abs=1e-8)
    assert m.y.value == pytest.approx(1.4, abs=1e-8)
    assert r.objective == pytest.approx(0.8, abs=1e-10)
    # Default (no presolve): both are columns, same answer.
    m.x.value = m.y.value = 0.0
    r = solve(m, options=TIGHT)
    assert r.n_variables == 2 and m.y.value == pytest.approx(1.4, abs=1e-8)


def test_presolve_through_named_expressions():
    # Chained eliminations (y = 2x + 1, z = y - 3) inside nested Expressions:
    # obj = y^2 + y + z + x^2 = 5x^2 + 8x  ->  x = -0.8, obj = -3.2.
    m = pyo.ConcreteModel()
    m.x = pyo.Var(initialize=0.0)
    m.y = pyo.Var(initialize=0.0)
    m.z = pyo.Var(initialize=0.0)
    m.link = pyo.Constraint(expr=m.y == 2 * m.x + 1)
    m.link2 = pyo.Constraint(expr=m.z == m.y - 3)
    m.e = pyo.Expression(expr=m.y**2 + m.y + m.z)
    m.e2 = pyo.Expression(expr=m.e + m.x**2)
    m.c = pyo.Constraint(expr=pyo.exp(m.e) <= 1e6)
    m.obj = pyo.Objective(expr=m.e2)
    r = solve(m, options=TIGHT, writer_config={"linear_presolve": True})
    assert r.optimal and r.n_variables == 1
    assert (m.x.value, m.y.value, m.z.value) == (
        pytest.approx(-0.8, abs=1e-8), pytest.approx(-0.6, abs=1e-8), pytest.approx(-3.6, abs=1e-8))
    assert r.objective == pytest.approx(-3.2, abs=1e-10)


def test_unsupported_operator_gives_clear_error():
    m = pyo.ConcreteModel()
    m.x = pyo.Var(initialize=0.5)
    m.obj = pyo.Objective(expr=pyo.Expr_if(IF=m.x >= 0, THEN=m.x**2, ELSE=-m.x))
    with pytest.raises(RuntimeError, match="import_nl"):
        solve(m)


def test_scaling_factor_suffix_is_undone():
    m, a = kkt_quadratic()
    m.scaling_factor = pyo.Suffix(direction=pyo.Suffix.EXPORT)
    m.scaling_factor[m.x[1]] = 10.0
    m.scaling_factor[m.x[3]] = 0.01
    m.scaling_factor[m.c] = 5.0
    m.scaling_factor[m.obj] = 3.0
    r = solve(m, options=TIGHT)
    x, f = kkt_truth(a)
    assert r.optimal
    for i in m.I:
        assert m.x[i].value == pytest.approx(x[i], abs=1e-7)
    assert r.objective == pytest.approx(f, abs=1e-8)


def test_export_suffix_does_not_break_import():
    m, a = kkt_quadratic()
    m.ipopt_zL_in = pyo.Suffix(direction=pyo.Suffix.EXPORT)
    m.ipopt_zL_in[m.x[1]] = 0.0
    assert solve(m).optimal
    assert m.ipopt_zL_in.active  # restored after writing


# --- named Expressions (NL "defined variables") -------------------------------


def nested_expression_model(depth=6):
    """KKT quadratic whose pieces are hidden in Expressions `depth` deep."""
    a = {1: 1.0, 2: 2.0, 3: 3.0}
    m = pyo.ConcreteModel()
    m.I = pyo.RangeSet(3)
    m.L = pyo.RangeSet(depth)
    m.x = pyo.Var(m.I, initialize=0.2)
    m.sq = pyo.Expression(m.I, rule=lambda m, i: m.x[i] ** 2)
    # Each level adds and removes a linear and a nonlinear term so that
    # the defined variables carry both linear and nonlinear parts.
    def level(m, k, i):
        prev = m.sq[i] if k == 1 else m.lev[k - 1, i]
        return prev + 0.5 * m.x[i] - 0.5 * m.x[i] + 0.1 * pyo.sin(m.x[i]) - 0.1 * pyo.sin(m.x[i])
    m.lev = pyo.Expression(m.L, m.I, rule=level)
    m.cost = pyo.Expression(expr=sum(a[i] * m.lev[depth, i] for i in m.I))
    m.total = pyo.Expression(expr=sum(m.x[i] for i in m.I))
    m.c = pyo.Constraint(expr=m.total == 1)
    # Inactive nonlinear constraints sharing the same subexpressions.
    m.c_exp = pyo.Constraint(expr=pyo.exp(m.cost) + m.lev[depth, 1] <= 10)
    m.c_log = pyo.Constraint(expr=pyo.log(1 + m.cost) - m.total >= -5)
    m.obj = pyo.Objective(expr=m.cost)
    return m, a


def test_nested_expressions_solve():
    m, a = nested_expression_model()
    r = solve(m, options=TIGHT)
    x, f = kkt_truth(a)
    assert r.optimal and r.n_constraints == 3
    for i in m.I:
        assert m.x[i].value == pytest.approx(x[i], abs=1e-8)
    assert r.objective == pytest.approx(f, abs=1e-8)


def test_nl_import_matches_pyomo_evaluation():
    """CasADi's reading of the NL file must agree with Pyomo's evaluation."""
    m, _ = nested_expression_model(depth=4)
    m.y = pyo.Var(initialize=0.5, bounds=(0.1, 2))
    m.e_mix = pyo.Expression(expr=m.y ** m.x[1] / (1 + m.x[2] ** 2) + pyo.tanh(m.lev[2, 3]))
    m.c_mix = pyo.Constraint(expr=pyo.sqrt(m.y) * pyo.cos(m.e_mix) - m.x[3] / m.y <= 3)
    m.obj.expr = m.cost + m.e_mix * m.y - 2.5
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "m.nl")
        with open(path, "w") as f:
            info = NLWriter().write(m, f, linear_presolve=False)
        nlp = ca.NlpBuilder()
        nlp.import_nl(path, {})
    fg = ca.Function("fg", [ca.vertcat(*nlp.x)], [nlp.f, ca.vertcat(*nlp.g)]).expand()
    rng = np.random.default_rng(0)

    def both(xv):
        for var, v in zip(info.variables, xv):
            var.set_value(float(v))
        f, g = fg(xv)
        return (float(f), g.full().ravel(),
                pyo.value(m.obj), np.array([pyo.value(c.body) for c in info.constraints]))

    ref = both(rng.uniform(0.2, 1.0, len(info.variables)))
    for _ in range(5):
        f, g, fp, gp = both(rng.uniform(0.2, 1.0, len(info.variables)))
        assert f == pytest.approx(fp, rel=1e-12, abs=1e-12)
        # The writer moves constants into the bounds: compare differences.
        np.testing.assert_allclose(g - ref[1], gp - ref[3], rtol=1e-10, atol=1e-12)


# --- pyomo.dae optimal control with analytic solutions ------------------------


def _dae_model(nfe=10, ncp=3):
    m = pyo.ConcreteModel()
    m.t = ContinuousSet(bounds=(0, 1))
    m.x = pyo.Var(m.t, initialize=0.0)
    m.q = pyo.Var(m.t, initialize=0.0)  # running cost as a state: exact quadrature
    m.u = pyo.Var(m.t, initialize=0.0)
    m.dx = DerivativeVar(m.x, wrt=m.t)
    m.dq = DerivativeVar(m.q, wrt=m.t)
    return m


def _discretize(m, nfe=10, ncp=3):
    pyo.TransformationFactory("dae.collocation").apply_to(
        m, wrt=m.t, nfe=nfe, ncp=ncp, scheme="LAGRANGE-RADAU")


def test_dae_min_energy_transfer():
    # min int u^2, x' = u, x(0) = 0, x(1) = 1  ->  u = 1, x = t, cost 1.
    m = _dae_model()
    m.ode = pyo.Constraint(m.t, rule=lambda m, t: m.dx[t] == m.u[t] if t > 0 else pyo.Constraint.Skip)
    m.cost = pyo.Constraint(m.t, rule=lambda m, t: m.dq[t] == m.u[t] ** 2 if t > 0 else pyo.Constraint.Skip)
    m.x[0].fix(0.0)
    m.q[0].fix(0.0)
    m.xf = pyo.Constraint(expr=m.x[1] == 1.0)
    m.obj = pyo.Objective(expr=m.q[1])
    _discretize(m)
    r = solve(m, options=TIGHT)
    assert r.optimal
    assert r.objective == pytest.approx(1.0, abs=1e-8)
    # pyomo.dae stores collocation points rounded to 6 decimals while the
    # collocation weights use the exact roots, hence 1e-6 rather than 1e-8.
    for t in m.t:
        assert m.x[t].value == pytest.approx(t, abs=1e-6)
        if t > 0:
            assert m.u[t].value == pytest.approx(1.0, abs=1e-7)


def test_dae_lq_regulator():
    # min int (x^2 + u^2), x' = u, x(0) = 1, free end:
    # x = cosh(1-t)/cosh(1), u = -sinh(1-t)/cosh(1), cost tanh(1).
    m = _dae_model()
    m.ode = pyo.Constraint(m.t, rule=lambda m, t: m.dx[t] == m.u[t] if t > 0 else pyo.Constraint.Skip)
    m.cost = pyo.Constraint(
        m.t, rule=lambda m, t: m.dq[t] == m.x[t] ** 2 + m.u[t] ** 2 if t > 0 else pyo.Constraint.Skip)
    m.x[0].fix(1.0)
    m.q[0].fix(0.0)
    m.obj = pyo.Objective(expr=m.q[1])
    _discretize(m, nfe=10, ncp=3)
    r = solve(m, options=TIGHT)
    assert r.optimal and r.iterations > 0
    # Radau, ncp=3 (order 5), h=0.1: measured errors are cost ~1e-9,
    # x ~1e-7 (incl. the 6-decimal rounding of m.t), u ~2e-5 (lower stage order).
    assert r.objective == pytest.approx(math.tanh(1.0), abs=1e-7)
    c1 = math.cosh(1.0)
    x_err = max(abs(m.x[t].value - math.cosh(1 - t) / c1) for t in m.t)
    u_err = max(abs(m.u[t].value + math.sinh(1 - t) / c1) for t in m.t if t > 0)
    assert x_err < 1e-6
    assert u_err < 5e-5
    # x0, q0 fixed; u0, dx0, dq0 appear in no active constraint -> not written
    assert r.n_variables == len(m.t) * 5 - 5


def test_undiscretized_dae_is_rejected():
    m = _dae_model()
    m.ode = pyo.Constraint(m.t, rule=lambda m, t: m.dx[t] == m.u[t])
    m.obj = pyo.Objective(expr=m.x[1] ** 2)
    with pytest.raises(RuntimeError, match="not discretized"):
        solve(m)


# --- API details ----------------------------------------------------------------


def test_no_active_objective_raises():
    m = rosenbrock()
    m.obj.deactivate()
    with pytest.raises(RuntimeError, match="no active objective"):
        solve(m)


def test_dispatch_and_available():
    avail = nlsolve.available_solvers()
    assert avail == {"casadi-ipopt": True}
    m, a = kkt_quadratic()
    assert nlsolve.solve(m, "casadi-ipopt", options=TIGHT).optimal
    with pytest.raises(ValueError, match="casadi-ipopt"):
        nlsolve.solve(m, solver="snopt")


def test_all_fixed_and_trivially_infeasible():
    m = pyo.ConcreteModel()
    m.x = pyo.Var(initialize=2.0)
    m.x.fix()
    m.obj = pyo.Objective(expr=m.x**2 + 1)
    r = solve(m)
    assert r.optimal and r.n_variables == 0 and r.objective == 5.0
    m.bad = pyo.Constraint(expr=m.x >= 3)  # only fixed variables, violated
    r = solve(m)
    assert r.status == "Infeasible_Problem_Detected" and not r.optimal


# --- parameters: one build, many parameter values ------------------------------

def param_var(value):
    """A parameter as the NLP layer wants it: a Var with lb = ub = value, not fixed."""
    return pyo.Var(initialize=value, bounds=(value, value))


def projection_model():
    """min a (x1 - p1)^2 + (x2 - p2)^2  s.t.  x1 + x2 <= c, with parameters p, c, a."""
    m = pyo.ConcreteModel()
    m.x = pyo.Var([1, 2], initialize=0.0)
    m.p = pyo.Var([1, 2], initialize=0.0, bounds=(0.0, 0.0))
    m.c = param_var(1.0)
    m.a = param_var(1.0)
    m.obj = pyo.Objective(expr=m.a * (m.x[1] - m.p[1]) ** 2 + (m.x[2] - m.p[2]) ** 2)
    m.budget = pyo.Constraint(expr=m.x[1] + m.x[2] <= m.c)
    return m


def projection_truth(p1, p2, c, a):
    # KKT: 2a(x1 - p1) + lam = 0, 2(x2 - p2) + lam = 0, lam >= 0 complementary to x1 + x2 <= c.
    lam = max(0.0, 2 * (p1 + p2 - c) / (1 + 1 / a))
    x1, x2 = p1 - lam / (2 * a), p2 - lam / 2
    return (x1, x2), a * (x1 - p1) ** 2 + (x2 - p2) ** 2


# Active bounds and inequalities exactly (Ipopt relaxes them by 1e-8 by default).
EXACT = {"tol": 1e-10, "bound_relax_factor": 0.0}
PROJECTION_CASES = [(1.0, 2.0, 1.0, 1.0), (0.3, -0.2, 1.0, 4.0), (2.5, 0.5, -1.0, 0.25), (-1.0, 3.0, 0.5, 2.0)]


def test_parameters_one_build_many_values_closed_form():
    m = projection_model()
    solver = nlsolve.CasadiIpopt(m, parameters=[m.p, m.c, m.a], options=EXACT)
    assert solver.n_parameters == 4 and [v.name for v in solver.parameters] == ["p[1]", "p[2]", "c", "a"]
    assert [v.name for v in solver.decision_variables] == ["x[1]", "x[2]"]
    build = dict(solver.timings)
    for k, (p1, p2, c, a) in enumerate(PROJECTION_CASES):
        if k % 3 == 0:  # the model's values (lb = ub kept by the caller)
            for var, val in ((m.p[1], p1), (m.p[2], p2), (m.c, c), (m.a, a)):
                var.setlb(val), var.setub(val)
                var.set_value(val)
            r = solver.solve()
        elif k % 3 == 1:  # a mapping (VarData are unhashable: a ComponentMap)
            r = solver.solve(ComponentMap([(m.p[1], p1), (m.p[2], p2), (m.c, c), (m.a, a)]))
        else:  # values in the order given
            r = solver.solve(np.array([p1, p2, c, a]))
        (x1, x2), f = projection_truth(p1, p2, c, a)
        assert r.optimal and (r.n_variables, r.n_constraints, r.n_parameters) == (2, 1, 4)
        assert (m.x[1].value, m.x[2].value) == (pytest.approx(x1, abs=1e-8), pytest.approx(x2, abs=1e-8))
        assert r.objective == pytest.approx(f, abs=1e-9)
        # the model now describes the problem just solved: value = lb = ub
        for var, val in ((m.p[1], p1), (m.p[2], p2), (m.c, c), (m.a, a)):
            assert var.value == val and var.bounds == (val, val)
        assert set(r.timings) >= {"nl_write", "casadi_build", "ipopt", "parameter_update", "model_io"}
        assert {k: r.timings[k] for k in build} == build  # built once
    # a mapping overrides only what it names
    r = solver.solve(ComponentMap([(m.c, 10.0)]))
    (x1, x2), _ = projection_truth(m.p[1].value, m.p[2].value, 10.0, m.a.value)
    assert r.optimal and m.x[1].value == pytest.approx(x1, abs=1e-8)


def test_parameters_equal_a_fresh_build_with_fixed_values():
    """A nonlinear model, parameters in objective and constraints, against today's route with fix()."""
    def model():
        m = pyo.ConcreteModel()
        m.x = pyo.Var([1, 2, 3], initialize=0.5, bounds=(-3, 3))
        m.k = pyo.Var([1, 2], initialize=1.0, bounds=(1.0, 1.0))
        m.r = param_var(1.0)
        m.disk = pyo.Constraint(expr=m.x[1] ** 2 + m.k[1] * m.x[2] ** 2 <= m.r ** 2)
        m.link = pyo.Constraint(expr=m.x[3] == pyo.exp(m.k[2] * m.x[1]) - 1)
        m.obj = pyo.Objective(expr=(m.x[1] - 2) ** 2 + m.k[2] * (m.x[2] - 1) ** 4 + m.x[3] ** 2 * m.r)
        return m

    m = model()
    solver = nlsolve.CasadiIpopt(m, parameters=[m.k, m.r], options=TIGHT)
    for values in ([1.0, 1.0, 1.0], [2.0, 0.5, 0.8], [0.7, 1.5, 1.3]):
        for v in m.x.values():
            v.set_value(0.5)
        r = solver.solve(values)
        fresh = model()
        for var, val in zip([fresh.k[1], fresh.k[2], fresh.r], values):
            var.setlb(val), var.setub(val)
            var.fix(val)
        rf = solve(fresh, options=TIGHT)
        assert r.optimal and rf.optimal and rf.n_variables == r.n_variables == 3
        assert r.objective == pytest.approx(rf.objective, abs=1e-10)
        for i in m.x:
            assert m.x[i].value == pytest.approx(fresh.x[i].value, abs=1e-7)


def test_parameters_with_scaling_factors():
    m = projection_model()
    m.scaling_factor = pyo.Suffix(direction=pyo.Suffix.EXPORT)
    m.scaling_factor[m.x[1]] = 10.0
    m.scaling_factor[m.x[2]] = -0.5  # a negative factor swaps the bounds
    m.scaling_factor[m.p[2]] = 4.0
    m.scaling_factor[m.c] = 0.01
    m.scaling_factor[m.budget] = 3.0
    m.x[2].setub(0.25)
    solver = nlsolve.CasadiIpopt(m, parameters=[m.p, m.c, m.a], options=EXACT)
    for p1, p2, c, a in PROJECTION_CASES:
        r = solver.solve([p1, p2, c, a])
        (x1, x2), f = projection_truth(p1, p2, c, a)
        if x2 > 0.25:  # the bound is active: x2 = 0.25, x1 = min(p1, c - 0.25)
            x2 = 0.25
            x1 = min(p1, c - x2)
            f = a * (x1 - p1) ** 2 + (x2 - p2) ** 2
        assert r.optimal
        assert (m.x[1].value, m.x[2].value) == (pytest.approx(x1, abs=1e-8), pytest.approx(x2, abs=1e-8))
        assert r.objective == pytest.approx(f, abs=1e-9)


def test_decision_bounds_are_read_at_each_solve():
    m = projection_model()
    solver = nlsolve.CasadiIpopt(m, parameters=[m.p, m.c, m.a], options=EXACT)
    values = [1.0, 2.0, 10.0, 1.0]  # budget inactive: x = p
    assert solver.solve(values).optimal and m.x[2].value == pytest.approx(2.0, abs=1e-8)
    m.x[2].setub(1.5)  # now active
    assert solver.solve(values).optimal and m.x[2].value == pytest.approx(1.5, abs=1e-9)
    m.x[2].setub(None)
    m.x[1].setlb(0.25), m.x[1].setub(0.25)  # a column pinned by lb = ub
    assert solver.solve(values).optimal and m.x[1].value == pytest.approx(0.25, abs=1e-12)
    m.x[1].setlb(None), m.x[1].setub(None)
    m.x[1].fix(-0.5)  # fix() after the build: lb = ub = its value
    r = solver.solve(values)
    assert r.optimal and m.x[1].value == -0.5 and m.x[2].value == pytest.approx(2.0, abs=1e-8)
    assert r.objective == pytest.approx(1.5**2, abs=1e-9)


def test_parameters_with_linear_presolve():
    # y = 2x + 1 is presolved away; the parameter p must stay a parameter although lb = ub:
    # min (x - p)^2 + (y - 1)^2 = (x - p)^2 + 4 x^2  ->  x = p/5, y = 2p/5 + 1, f = 4p^2/5.
    m = pyo.ConcreteModel()
    m.x = pyo.Var(initialize=0.0)
    m.y = pyo.Var(initialize=0.0)
    m.p = param_var(1.0)
    m.link = pyo.Constraint(expr=m.y == 2 * m.x + 1)
    m.obj = pyo.Objective(expr=(m.x - m.p) ** 2 + (m.y - 1) ** 2)
    solver = nlsolve.CasadiIpopt(m, parameters=[m.p], options=TIGHT, writer_config={"linear_presolve": True})
    assert m.p.bounds == (1.0, 1.0)  # lifted only while the file was written
    for p in (1.0, -2.0, 3.5):
        r = solver.solve([p])
        assert r.optimal and r.n_variables == 1 and r.n_constraints == 0
        assert (m.x.value, m.y.value) == (pytest.approx(p / 5, abs=1e-8), pytest.approx(2 * p / 5 + 1, abs=1e-8))
        assert r.objective == pytest.approx(4 * p**2 / 5, abs=1e-10)


def test_unused_parameter_is_reported():
    m = projection_model()
    m.spare = param_var(3.0)
    solver = nlsolve.CasadiIpopt(m, parameters=[m.p, m.c, m.a, m.spare], options=TIGHT)
    assert solver.unused_parameters == [m.spare]
    r = solver.solve([1.0, 2.0, 1.0, 1.0, 7.0])
    assert r.optimal and m.spare.value == 7.0
    assert m.x[1].value == pytest.approx(projection_truth(1.0, 2.0, 1.0, 1.0)[0][0], abs=1e-8)


# pyomo.dae: x' = u on [t0, t0 + T] in normalized time tau in [0, 1] (t = t0 + T tau),
# min int (x - t)^2 + u^2 dt, x(t0) = x0, free end. With e = x - t and s = t - t0:
# e'' = e, e(0) = a = x0 - t0, u(T) = 0 i.e. e'(T) = -1, so e = a cosh s + b sinh s with
# b = -(1 + a sinh T) / cosh T, u = e' + 1, and the cost (e^2 + e'^2 = (a^2+b^2) cosh 2s + 2ab sinh 2s)
#   J = (a^2 + b^2) sinh(2T)/2 + ab (cosh(2T) - 1) + 2 (e(T) - a) + T.

def tracking_truth(x0, t0, T):
    a = x0 - t0
    b = -(1 + a * math.sinh(T)) / math.cosh(T)
    e = lambda s: a * math.cosh(s) + b * math.sinh(s)
    cost = (a * a + b * b) * math.sinh(2 * T) / 2 + a * b * (math.cosh(2 * T) - 1) + 2 * (e(T) - a) + T
    return (lambda t: e(t - t0) + t), (lambda t: a * math.sinh(t - t0) + b * math.cosh(t - t0) + 1), cost


def tracking_model(nfe=10, ncp=3):
    m = pyo.ConcreteModel()
    m.tau = ContinuousSet(bounds=(0, 1))
    m.t0 = param_var(0.0)
    m.T = param_var(1.0)
    m.x = pyo.Var(m.tau, initialize=0.0)
    m.q = pyo.Var(m.tau, initialize=0.0)
    m.u = pyo.Var(m.tau, initialize=0.0)
    m.dx = DerivativeVar(m.x, wrt=m.tau)
    m.dq = DerivativeVar(m.q, wrt=m.tau)
    skip = pyo.Constraint.Skip
    m.ode = pyo.Constraint(m.tau, rule=lambda m, s: m.dx[s] == m.T * m.u[s] if s > 0 else skip)
    m.cost = pyo.Constraint(m.tau, rule=lambda m, s: m.dq[s] == m.T * (
        (m.x[s] - m.t0 - m.T * s) ** 2 + m.u[s] ** 2) if s > 0 else skip)
    m.q[0].fix(0.0)
    m.x[0].setlb(1.0), m.x[0].setub(1.0)  # x(t0): a parameter
    m.obj = pyo.Objective(expr=m.q[1])
    pyo.TransformationFactory("dae.collocation").apply_to(m, wrt=m.tau, nfe=nfe, ncp=ncp, scheme="LAGRANGE-RADAU")
    return m


TRACKING_CASES = [(1.0, 0.0, 1.0), (0.5, 0.3, 0.7), (-0.4, 1.2, 2.0), (2.0, -0.5, 0.5)]


def test_dae_start_state_and_horizon_as_parameters():
    m = tracking_model()
    solver = nlsolve.CasadiIpopt(m, parameters=[m.x[0], m.t0, m.T], options=TIGHT)
    # x0 is a parameter, q0 fixed; u0, dx0, dq0 are in no constraint
    assert solver.n_parameters == 3 and len(solver.decision_variables) == len(m.tau) * 5 - 5
    for x0, t0, T in TRACKING_CASES:
        r = solver.solve([x0, t0, T])
        x_true, u_true, cost = tracking_truth(x0, t0, T)
        assert r.optimal, r.status
        # Radau, ncp = 3, 10 elements of length T/10. Measured for these cases (T <= 2): cost error <= 9.4e-8;
        # x <= 1.4e-6, which is the 6-decimal rounding of the tau points (pyomo.dae; the weights use the exact
        # roots) times T |x'|, not the scheme (nfe = 20 gives the same); u <= 1.9e-4 (stage order 3: 2.5e-5
        # at nfe = 20).
        assert r.objective == pytest.approx(cost, abs=3e-7)
        assert max(abs(m.x[s].value - x_true(t0 + T * s)) for s in m.tau) < 3e-6
        assert max(abs(m.u[s].value - u_true(t0 + T * s)) for s in m.tau if s > 0) < 4e-4
        # and equal to a fresh, non-parametric build with the values fixed
        fresh = m.clone()
        for var in (fresh.x[0], fresh.t0, fresh.T):
            var.fix()
        x_par = [m.x[s].value for s in m.tau]
        rf = solve(fresh, options=TIGHT)
        assert rf.optimal and rf.objective == pytest.approx(r.objective, abs=1e-10)
        assert np.allclose([fresh.x[s].value for s in fresh.tau], x_par, atol=1e-8)


def test_warm_start_with_multipliers_not_slower():
    m = tracking_model()
    for s in m.tau:
        m.u[s].setlb(-0.8)  # an active bound on part of the path, so lam_x matters
    solver = nlsolve.CasadiIpopt(m, parameters=[m.x[0], m.t0, m.T], options=TIGHT)
    base = np.array([2.0, 0.0, 1.0])
    r0 = solver.solve(base)
    assert r0.optimal and r0.warm is not None
    assert r0.warm.lam_x.shape == (len(solver.decision_variables),) and r0.warm.lam_g.shape == (r0.n_constraints,)
    assert any(abs(m.u[s].value + 0.8) < 1e-6 for s in m.tau if s > 0)
    start = [(v, v.value) for v in solver.decision_variables]
    for k, factor in enumerate((1.05, 0.95, 1.10)):
        values = base * factor
        for v, val in start:
            v.set_value(val, skip_validation=True)
        cold = solver.solve(values)
        x_cold = [m.x[s].value for s in m.tau]
        for v, val in start:
            v.set_value(val, skip_validation=True)
        warm = solver.solve(values, warm=r0.warm)
        print(f"re-solve at {factor} x (x0, t0, T): {cold.iterations} iterations from the primal start, "
              f"{warm.iterations} with the multipliers too")
        assert cold.optimal and warm.optimal
        assert warm.iterations <= cold.iterations
        assert warm.objective == pytest.approx(cold.objective, abs=1e-9)
        assert np.allclose([m.x[s].value for s in m.tau], x_cold, atol=1e-7)
    assert "warm_build" in warm.timings
    # a dict form of the multipliers, and a model without constraints
    assert solver.solve(base, warm={"lam_x": r0.warm.lam_x, "lam_g": r0.warm.lam_g}).optimal
    mr = rosenbrock()
    rs = nlsolve.CasadiIpopt(mr, options=TIGHT)
    r = rs.solve()
    assert rs.solve(warm=r.warm).optimal and mr.x.value == pytest.approx(1.0, abs=1e-6)


# --- parameters: clear errors ------------------------------------------------


def test_fixed_parameter_is_rejected():
    m = projection_model()
    m.c.fix(1.0)
    with pytest.raises(InputError, match=r"parameters: 'c' is fixed.*lb = ub"):
        nlsolve.CasadiIpopt(m, parameters=[m.p, m.c])


def test_parameter_only_constraint_is_rejected():
    m = projection_model()
    m.sane = pyo.Constraint(expr=m.c * m.a <= 10)
    with pytest.raises(InputError, match=r"constraint 'sane' depends on parameters only"):
        nlsolve.CasadiIpopt(m, parameters=[m.p, m.c, m.a])


def test_parameter_eliminated_by_presolve_is_rejected():
    m = projection_model()
    m.tie = pyo.Constraint(expr=2 * m.x[1] - m.p[1] == 0)  # presolve solves for the coefficient nearer 1: p[1]
    with pytest.raises(InputError, match=r"'p\[1\]' was eliminated by the NL writer's linear presolve"):
        nlsolve.CasadiIpopt(m, parameters=[m.p, m.c, m.a], writer_config={"linear_presolve": True})
    assert m.p[1].bounds == (0.0, 0.0)  # restored
    assert nlsolve.CasadiIpopt(m, parameters=[m.p, m.c, m.a]).n_parameters == 4  # fine without presolve


def test_bad_parameters_and_values_are_named():
    m = projection_model()
    other = projection_model()
    m.k = pyo.Param(initialize=1.0, mutable=True)
    with pytest.raises(InputError, match=r"parameters: entry 0 .* not a Pyomo Var"):
        nlsolve.CasadiIpopt(m, parameters=[m.k])
    with pytest.raises(InputError, match="belongs to another model"):
        nlsolve.CasadiIpopt(m, parameters=[other.c])
    with pytest.raises(InputError, match="'c' is given twice"):
        nlsolve.CasadiIpopt(m, parameters=[m.c, m.p, m.c])
    solver = nlsolve.CasadiIpopt(m, parameters=[m.p, m.c, m.a])
    with pytest.raises(InputError, match=r"parameter_values: needs 4 values .* got shape \(3,\)"):
        solver.solve([1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="parameter_values: 'x\\[1\\]' is not one of the parameters"):
        solver.solve(ComponentMap([(m.x[1], 1.0)]))
    with pytest.raises(InputError, match="parameter_values: 'c' needs a finite value, got nan"):
        solver.solve([0.0, 0.0, float("nan"), 1.0])
    m.a.set_value(None)
    with pytest.raises(InputError, match="parameters: 'a' needs a finite value, got None"):
        solver.solve()
    m.a.set_value(1.0)
    r = solver.solve()
    with pytest.raises(InputError, match=r"warm.lam_x: needs 2 finite values, got 3"):
        solver.solve(warm={"lam_x": [0, 0, 0], "lam_g": [0]})
    with pytest.raises(InputError, match="warm: needs lam_x and lam_g"):
        solver.solve(warm=[r.warm.lam_x])
