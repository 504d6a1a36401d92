# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 5. Writing a plugin: a criterion and a PDE model
#
# Everything `oed` uses — models, criteria, vehicles, planners, solvers — comes
# from plugins registered through pluggy hooks; its own diffusion model and
# criteria are registered exactly as yours would be (`docs/plugins.md`). Here
# we write two plugins in the notebook, register them at run time with
# `oed.discover(extra=...)`, and use them in a case:
#
# 1. a criterion: D_s-optimality, the variance of a *subset* of the parameters
#    (the others are nuisance parameters);
# 2. a model whose field is known in closed form, so that its FIM can be
#    checked by hand: a source at the centre that grows linearly in time,
#    y(x, t) = a t exp(-|x - c|^2 / w), c = (0.5, 0.5), theta = (a, w).
#
# Then the reduced-space planner, which needs nothing of a criterion but its
# value and gradient, designs sensor trajectories for the new criterion on the
# new model. The notebook runs in a few seconds.

# %%
from dataclasses import dataclass

import matplotlib.pyplot as plt
import numpy as np

import oed

# %% [markdown]
# ## A criterion: D_s for the first parameter
#
# Psi_s(M) = log det (M^-1)_ss, the log of the generalized variance of the
# parameters of interest s (here s = {a}); for one parameter it is
# log Var(a_hat) at the Cramer-Rao bound, whatever the nuisance parameters are.
# A criterion is minimized and gives its gradient dPsi/dM: with C = M^-1,
# dC = -C dM C, so dPsi = -trace(C_{:,s} (C_ss)^-1 C_{s,:} dM).

# %%
class DsOptimal(oed.Criterion):
    """log det (M^-1)_ss: the generalized variance of the parameters s (default: the first)."""

    name = "Ds"
    description = "log det (M^-1)_ss, the variance of the parameters of interest"

    def __init__(self, subset=(0,)):
        self.subset = list(subset)

    def value(self, fim):
        try:
            cov = np.linalg.inv(fim)
        except np.linalg.LinAlgError:
            return np.inf
        sign, logdet = np.linalg.slogdet(cov[np.ix_(self.subset, self.subset)])
        return logdet if sign > 0 else np.inf

    def gradient(self, fim):
        cov = np.linalg.inv(fim)
        block = cov[:, self.subset]
        return -block @ np.linalg.solve(cov[np.ix_(self.subset, self.subset)], block.T)


# %% [markdown]
# Check the gradient against central differences of the value on a random
# positive definite M (symmetric perturbations, since M is symmetric), and the
# value against its meaning: for s = {a}, (M^-1)_aa is 1 / (the Schur
# complement M_aa - M_aw^2 / M_ww).

# %%
rng = np.random.default_rng(1)
A = rng.standard_normal((3, 3))
M_test = A @ A.T + 3 * np.eye(3)
criterion = DsOptimal(subset=(0, 2))
h = 1e-6
fd = np.zeros((3, 3))
for i in range(3):
    for j in range(3):
        E = np.zeros((3, 3))
        E[i, j] = E[j, i] = h
        fd[i, j] = (criterion.value(M_test + E) - criterion.value(M_test - E)) / (2 * h) / (1 if i == j else 2)
print("gradient error:", np.abs(fd - criterion.gradient(M_test)).max())
np.testing.assert_allclose(criterion.gradient(M_test), fd, atol=1e-7)
M2 = M_test[:2, :2]
assert np.isclose(DsOptimal().value(M2), -np.log(M2[0, 0] - M2[0, 1] ** 2 / M2[1, 1]), rtol=1e-12)


# %% [markdown]
# ## A PDE model with a closed-form solution
#
# A model has `parameters` (name, nominal value, admissible interval), a
# `domain`, and `solve(theta, horizon, actuators)` returning a `Solution`
# that evaluates y and g = dy/dtheta at any points and times, with spatial
# gradients on request (the planners move sensors along dg/dx), and says what
# it approximates (`Discretization`). With e = exp(-r^2 / w), r = |x - c|:
#
#     g = t e (1, a r^2 / w^2),      dy/dx = -2 a t e (x - c) / w.
#
# The FIM of eq. 8 is integrated by the trapezoidal rule on the solution's
# time nodes; our model keeps `steps` of them.

# %%
CENTRE = np.array([0.5, 0.5])


