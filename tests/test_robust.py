"""Robust designs ([design.robust], oed.core.robust, oed.design.robust).

Truth: the definitions of the risk measures (the mean of the worst alpha share, the maximum), central finite
differences of the exact aggregate (away from ties) and of the robust cheap model over the knots, analytic
minimax optima of quadratics for the epigraph form, a smoothed surrogate's optimum for comparison, the nominal
design's own Psi at theta^0, and a mirror symmetry of the diffusion problem: with the wave forcing (a function of x1 alone)
the reflection x2 -> 1 - x2 maps the field at theta = (a, b, c) to the field at T theta = (a + c, b, -c), a
linear reparametrization with |det T| = 1, so Psi_D(x1, x2; theta) = Psi_D(x1, 1 - x2; T theta) exactly, and a
fine scan of our own of eq. 8 for one static sensor. The driver keeps the best of its candidates with the
nominal design among them, so a value at or below the nominal one proves nothing by itself: where the robust
search must win, the record says the nominal design was not the one kept (`kept_nominal`), by a stated margin.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import oed
from oed.core.fim import fisher_information
from oed.core.fleet import Path, Sensor
from oed.core.problem import Trajectories
from oed.core.robust import Aggregate, combine, epigraph_minimize, value_at_risk
from oed.design import robust
from oed.design.search import Knots, SearchOptions
from oed.design.search_models import RobustCheapModel
from oed.errors import InputError

CASE = """
title = "robust test"
[model]
name = "diffusion2d"
theta = [0.1, 0.6, 0.8]
forcing = "wave"
[grid]
nx = 13
nt = 20
[horizon]
tf = 1.0
{sensors}
[design]
criterion = "D"
initial_positions = "{starts}"
[design.vehicle]
name = "single_integrator"
max_speed = 0.7
[design.robust]
{robust}
"""
THREE = "\n".join(f"[[sensors]]\nname = \"s{j + 1}\"\nstatic = [0.1, {x2}]" for j, x2 in enumerate((0.1, 0.5, 0.9)))
ONE = "[[sensors]]\nname = \"s1\"\nstatic = [0.5, 0.5]"
BOX = 'distribution = "uniform"\nlow = [0.05, 0.2, 0.4]\nhigh = [0.15, 1.0, 1.2]'


def case(robust_table: str, sensors: str = THREE, starts: str = "fixed"):
    return oed.parse_case(CASE.format(sensors=sensors, starts=starts, robust=robust_table))


def problem(robust_table: str, **kw):
    return oed.design_problem(case(robust_table, **kw))


# -- the risk measures -------------------------------------------------------------

def test_worst_above_cvar_above_expected_and_cvar_is_the_worst_share():
    rng = np.random.default_rng(3)
    for _ in range(20):
        s = rng.normal(size=16)
        w = np.full(16, 1 / 16)
        expected = Aggregate("expected").value(s, w)
        worst = Aggregate("worst").value(s, w)
        cvar = Aggregate("cvar", alpha=0.25).value(s, w)
        assert worst >= cvar >= expected
        assert cvar == pytest.approx(np.sort(s)[-4:].mean(), abs=1e-14)  # the worst 4 of 16, by definition
        assert worst == s.max() and expected == pytest.approx(s.mean(), abs=1e-14)
        # Rockafellar-Uryasev: at t = the value at risk, t + (1/alpha) sum w max(s - t, 0) is the CVaR
        t = value_at_risk(s, w, 0.25)
        assert t + w @ np.maximum(s - t, 0.0) / 0.25 == pytest.approx(cvar, abs=1e-12)


@pytest.mark.parametrize("kind", ["expected", "worst", "cvar"])
@pytest.mark.parametrize("relative", [False, True])
def test_combine_gradient_against_finite_differences(kind, relative):
    """dR/dpsi (K, L) of the exact aggregate (lost sets included), away from ties, against central differences."""
    rng = np.random.default_rng(7)
    psi = rng.normal(scale=0.05, size=(6, 3))
    w = rng.uniform(0.5, 1.5, 6)
    w /= w.sum()
    reference = rng.normal(scale=0.02, size=6) if relative else None
    aggregate = Aggregate(kind, alpha=0.3)
    # the exact aggregate's subgradient, away from ties, is its derivative too
    _, exact, _ = combine(psi, w, aggregate, reference)
    fd_exact = np.zeros_like(psi)
    for idx in np.ndindex(*psi.shape):
        e = np.zeros_like(psi)
        e[idx] = 1e-9
        fd_exact[idx] = (combine(psi + e, w, aggregate, reference)[0] - combine(psi - e, w, aggregate, reference)[0]) / 2e-9
    np.testing.assert_allclose(exact, fd_exact, atol=1e-5)


@pytest.mark.parametrize("kind,lose", [("expected", 0), ("worst", 0), ("cvar", 1)])
def test_robust_cheap_model_gradient_against_finite_differences(kind, lose):
    """The global phase's robust model: per-sample Psi over the knots and their gradients (the epigraph form's
    rows), the exact aggregate and its gradient (unique active set at a generic point)."""
    p = problem(f"{BOX}\nsamples = 3\naggregate = \"{kind}\"\nalpha = 0.5\nlose = {lose}")
    model = RobustCheapModel(p, p.window, None)
    space = Knots(p, p.window, 4)
    rng = np.random.default_rng(1)
    starts = p.starts()[:, None, :]
    steps = 0.08 * (0.5 - starts) / np.abs(0.5 - starts).clip(0.1) + rng.normal(scale=0.02, size=space.shape)
    steps[:, 0] = 0.0
    knots = space.feasible(starts + np.cumsum(steps, axis=1))  # walks toward the centre, well inside
    value, grad = model.value_and_gradient(space.times, knots)
    assert np.isfinite(value)
    h = 1e-6
    for idx in [(0, 2, 0), (1, 3, 1), (2, 4, 0), (2, 1, 1)]:
        e = np.zeros_like(knots)
        e[idx] = h
        fd = (model.value_and_gradient(space.times, knots + e)[0] - model.value_and_gradient(space.times, knots - e)[0]) / (2 * h)
        assert grad[idx] == pytest.approx(fd, rel=1e-4, abs=1e-6)
        psi_up, psi_down = model.per_sample(space.times, knots + e)[0], model.per_sample(space.times, knots - e)[0]
        psi, grads = model.per_sample(space.times, knots)
        np.testing.assert_allclose(grads[(...,) + idx], (psi_up - psi_down) / (2 * h), rtol=1e-4, atol=1e-6)
    assert model.epigraph == (kind != "expected" or lose > 0)


# -- the epigraph form ----------------------------------------------------------------

def _quadratics(rows):
    """psi (K, L) and its Jacobian (K, L, 1) of quadratics a (z - b)^2 given as rows of (a, b) pairs."""
    def per_sample(z):
        a, b = (np.array([[pair[i] for pair in row] for row in rows], dtype=float) for i in (0, 1))
        return a * (z[0] - b) ** 2, (2 * a * (z[0] - b))[..., None]
    return per_sample


@pytest.mark.parametrize("kind,alpha,rows,weights,constraint,z_star,value", [
    # max((z - 1)^2, 2 (z + 1)^2): the two meet at z^2 + 6 z + 1 = 0, z = -3 + sqrt 8
    ("worst", 0.25, [[(1, 1)], [(2, -1)]], [0.5, 0.5], None, -3 + np.sqrt(8), (np.sqrt(8) - 4) ** 2),
    # the same with z >= 0: the minimax on the constraint, where 2 (z + 1)^2 = 2 is the larger
    ("worst", 0.25, [[(1, 1)], [(2, -1)]], [0.5, 0.5], 0.0, 0.0, 2.0),
    # CVaR_2/3 of ((z - 1)^2, 2 (z + 1)^2, 0): the mean of the two largest, (3 z^2 + 2 z + 3) / 2, least at -1/3
    ("cvar", 2 / 3, [[(1, 1)], [(2, -1)], [(0, 0)]], [1 / 3] * 3, None, -1 / 3, 4 / 3),
    # expected with two lost sets per sample: (|z| + 1)^2 / 2 + (z - 2)^2 (rows 2 (z - 2)^2 and 0), least at z = 1
    ("expected", 0.25, [[(1, 1), (1, -1)], [(2, 2), (0, 0)]], [0.5, 0.5], None, 1.0, 3.0),
])
def test_epigraph_form_reaches_the_analytic_minimax_of_quadratics(kind, alpha, rows, weights, constraint, z_star,
                                                                   value):
    constraints = [] if constraint is None else [{"type": "ineq", "fun": lambda z: z - constraint,
                                                  "jac": lambda z: np.ones((1, 1))}]
    per_sample = _quadratics(rows)
    result = epigraph_minimize(per_sample, np.array([0.7]), np.array(weights), Aggregate(kind, alpha),
                               constraints=constraints, options={"maxiter": 200, "ftol": 1e-14})
    assert result.x[0] == pytest.approx(z_star, abs=1e-6)
    exact = combine(per_sample(result.x)[0], np.array(weights), Aggregate(kind, alpha))[0]
    assert exact == pytest.approx(value, abs=1e-6)
    assert float(result.fun) == pytest.approx(value, abs=1e-6)  # the form's optimum is the aggregate's


def test_epigraph_optimum_of_the_robust_model_no_worse_than_the_smoothed_one_and_minimax():
    """The worst loss over 4 samples (Psi* per sample from its own SLSQP run) minimized by SLSQP on the knots:
    in the epigraph form (the global phase's `local_optimum`) and, as the planners did before, on tau log sum
    exp(s / tau), tau = 0.01, from the same start. The epigraph optimum's exact worst is at or below the smoothed
    optimum's, and at least two samples are active there (a minimax optimum's property)."""
    from scipy.optimize import minimize
    from scipy.special import logsumexp

    from oed.design.search import local_optimum

    p = problem(f"{BOX}\nsamples = 4\naggregate = \"worst\"")
    space = Knots(p, p.window, 5)
    knots = space.feasible(np.repeat(p.starts()[:, None, :], space.segments + 1, axis=1))
    own = RobustCheapModel(p, p.window, None)
    reference = np.array([local_optimum(row[0], space, knots, 300)[0] for row in own.models])
    model = RobustCheapModel(p, p.window, None, reference)
    assert model.epigraph
    value, found, converged = local_optimum(model, space, knots, 300)
    losses = model.per_sample(space.times, found)[0][:, 0] - reference
    assert converged and value == pytest.approx(losses.max(), abs=1e-12)
    assert np.sum(losses >= losses.max() - 1e-6) >= 2

    free, tau = space.free, 0.01
    box = space.lower.reshape(space.shape), space.upper.reshape(space.shape)

    def smoothed(z):
        psi, grads = model.per_sample(space.times, np.clip(space.full(z), *box))
        s = psi[:, 0] - reference
        soft = tau * logsumexp(s / tau)
        return soft, np.exp(s / tau - soft / tau) @ grads.reshape(len(s), -1)[:, free]

    rows = [{"type": "ineq", "fun": lambda z: space.jacobian @ z + space.offset, "jac": lambda z: space.jacobian}]
    result = minimize(smoothed, np.ascontiguousarray(knots.ravel()[free]), jac=True, method="SLSQP",
                      bounds=space.bounds, constraints=rows, options={"maxiter": 300, "ftol": 1e-8})
    smoothed_knots = space.feasible(np.clip(space.full(result.x).ravel(), space.lower, space.upper))
    smoothed_worst = model.value_and_gradient(space.times, smoothed_knots)[0]
    assert value <= smoothed_worst + 1e-6


# -- designs -----------------------------------------------------------------------

SEARCH = SearchOptions(starts=6, followed=3, converge=2, hops=0, polish=1)


def test_one_sample_at_theta0_reproduces_the_nominal_design():
    c = case('distribution = "samples"\npoints = [[0.1, 0.6, 0.8]]')
    result = oed.optimize(c, search=SEARCH)
    r = result.robust
    nominal_psi = oed.optimize(oed.design_problem(c).nominal(), oed.build_planner(c), search=SEARCH).value_hifi
    assert r["nominal_value"] == pytest.approx(nominal_psi, abs=1e-6)
    # the robust search's own candidates (the nominal design is kept only where it scores below every one of
    # them, and here they tie to ~1e-9, so which is kept is rounding): at one sample the robust cheap model is
    # the nominal one, so the best candidate is the nominal optimum
    assert min(start.criterion_hifi for start in result.starts) == pytest.approx(nominal_psi, abs=1e-6)
    assert r["value"] == pytest.approx(nominal_psi, abs=1e-6)
    assert result.value_hifi == pytest.approx(nominal_psi, abs=1e-6)  # the plan's own Psi at theta^0


def test_robust_design_beats_the_nominal_design_in_sample(tmp_path):
    """Worst relative loss over 4 samples of the box: the robust design's value below the nominal design's on
    the same samples, every loss >= 0 up to the reference's search error, and worst >= expected."""
    c = case(f"{BOX}\nsamples = 4\naggregate = \"worst\"\nrelative = true")
    result = oed.optimize(c, search=SEARCH)
    r = result.robust
    # the robust search won: worst loss 0.1605 against the nominal design's 0.1752 (measured gain 0.0147)
    assert not r["kept_nominal"] and r["value"] <= r["nominal_value"] - 0.01
    assert r["value"] == pytest.approx(max(r["per_sample"]), abs=1e-12)
    assert min(r["per_sample"]) > -1e-2 and min(r["nominal_per_sample"]) > -1e-2
    assert len(r["reference"]) == 4
    # the same design scored by the other aggregates on the same samples
    p = oed.design_problem(c)
    traj = result.plan.trajectories
    values = {}
    for kind in ("expected", "cvar", "worst"):
        spec = p.robust.__class__(p.robust.distribution, 4, 0, Aggregate(kind, 0.5), True, 0, None, p.robust.drawn)
        scored = dataclasses.replace(p, robust=spec)  # a problem does not change: a copy with the other aggregate
        scored.robust_reference = np.array(r["reference"])
        values[kind] = robust.score(scored, traj).value
    assert values["worst"] >= values["cvar"] >= values["expected"]
    assert values["worst"] == pytest.approx(r["value"], abs=1e-9)
    # design.json carries the comparison; a saved design is scored on fresh samples by the API
    result.save(tmp_path)
    saved = oed.load_result(tmp_path).robust
    assert {"aggregate", "value", "samples", "per_sample", "nominal_value", "nominal_per_sample"} <= set(saved)
    assert saved["value"] == pytest.approx(r["value"], abs=1e-12)
    fresh = oed.robust_score(c, oed.load_result(tmp_path), seed=5, samples=6)
    nominal = p.nominal()  # the whole fleet's FIM at each fresh theta, as any design is re-checked
    direct = np.array([nominal.recheck(traj, theta).criteria["D"] for theta in np.array(fresh["thetas"])])
    np.testing.assert_allclose(fresh["psi"], direct, rtol=1e-10)
    assert not np.allclose(np.array(fresh["thetas"])[:4], p.robust.draw().thetas)  # another seed
    assert fresh["worst"] == pytest.approx(direct.max()) and fresh["mean"] == pytest.approx(direct.mean())


