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
# # 4. The online loop, the Cramer-Rao bound and a small Monte Carlo
#
# An optimal design depends on the very theta it is meant to estimate. Section
# 5 of Tricaud and Chen interlaces: plan for the current estimate, measure along
# the plan, re-estimate theta by least squares from all data so far, re-plan
# the rest of the horizon, and so on (their Fig. 1; Figs. 9-11 show runs).
# `oed.online` runs that loop on a case file (`oed online` on the command
# line; `docs/online.md` says everything).
#
# Then we test the promise behind every FIM in this project: with Gaussian
# noise, the least-squares estimate's covariance is close to the Cramer-Rao
# bound M^-1. A small Monte Carlo over noise seeds checks it within its
# sampling error.
#
# Coarse settings, so that it needs about 5 s of CPU time: the model and the "true"
# system on an 11 x 11 grid with 20 time steps (Fig. 10's case uses 61 x 61 and
# 200, and a finer truth), a re-plan every 0.25 (Fig. 10: 0.1), samples every
# 0.05 (0.01), 6 collocation elements, 12 starts of the first plan's global
# phase (200). The truth is solved on the model's own
# grid, so the model is exact here: what remains is the noise alone.

# %%
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from scipy import stats

import oed
import oed.api

THETA_TRUE = np.array([0.15, 0.5, 0.7])  # the truth (Fig. 10's case, our choice)
SIGMA = 1e-3                             # section 6.3, case 2 (Fig. 10)

CASE = f"""
title = "Fig. 10 on a coarse grid"

[model]
name = "diffusion2d"
theta = [0.1, 0.6, 0.8]       # theta^0: the first estimate (section 6.1)
forcing = "wave"

[grid]
nx = 11                       # coarse, for speed (Fig. 10: 61)
nt = 20                       # (Fig. 10: 200)

[[sensors]]
static = [0.1, 0.1]           # the fixed starts of section 6.3
sigma = {SIGMA}
[[sensors]]
static = [0.1, 0.5]
sigma = {SIGMA}
[[sensors]]
static = [0.1, 0.9]
sigma = {SIGMA}

[design]
criterion = "D"
{{design}}

[online]
theta_true = {THETA_TRUE.tolist()}
replan_every = 0.25           # (Fig. 10: 0.1)
sample_every = 0.05           # each sensor samples every 0.05: 20 samples each (Fig. 10: 0.01)
latency = 0
seed = 0
strategy = "{{strategy}}"

[online.simulator]
grid = {{{{nx = 11, nt = 20}}}}   # the truth on the model's grid: no model error
"""

MOBILE = """
[design.vehicle]
name = "single_integrator"    # eq. 50
max_speed = 0.7               # eq. 51

[design.search]                # the first plan's global phase, as `oed run` (docs/online.md)
starts = 12                    # a small one, for speed (the default: 200)
segments = 10

[design.planner]
name = "pyomo_dae"
nfe = 6                       # coarse collocation (Fig. 10: 10)
ncp = 2
"""

folder = Path(tempfile.mkdtemp())


def case_file(name, design, strategy):
    path = folder / f"{name}.toml"
    path.write_text(CASE.format(design=design, strategy=strategy))
    return path


# %% [markdown]
# ## The interlaced loop (Fig. 10)
#
# Each segment: the simulator samples the true system along the sensors'
# actual paths (seeded Gaussian noise of sigma), the estimator refits theta to
# all samples so far, the planner re-plans [t, 1] for the new estimate from
# where the sensors are, with the samples so far as prior information.

# %%
run = oed.online(case_file("interlaced", MOBILE, "interlaced"), folder / "interlaced", plot=False)
summary = run.summary
print(summary["status"], "after", len(summary["segments"]), "segments; theta_hat =", np.round(summary["theta_hat"], 5))
for segment in summary["segments"]:
    print(f"t = {segment['t']:.2f}: theta_hat = {np.round(segment['theta_hat'], 4)}, "
          f"{segment['samples_total']} samples, plan: {segment['plan'] and segment['plan'].get('status')}")

theta_hat = np.array(summary["theta_hat"])
errors = np.array(summary["standard_errors"])
crb = np.sqrt(np.diag(np.linalg.inv(np.array(summary["fim_true"]))))
print("standard errors (at theta_hat):", errors, " Cramer-Rao (at the truth):", crb)
assert summary["status"] == "done" and summary["converged"]
assert np.all(np.abs(theta_hat - THETA_TRUE) < 4 * errors)  # fails with probability < 2e-4 per component
np.testing.assert_allclose(errors, crb, rtol=0.05)  # the FIM at theta_hat is close to the FIM at the truth