class SourceSolution(oed.Solution):
    def __init__(self, theta, horizon, steps):
        self.theta = np.asarray(theta, dtype=float)
        self.times = np.linspace(0.0, horizon, steps + 1)
        self.parameter_names = ("amplitude", "width")
        self.discretization = oed.Discretization("closed form", {"steps": steps}, 99, 99,
                                                 "exact field; FIM by the trapezoidal rule in time")

    def evaluate(self, x, t, gradient=False):
        x = np.atleast_2d(x)
        t = np.broadcast_to(np.asarray(t, dtype=float), (x.shape[0],))
        a, w = self.theta
        d = x - CENTRE
        r2 = np.sum(d**2, axis=1)
        e = np.exp(-r2 / w)
        out = oed.FieldValues(y=a * t * e, g=np.column_stack([t * e, a * t * e * r2 / w**2]))
        if gradient:
            de = -2 * e[:, None] * d / w  # d e / dx
            dr2 = 2 * d
            out.dy = a * t[:, None] * de
            out.dg = np.stack([t[:, None] * de,
                               a * t[:, None] * (de * r2[:, None] + e[:, None] * dr2) / w**2], axis=1)
        return out


@dataclass(frozen=True)
class GrowingSourceOptions:
    """The options of [model] besides its name: names, types and defaults, checked before the model is built."""

    steps: int = 200


class GrowingSource(oed.PDEModel):
    """y = a t exp(-|x - c|^2 / w), c = (0.5, 0.5): a source growing in time, known in closed form."""

    name = "growing_source"
    domain = oed.Box((0.0, 0.0), (1.0, 1.0))
    Options = GrowingSourceOptions  # the options a case file may set (the registry reads them from here)

    def __init__(self, **options):  # the names and defaults are GrowingSourceOptions', declared once
        steps = GrowingSourceOptions(**options).steps
        if not 1 <= steps <= 100_000:
            raise oed.InputError("model.steps", f"must be an integer in [1, 100000], got {steps}")
        self.steps = steps
        self.parameters = (oed.Parameter("amplitude", 1.0, 1e-6, 1e6), oed.Parameter("width", 0.1, 1e-3, 10.0))

    def solve(self, theta=None, horizon=1.0, actuators=()):
        theta = self.nominal_theta if theta is None else self.check_theta(theta, "model.theta")
        return SourceSolution(theta, horizon, self.steps)


# %% [markdown]
# The spatial gradients are what the planners use to move sensors; check them
# against central differences of the field.

# %%
probe = SourceSolution([2.0, 0.1], 1.0, 10)
x, t = np.array([[0.3, 0.65], [0.7, 0.2]]), np.array([0.4, 0.9])
exact = probe.evaluate(x, t, gradient=True)
for k in range(2):
    step = np.zeros(2)
    step[k] = 1e-6
    up, down = probe.evaluate(x + step, t), probe.evaluate(x - step, t)
    np.testing.assert_allclose(exact.dy[:, k], (up.y - down.y) / 2e-6, rtol=1e-6)
    np.testing.assert_allclose(exact.dg[:, :, k], (up.g - down.g) / 2e-6, rtol=1e-6)

# %% [markdown]
# ## Registering both and using them in a case
#
# The hooks return name -> factory. In a package you would list the module
# under the entry-point group `oed` in `pyproject.toml`; while writing it, an
# object with the hook implementations is registered in the process.

# %%
class MyPlugin:
    @oed.hookimpl
    def oed_criteria(self):
        return {"Ds": DsOptimal}

    @oed.hookimpl
    def oed_models(self):
        return {"growing_source": GrowingSource}


registry = oed.discover(extra={"notebook": MyPlugin()})
print("criteria:", registry.names("criteria"))
print("models:  ", registry.names("models"))

STEPS = 200
case = oed.parse_case(f"""
title = "Two sensors on a growing source, D_s-optimal for its amplitude"

[model]
name = "growing_source"
theta = [2.0, 0.1]           # a, w
steps = {STEPS}

[[sensors]]
static = [0.2, 0.2]
sigma = 0.1
[[sensors]]
static = [0.9, 0.6]
sigma = 0.1

[design]
criterion = "Ds"
initial_positions = "fixed"

[design.vehicle]
name = "single_integrator"
max_speed = 0.5

[design.planner]
name = "reduced_space"       # value and gradient of the criterion, exact gradient of the field
segments = 8
starts = 1
""", name="plugin", registry=registry)