STATIC_PLANNER = '[design.planner]\nname = "static_convex"\ncandidates = 11\n'  # 0.5 on the grid, mirror-symmetric


def scan_minimum(f, centre, half_width: float, points: int) -> tuple[np.ndarray, float]:
    """The smallest value of f on a points x points grid of the square around `centre`, and where it is."""
    axes = [np.linspace(c - half_width, c + half_width, points) for c in centre]
    values = np.array([[f(np.array([a, b])) for b in axes[1]] for a in axes[0]])
    i, j = np.unravel_index(np.argmin(values), values.shape)
    return np.array([axes[0][i], axes[1][j]]), float(values[i, j])


def test_symmetry_puts_the_worst_case_static_sensor_on_the_axis():
    """Two samples mirrored by x2 -> 1 - x2: the worst case over them of a static sensor's Psi_D is symmetric in
    x2. The robust driver (static_convex) plans the one sensor on the axis x2 = 0.5, at the best value of a fine
    scan of our own (eq. 8 at each sample, the worst of the two), while the design optimal at theta alone is off it."""
    theta = np.array([0.1, 0.6, 0.8])
    mirrored = np.array([theta[0] + theta[2], theta[1], -theta[2]])
    table = f'distribution = "samples"\npoints = [{theta.tolist()}, {mirrored.tolist()}]\naggregate = "worst"'
    c = oed.parse_case(CASE.format(sensors=ONE, starts="free", robust=table) + STATIC_PLANNER)
    p = oed.design_problem(c)
    solutions = [sub.solve(None) for sub in p.sample_problems()]

    def psi(x):  # (sample,): -log det of eq. 8 for one static sensor (sigma 1) at x
        return np.array([-np.linalg.slogdet(fisher_information(s, [Sensor(Path.static(x), 1.0)]))[1]
                         for s in solutions])

    line = np.linspace(0.3, 0.7, 9)  # x2 = 0.5 at the centre
    along = np.array([psi([0.5, x2]) for x2 in line])
    np.testing.assert_allclose(along[:, 0], along[::-1, 1], rtol=1e-9)  # Psi(x2; theta) = Psi(1 - x2; T theta)

    def worst(x):
        return psi(x).max()

    # the scan: spacing 0.05 over the square, then 0.005 and 0.0005 around the best point found
    best, best_value = scan_minimum(worst, (0.5, 0.5), 0.45, 19)
    for half_width in (0.05, 0.005):
        best, best_value = scan_minimum(worst, best, half_width, 21)
    assert best[1] == pytest.approx(0.5, abs=1e-12)  # the scan's best on the axis (at x1 = 0.2175)

    result = oed.optimize(c, progress=False)
    r = result.robust
    planned = result.plan.positions[0, 0]  # static: one point
    assert planned[1] == pytest.approx(0.5, abs=1e-4)  # measured 3e-8 off the axis
    assert planned[0] == pytest.approx(best[0], abs=1e-3)  # measured 0.21766: 1.6e-4 from the scan's best
    # no point of the scan beats the plan, and the plan beats the scan's best by little (measured 2.7e-6)
    assert best_value - 1e-5 <= r["value"] <= best_value + 1e-9
    np.testing.assert_allclose(r["per_sample"], psi(planned), rtol=1e-9)
    # the robust path won, not the kept nominal design: worst case 17.923 against 18.456 (gain 0.53)
    assert not r["kept_nominal"] and r["value"] <= r["nominal_value"] - 0.4
    nominal_x2 = np.array(r["nominal_trajectories"]["positions"])[0, 0, 1]
    assert abs(nominal_x2 - 0.5) > 0.05  # the design optimal at theta alone: x2 = 0.42


