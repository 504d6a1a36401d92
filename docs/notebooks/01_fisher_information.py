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
# # 1. The Fisher information and what D, A, E and Turing measure
#
# A sensor z(t) = y(x(t), t; theta) + noise of standard deviation sigma carries
# information about theta through the sensitivities g = dy/dtheta it sees. The
# Fisher information matrix (FIM) of a fleet of sensors is eq. 8 of Tricaud and
# Chen, scaled by the noise:
#
#     M = sum_j (1 / sigma_j^2) int_0^T g(x_j(t), t) g(x_j(t), t)^T dt.
#
# Its inverse is the Cramer-Rao bound: no unbiased estimator of theta has a
# covariance smaller than M^-1. A design criterion turns M into one number to
# minimize; each one measures a different feature of the *confidence
# ellipsoid* {d : d^T M d <= c}.
#
# This notebook computes M for three static sensors on the diffusion process
# of section 6.1, checks it against finite differences of the state, computes
# the four criteria by hand and draws the ellipsoid. It runs in a few seconds:
# the grid (20 x 20 nodes, 40 time steps) is much coarser than the default
# (60 x 60, 120), which changes the numbers by a few percent but none of the
# lessons.

# %%
import matplotlib.pyplot as plt
import numpy as np
from scipy import stats

import oed

SIGMA = 1e-3  # noise of every sample (section 6.3, case 2): the ellipsoid is small enough to draw
POINTS = [(0.1, 0.1), (0.5, 0.5), (0.9, 0.5)]  # three static sensors


def static_sensors(sigma, points=POINTS):
    """The case: the diffusion process of section 6.1 on a coarse grid, sensors at rest at `points`."""
    sensors = "".join(f"[[sensors]]\nstatic = [{x1}, {x2}]\nsigma = {sigma}\n" for x1, x2 in points)
    return oed.parse_case(f"""
title = "Static sensors on the diffusion process of section 6.1"

[model]
name = "diffusion2d"
theta = [0.1, 0.6, 0.8]   # theta^0 of section 6.1: kappa(x) = theta1 + theta2 x1 + theta3 x2
nx = 20                   # coarse, for speed (default 60)
nt = 40                   # (default 120)

{sensors}""", name="fim")


case = static_sensors(SIGMA)
evaluation = oed.evaluate(case)
M = evaluation.fim
print(evaluation.discretization)
print("M =\n", M)
print("criteria:", evaluation.criteria)

# %% [markdown]
# ## The FIM from finite differences of the state
#
# `oed` computes g = dy/dtheta exactly for the discrete scheme (one extra
# linear solve per parameter with the same LU factor). An independent check:
# central differences of the *state* at theta +- h e_i, sampled at the sensors
# on the same time nodes, then eq. 8 by the same trapezoidal rule. The
# difference quotient errs by O(h^2); with h = 1e-4 the two FIMs should agree to
# about 1e-6 relative.

# %%
solution = case.solve()
times = np.asarray(solution.times)
points = [s.path.position(times) for s in case.sensors]
h = 1e-4
g_fd = np.zeros((len(case.sensors), times.size, 3))
for i in range(3):
    step = np.zeros(3)
    step[i] = h
    up, down = case.model.solve(case.theta + step, case.horizon), case.model.solve(case.theta - step, case.horizon)
    for j, x in enumerate(points):
        g_fd[j, :, i] = (up.evaluate(x, times).y - down.evaluate(x, times).y) / (2 * h)
M_fd = sum(np.trapezoid(np.einsum("ti,tj->tij", g, g), times, axis=0) for g in g_fd) / SIGMA**2
print("relative difference:", np.abs(M_fd - M).max() / np.abs(M).max())
np.testing.assert_allclose(M_fd, M, rtol=1e-5, atol=1e-8 * np.abs(M).max())

# %% [markdown]
# ## The four criteria, by hand
#
# With eigenvalues lambda_1 <= ... <= lambda_m of M, the ellipsoid
# {d : d^T M d <= 1} has semi-axes 1 / sqrt(lambda_i):
#
# | criterion | value | what it measures |
# |---|---|---|
# | D | -log det M | 2 log of the ellipsoid's volume (up to a constant): all parameters together |
# | A | trace M^-1 | the sum of the squared semi-axes: the mean variance of the estimates |
# | E | -lambda_min(M) | the longest axis, 1 / sqrt(lambda_min): the worst direction |
# | Turing | norm(M) norm(M^-1) / m (Frobenius) | the ellipsoid's elongation, whatever its size |
#
# All are minimized. We compute them with plain numpy and compare with the
# criterion plugins `oed.evaluate` used.