# %% [markdown]
# ## The FIM against the closed form
#
# For static sensors g(x, t) = t g0(x), so M = (1/sigma^2) sum_j g0 g0^T
# int t^2 dt, and int_0^1 t^2 dt = 1/3. The trapezoidal rule with n uniform
# steps gives 1/3 + 1/(6 n^2) for it exactly, so the FIM must be the closed
# form times (1 + 1/(2 n^2)), to roundoff.

# %%
evaluation = oed.evaluate(case)
print("criteria at the starts:", evaluation.criteria)
a, w = 2.0, 0.1
closed = np.zeros((2, 2))
for x in ((0.2, 0.2), (0.9, 0.6)):
    r2 = np.sum((np.array(x) - CENTRE) ** 2)
    g0 = np.exp(-r2 / w) * np.array([1.0, a * r2 / w**2])
    closed += np.outer(g0, g0) / 0.1**2 / 3
np.testing.assert_allclose(evaluation.fim, closed * (1 + 1 / (2 * STEPS**2)), rtol=1e-12)
assert np.isclose(evaluation.criteria["Ds"], np.log(np.linalg.inv(closed)[0, 0] / (1 + 1 / (2 * STEPS**2))))

# %% [markdown]
# ## Designing trajectories for the new criterion
#
# `oed.optimize` builds the case's planner from the same registry. To know
# a(t) well, a sensor should sit where the field is strongest, at the centre,
# where y does not depend on w at all; the other must see w to separate it
# from a. Watch what the planner does. No design can do better than
# log(3 sigma^2 / 2) = -4.20: (M^-1)_aa >= 1 / M_aa, and M_aa is largest with
# both sensors at the centre all the time.

# %%
result = oed.optimize(case)
plan = result.plan
print(plan.status, plan.iterations, "iterations; projected-gradient norm",
      plan.info.get("projected_gradient_norm"))
print(f"Psi_Ds: at the starts {evaluation.criteria['Ds']:.4f}, designed {plan.criteria_hifi['Ds']:.4f}, "
      f"no design below log(3 sigma^2 / 2) = {np.log(0.1**2 * 3 / 2):.4f}")
assert plan.optimal, plan.status
assert plan.criteria_hifi["Ds"] < evaluation.criteria["Ds"] - 1
assert np.isclose(plan.criteria_hifi["Ds"], np.log(np.linalg.inv(plan.fim_hifi)[0, 0]), rtol=1e-10)
# a bound no design can beat: (M^-1)_aa >= 1 / M_aa, and M_aa <= 2 sensors x (1/sigma^2) x int t^2 dt,
# reached only by both sensors at the centre (e = 1) all the time, which the fixed starts forbid
assert plan.criteria_hifi["Ds"] > np.log(0.1**2 * 3 / 2)

fig, ax = plt.subplots(figsize=(4, 4))
grid = np.linspace(0, 1, 60)
X1, X2 = np.meshgrid(grid, grid)
field = SourceSolution([a, w], 1.0, 1).evaluate(np.column_stack([X1.ravel(), X2.ravel()]), 1.0).y
ax.contourf(X1, X2, field.reshape(X1.shape), levels=20, cmap="viridis")
for path in result.positions_of("sensor").values():
    ax.plot(path[:, 0], path[:, 1], "r-")
    ax.plot(*path[0], "ro", mfc="none")
    ax.plot(*path[-1], "rv")
ax.set_aspect("equal")
ax.set_title("D_s-optimal paths over y(x, 1)", fontsize=9)
plt.show()

# %% [markdown]
# ## Exercises
#
# 1. Ask for the width instead (`DsOptimal(subset=(1,))`; register a second
#    name, `"Ds_w": lambda: DsOptimal((1,))`). Where do the sensors go now?
# 2. Design the same case for D (`dataclasses.replace(case.design, criterion="D")`) and
#    evaluate both designs under both criteria. Which loses more under the
#    other's criterion?
# 3. Give `DsOptimal` an `nlp_objective` (see `plugins/oed_criteria`) so that
#    the Pyomo.dae planner can use it too. Hint: log det (M^-1)_ss =
#    log det M_nn - log det M, with n the nuisance parameters.
# 4. Package the two plugins (`tests/plugin_fixture` is a template): one module,
#    an entry point `[project.entry-points.oed]`, `pip install -e`; then
#    `oed plugins` lists them and a case file can use them from the command line.