# -- refusals ----------------------------------------------------------------------

@pytest.mark.parametrize("table,field", [
    ('distribution = "uniform"\nlow = [0.15, 0.2, 0.4]\nhigh = [0.05, 1.0, 1.2]', "design.robust.low"),
    ('distribution = "normal"\nmean = [0.1, 0.6, 0.8]\ncov = [[1, 2, 0], [2, 1, 0], [0, 0, 1]]', "design.robust.cov"),
    (f"{BOX}\nsamples = 0", "design.robust.samples"),
    ('distribution = "samples"\npoints = []', "design.robust.points"),
    (f"{BOX}\nlose = 3", "design.robust.lose"),
    ('distribution = "uniform"\nlow = [-0.5, 0.2, 0.4]\nhigh = [-0.4, 0.3, 0.5]', "design.robust sample 0"),
    ('distribution = "gamma"', "design.robust.distribution"),
    (f"{BOX}\naggregate = \"median\"", "design.robust.aggregate"),
    (f"{BOX}\naggregate = \"worst\"\nsmoothing = 0.01", "design.robust.smoothing"),
])
def test_bad_distributions_refused_in_one_line(table, field):
    with pytest.raises(InputError) as info:
        case(table)
    assert info.value.field.startswith(field)
    assert "\n" not in str(info.value)