# %%
lam = np.linalg.eigvalsh(M)
by_hand = {
    "D": -np.sum(np.log(lam)),
    "A": np.sum(1 / lam),
    "E": -lam[0],
    "turing": np.linalg.norm(M) * np.linalg.norm(np.linalg.inv(M)) / 3,
}
for name, value in by_hand.items():
    print(f"{name:7s} by hand {value: .6e}   oed {evaluation.criteria[name]: .6e}")
    assert np.isclose(value, evaluation.criteria[name], rtol=1e-9), name
print("semi-axes of d^T M d <= 1:", 1 / np.sqrt(lam))

# %% [markdown]
# ## How the criteria scale with the noise
#
# Halving sigma multiplies M by 4: Psi_D drops by m log 4 = 3 log 4, A and E
# scale by 1/4 and 4, and Turing's measure, which only sees the shape, stays.
# We check it by evaluating the same sensors with sigma / 2.

# %%
sharper = static_sensors(SIGMA / 2)
c2 = oed.evaluate(sharper).criteria
c1 = evaluation.criteria
print({k: (round(c1[k], 6), round(c2[k], 6)) for k in c1})
assert np.isclose(c1["D"] - c2["D"], 3 * np.log(4), atol=1e-9)
assert np.isclose(c2["A"], c1["A"] / 4, rtol=1e-9)
assert np.isclose(c2["E"], 4 * c1["E"], rtol=1e-9)
assert np.isclose(c2["turing"], c1["turing"], rtol=1e-9)

# %% [markdown]
# ## The 95% confidence ellipse of (theta2, theta3)
#
# For a Gaussian estimate theta_hat ~ N(theta, C) with C = M^-1, the 95% region
# of a pair of parameters is {d : d^T C_pair^-1 d <= chi2_2(0.95)}, with C_pair
# the 2 x 2 block of C (not of M: the other parameter is unknown too). We draw
# it and check by sampling that it holds 95% of the draws (within four binomial
# standard deviations of 20 000 draws).

# %%
C = np.linalg.inv(M)
pair = [1, 2]
C_pair = C[np.ix_(pair, pair)]
level = stats.chi2.ppf(0.95, df=2)
values, vectors = np.linalg.eigh(C_pair)
angle = np.linspace(0, 2 * np.pi, 200)
ellipse = case.theta[pair][:, None] + vectors @ (np.sqrt(level * values)[:, None] * np.array([np.cos(angle), np.sin(angle)]))

rng = np.random.default_rng(0)
draws = rng.multivariate_normal(case.theta, C, size=20_000)
d = draws[:, pair] - case.theta[pair]
inside = np.mean(np.einsum("ni,ij,nj->n", d, np.linalg.inv(C_pair), d) <= level)
print(f"draws inside the 95% ellipse: {inside:.4f}")
assert abs(inside - 0.95) < 4 * np.sqrt(0.95 * 0.05 / 20_000)

fig, ax = plt.subplots(figsize=(4.5, 4))
ax.plot(draws[:2000, 1], draws[:2000, 2], ".", ms=1, alpha=0.4, label="draws of N(theta, M^-1)")
ax.plot(*ellipse, "r", label="95% ellipse")
ax.set_xlabel("theta2")
ax.set_ylabel("theta3")
ax.legend(loc="upper right", fontsize=8)
ax.set_title("Three static sensors, sigma = 1e-3")
plt.show()

# %% [markdown]
# ## Exercises
#
# 1. Move the third sensor from (0.9, 0.5) to (0.5, 0.9). Which criterion
#    changes most, relative to its value? Look at the eigenvectors of M: which
#    combination of parameters is worst determined, and why does the sensor's
#    position matter for it?
# 2. Keep only the first sensor. `oed.evaluate` still returns a FIM: what is
#    its rank, and what do the criteria report (`evaluation.to_dict()` says)?
#    Can one static sensor identify three parameters of kappa(x)?
# 3. Show that Psi_D is invariant to a reparametrization theta' = S theta only
#    up to a constant (M' = S^-T M S^-1), while E and A are not. Check it with
#    S = diag(1, 10, 10).
# 4. Refine the grid (`nx = 40`, `nt = 80`) and compare M: by how much does
#    the coarse grid err? (`docs/convergence.md` does this carefully.)