times = np.array([0.0] + [s["t"] for s in summary["segments"]])
estimates = np.array([summary["theta0"]] + [s["theta_hat"] for s in summary["segments"]])
spreads = np.array([[np.nan] * 3] + [np.sqrt(np.diag(s["covariance"])) for s in summary["segments"]])
fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.6))
for i in range(3):
    line, = left.plot(times, estimates[:, i], "o-", label=f"theta{i + 1}")
    left.fill_between(times, estimates[:, i] - 2 * spreads[:, i], estimates[:, i] + 2 * spreads[:, i],
                      color=line.get_color(), alpha=0.2)
    left.axhline(THETA_TRUE[i], color=line.get_color(), ls=":")
left.set_xlabel("t")
left.set_title("estimates +- 2 standard errors; truth dotted", fontsize=9)
left.legend(fontsize=8)
paths = run.arrays["path_positions"]  # (sensor, time, 2): the paths the sensors actually drove
for j in range(paths.shape[0]):
    right.plot(paths[j, :, 0], paths[j, :, 1], "r-")
    right.plot(*paths[j, 0], "ro", mfc="none")
right.set_xlim(0, 1)
right.set_ylim(0, 1)
right.set_aspect("equal")
right.set_title("executed sensor paths", fontsize=9)
plt.show()

# %% [markdown]
# ## The Cramer-Rao bound against a Monte Carlo
#
# Now many experiments with different noise, each a fixed design (the open-loop
# strategy: plan once, measure, estimate once at the end). To keep it fast the
# design is three *static* sensors chosen by the convex baseline on a 5 x 5
# candidate grid (`docs/notebooks/02`): planning it takes a tenth of a second,
# and the Monte Carlo is about the estimator, not the design.
#
# If the estimator is efficient, each error e = theta_hat - theta_true is
# close to N(0, M^-1), M the FIM at the truth. Then e^T M e follows chi2 with
# m = 3 degrees of freedom, and the sum over N independent runs chi2 with 3N.
# We check that sum against its 99.9% interval, and each parameter's sample
# standard deviation against the bound.

# %%
STATIC = """
initial_positions = "free"

[design.planner]
name = "static_convex"
candidates = 5                # a 5 x 5 candidate grid
refine = false
"""
static_case = case_file("open_loop", STATIC, "open_loop")
N = 30
runs = [oed.online(static_case, folder / f"mc{seed}", seed=seed, plot=False).summary for seed in range(N)]
assert all(r["status"] == "done" and r["converged"] for r in runs)
M = np.array(runs[0]["fim_true"])  # the same design in every run, so the same FIM
assert all(np.allclose(r["fim_true"], M) for r in runs)
e = np.array([r["theta_hat"] for r in runs]) - THETA_TRUE
statistic = float(np.einsum("ni,ij,nj->", e, M, e))
low, high = stats.chi2.ppf([0.0005, 0.9995], df=3 * N)
print(f"sum of e^T M e over {N} runs: {statistic:.1f}; 99.9% interval of chi2({3 * N}): [{low:.1f}, {high:.1f}]")
assert low < statistic < high

bound = np.sqrt(np.diag(np.linalg.inv(M)))
spread = e.std(axis=0, ddof=0)  # about the truth, which we know
print("sample standard deviation:", spread)
print("Cramer-Rao bound:        ", bound)
print("ratio:", np.round(spread / bound, 3), "(sampling error of a ratio from 30 runs: about 0.13)")
ratio_low, ratio_high = np.sqrt(stats.chi2.ppf([0.0005, 0.9995], df=N) / N)
assert np.all((ratio_low < spread / bound) & (spread / bound < ratio_high))

fig, ax = plt.subplots(figsize=(4.5, 4))
ax.plot(e[:, 1], e[:, 2], "k.", label=f"{N} estimates")
C = np.linalg.inv(M)[np.ix_([1, 2], [1, 2])]
values, vectors = np.linalg.eigh(C)
angle = np.linspace(0, 2 * np.pi, 200)
ax.plot(*(vectors @ (np.sqrt(stats.chi2.ppf(0.95, 2) * values)[:, None] * [np.cos(angle), np.sin(angle)])), "r",
        label="95% region of the bound")
ax.set_xlabel("error in theta2")
ax.set_ylabel("error in theta3")
ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# ## Exercises
#
# 1. Run the interlaced loop with `strategy = "open_loop"` and `"oracle"` (the
#    plan for the truth, unknowable in practice) on the same seed. Compare
#    `log10_det_fim_true`: how much does interlacing recover of what the oracle
#    knows? Move theta^0 far from the truth and try again.
# 2. Make the truth finer than the model (`[online.simulator] grid = {nx = 21,
#    nt = 40}`). Re-run the Monte Carlo: the errors now have a bias from the
#    model. Is it visible at sigma = 1e-3? At 1e-4? (`docs/online.md`, model
#    bias.)
# 3. The chi2 test above would fail by chance once in a thousand seeds. Which
#    statistic would detect an estimator that is 20% worse than the bound, and
#    how many runs would it need?
# 4. `cases/studies/online_mc.toml` runs 180 such experiments at full
#    resolution on Dask (`oed study`). Read its table in `docs/online.md`.