def test_planners_that_cannot_plan_robust_designs_are_refused():
    """A keep-out disc needs the planner's polish; pyomo_dae holds one theta and is refused, naming it."""
    text = CASE.format(sensors=THREE, starts="fixed", robust=BOX) + (
        '[[design.keep_out]]\ncentre = [0.5, 0.5]\nradius = 0.1\n[design.planner]\nname = "pyomo_dae"\n')
    with pytest.raises(InputError) as info:
        oed.optimize(oed.parse_case(text), search=SEARCH)
    assert info.value.field == "design.planner" and "cannot plan robust designs" in str(info.value)


def test_fresh_samples_differ_from_the_planning_ones():
    p = problem(f"{BOX}\nsamples = 8")
    fresh = robust.fresh_samples(p, seed=1)
    assert fresh.thetas.shape == (8, 3) and not np.allclose(fresh.thetas, p.robust.draw().thetas)
    assert np.all(fresh.thetas >= [0.05, 0.2, 0.4]) and np.all(fresh.thetas <= [0.15, 1.0, 1.2])


@pytest.mark.parametrize("seed, count, field, words", [
    (1, 0, "evaluate.samples", "must be an integer in [1, "), (1, True, "evaluate.samples", "got True"),
    (-1, 4, "evaluate.robust_seed", "must be an integer >= 0, got -1"), (1.5, 4, "evaluate.robust_seed", "got 1.5")])
def test_fresh_samples_refuse_bad_counts_and_seeds_naming_the_field(seed, count, field, words):
    with pytest.raises(InputError) as caught:
        robust.fresh_samples(problem(f"{BOX}\nsamples = 8"), seed=seed, count=count)
    assert caught.value.field == field and words in caught.value.message


ACTUATOR_CASE = """
title = "robust actuator test"
[model]
name = "diffusion2d"
theta = [0.1, -0.05, 0.2]
forcing = "none"
actuator_amplitude = 1000.0
actuator_width = 50.0
[grid]
nx = 11
nt = 16
[horizon]
tf = 1.0
[[sensors]]
name = "s1"
static = [0.5, 0.5]
[[actuators]]
name = "a1"
static = [0.3, 0.3]
[design]
criterion = "D"
optimize = ["actuators"]
[design.actuators]
initial_positions = "free"
[design.actuators.vehicle]
name = "single_integrator"
max_speed = 0.7
[design.planner]
name = "reduced_space"
segments = 4
[design.robust]
{robust}
"""


@pytest.mark.parametrize("kind", ["expected", "cvar"])
def test_reduced_space_robust_gradient_against_finite_differences(kind):
    """The reduced_space polish of a robust actuator design: per-sample PDE solves and adjoints, the exact
    aggregate's gradient (a generic point: one active set) and the per-sample gradients (the epigraph form's rows)
    in the knots against central differences of the same objective."""
    from oed_adjoint.planner import Objective
    from oed_adjoint.robust import RobustObjective

    c = oed.parse_case(ACTUATOR_CASE.format(robust=f"{BOX}\nsamples = 3\naggregate = \"{kind}\"\nalpha = 0.5\n"))
    p = oed.design_problem(c)
    planner = oed.build_planner(c)
    planner.setup(p)
    starts = p.starts()
    feasible = planner.feasible_set(p.window, np.zeros(1, dtype=bool), starts)
    z = planner.initial_point(feasible, None, p.window, None)
    z = z + np.random.default_rng(2).uniform(0.0, 0.1, z.size)  # off the start's symmetric rest point
    objective = RobustObjective(p, feasible, p.window, None, Objective)
    grad = objective.gradient(z)
    h = 1e-6
    for i in (0, 3, 6, z.size - 1):
        e = np.zeros_like(z)
        e[i] = h
        fd = (objective.value(z + e) - objective.value(z - e)) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-4, abs=1e-6 * np.abs(grad).max())
        rows = (objective.per_sample(z + e)[0] - objective.per_sample(z - e)[0])[:, 0] / (2 * h)
        grads = objective.per_sample(z)[1][:, 0, i]
        np.testing.assert_allclose(grads, rows, rtol=1e-4, atol=1e-6 * np.abs(grads).max())
    assert objective.epigraph == (kind != "expected")


def test_reduced_space_with_ipopt_refuses_a_non_smooth_aggregate_naming_the_solver():
    """worst and cvar are planned in their epigraph form, which the SLSQP path takes; Ipopt plans expected only."""
    for kind, refused in (("worst", True), ("cvar", True), ("expected", False)):
        text = ACTUATOR_CASE.format(robust=f"{BOX}\nsamples = 2\naggregate = \"{kind}\"")
        c = oed.parse_case(text.replace('name = "reduced_space"', 'name = "reduced_space"\nsolver = "ipopt"'))
        planner = oed.build_planner(c)
        if not refused:
            planner.setup(oed.design_problem(c))
            continue
        with pytest.raises(InputError) as info:
            planner.setup(oed.design_problem(c))
        assert info.value.field == "design.planner.solver" and "epigraph" in str(info.value)
        assert "\n" not in str(info.value)


JOINT_CASE = ACTUATOR_CASE.replace('optimize = ["actuators"]', 'optimize = ["sensors", "actuators"]\n'
                                   'initial_positions = "fixed"\n[design.vehicle]\nname = "single_integrator"\n'
                                   'max_speed = 0.7')


def test_joint_robust_design_through_the_stack():
    """Sensors and an actuator designed together over two samples of the box (the modal cheap model per sample,
    then the reduced_space polish of the robust objective): the kept design is well below the nominal one on
    the same samples, and each per-sample value is the design's Psi_D re-checked at that sample's theta."""
    c = oed.parse_case(JOINT_CASE.format(robust=f"{BOX}\nsamples = 2\naggregate = \"worst\""))
    result = oed.optimize(c, search=SearchOptions(starts=4, followed=2, converge=2, hops=0, polish=1))
    r = result.robust
    # the robust search won: worst Psi_D -11.69 against the nominal design's -5.45 (measured gain 6.24)
    assert not r["kept_nominal"] and r["value"] <= r["nominal_value"] - 4.0
    assert r["value"] == pytest.approx(max(r["per_sample"]), abs=1e-12)
    assert result.plan.roles == ("sensor", "actuator")
    p = oed.design_problem(c)
    traj = result.plan.trajectories
    direct = [p.nominal().recheck(traj, theta).criteria["D"] for theta in p.robust.draw().thetas]
    np.testing.assert_allclose(r["per_sample"], direct, rtol=1e-9)
