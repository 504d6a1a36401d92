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
# # 2. Static against mobile sensors
#
# Section 6.1 of Tricaud and Chen: a wave of forcing 20 exp(-50 (x1 - t)^2)
# sweeps across the unit square, kappa(x) = theta1 + theta2 x1 + theta3 x2, and
# three sensors start at (0.1, 0.1), (0.1, 0.5), (0.1, 0.9). How much does it
# pay to let them move, with speed at most 0.7 (eq. 51)? We compare three
# designs by Psi_D = -log det M (lower is better; one unit is a factor e in
# det M):
#
# 1. the sensors left at their starts;
# 2. the best *static* sensors anywhere: a convex relaxation over a candidate
#    grid (Kiefer's approximate design), rounded to three points and refined
#    off the grid: our baseline, `cases/fig2a_static.toml`;
# 3. the D-optimal *mobile* trajectories of Fig. 2a, by Pyomo.dae collocation.
#
# The published cases run on a 60 x 60 grid with 120 time steps and 20
# collocation elements; here everything is coarser (a 30 x 30 grid, 60 steps,
# 8 elements, 1-2 starts, a 11 x 11 candidate grid) so that the notebook needs
# about 6 s of CPU time. The coarse grid moves Psi_D by a few hundredths.

# %%
import matplotlib.pyplot as plt
import numpy as np

import oed

COARSE = """
[model]
name = "diffusion2d"
theta = [0.1, 0.6, 0.8]      # theta^0, section 6.1
forcing = "wave"             # eq. 48
nx = 30                      # coarse, for speed (default 60)
nt = 60                      # (default 120)

[[sensors]]
static = [0.1, 0.1]          # Fig. 2a's starts
[[sensors]]
static = [0.1, 0.5]
[[sensors]]
static = [0.1, 0.9]
"""


def mobile(max_speed, starts=2):
    """Fig. 2a on the coarse grid: fixed starts, D-optimal trajectories at speed <= max_speed."""
    return oed.parse_case(COARSE + f"""
[design]
criterion = "D"
initial_positions = "fixed"

[design.vehicle]
name = "single_integrator"   # eq. 50
max_speed = {max_speed}      # eq. 51

[design.planner]
name = "pyomo_dae"
nfe = 8                      # coarse collocation (default 20)
ncp = 2
degree = 16
starts = {starts}

[design.search]
enabled = false              # the global phase ahead of the planner (on by default, docs/actuators.md) left
                             # out: this notebook shows the planner's own starts, and stays short
""", name=f"mobile_{max_speed}")


static_case = oed.parse_case(COARSE + """
[design]
criterion = "D"
initial_positions = "free"   # the static locations are the design variable

[design.planner]
name = "static_convex"
candidates = 11              # an 11 x 11 candidate grid (the published case: 21 x 21)
""", name="static")

at_starts = oed.evaluate(static_case).criteria["D"]
print(f"sensors at their starts: Psi_D = {at_starts:.3f}")

# %% [markdown]
# ## The convex static baseline
#
# For every candidate point x_k, M_k is the FIM of one static sensor there. The
# relaxation puts weights u_k >= 0, sum u_k = 1, on the candidates and
# minimizes -log det(3 sum_k u_k M_k), a convex problem (cvxpy). Every design
# of three static sensors on the grid is one such u, so the relaxed optimum is
# a *lower bound* on Psi_D of any three static sensors on the grid; the rounded
# design is within `rounding_loss` of it.

# %%
static = oed.optimize(static_case)
relaxation = static.plan.info["relaxation"]
print(f"relaxation {relaxation['psi_relaxed']:.3f}, rounded on the grid {relaxation['psi_apportioned']:.3f}, "
      f"refined off the grid {static.value_hifi:.3f}")
print("support of the relaxation:", [(s["point"], round(s["weight"], 2)) for s in relaxation["support"]])
assert relaxation["psi_relaxed"] <= relaxation["psi_apportioned"] + 1e-6  # the bound holds on the grid
assert static.value_hifi < at_starts  # anywhere beats the starts at the left edge

# %% [markdown]
# ## Mobile sensors: Fig. 2a
#
# The planner writes the Mayer-form NLP (eqs. 35-43), solves it with Ipopt from
# each start, and re-checks the best plan with the PDE itself.

# %%
fast = oed.optimize(mobile(0.7))
plan = fast.plan
print(plan.status, plan.iterations, "iterations;", fast.info["spread"])
print(f"mobile (|u| <= 0.7): Psi_D in the NLP {plan.criteria_model['D']:.3f}, at high fidelity {plan.value_hifi:.3f}")
assert plan.optimal
assert abs(plan.criteria_model["D"] - plan.value_hifi) < 0.02  # the surrogate is faithful
# the published case (60 x 60 grid, 20 elements): `oed run cases/fig2a.toml` prints Psi_D = 3.675 at high
# fidelity; the coarse grid and collocation stay within 0.15 of it
assert abs(plan.value_hifi - 3.675) < 0.15, plan.value_hifi
assert plan.value_hifi < static.value_hifi - 1  # moving beats the best static sensors by > e in det M

# %% [markdown]
# ## The speed bound's effect
#
# A slower fleet can do nothing a faster one cannot: its set of admissible
# trajectories is smaller, so its optimum can only be worse, and at speed 0 it
# is the sensors at their starts. We plan once more at |u| <= 0.3. (On this
# grid it prints about 5.95: from the fixed starts at the left edge, slow
# sensors do worse than static ones placed anywhere, 5.31. Mobility pays only
# with enough speed to follow the wave, or with free starts.)

# %%
slow = oed.optimize(mobile(0.3, starts=1))
print(f"mobile (|u| <= 0.3): Psi_D = {slow.value_hifi:.3f}")
assert slow.optimal
assert plan.value_hifi < slow.value_hifi < at_starts

speeds = [0.0, 0.3, 0.7]
values = [at_starts, slow.value_hifi, plan.value_hifi]
fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.8))
left.plot(speeds, values, "o-", label="mobile, fixed starts")
left.axhline(static.value_hifi, color="gray", ls="--", label="best static (convex baseline)")
left.set_xlabel("max speed")
left.set_ylabel("Psi_D = -log det M")
left.legend(fontsize=8)
for name, path in fast.positions_of("sensor").items():
    right.plot(path[:, 0], path[:, 1], "r-")
    right.plot(*path[0], "ro", mfc="none")
    right.plot(*path[-1], "rv")
for name, path in slow.positions_of("sensor").items():
    right.plot(path[:, 0], path[:, 1], "b-", alpha=0.6)
for p in static.positions_of("sensor").values():
    right.plot(*p[0], "kx", ms=9)
right.set_xlim(0, 1)
right.set_ylim(0, 1)
right.set_aspect("equal")
right.set_title("red |u| <= 0.7, blue |u| <= 0.3, x static", fontsize=9)
plt.show()

# %% [markdown]
# ## Exercises
#
# 1. Free the starts (`initial_positions = "free"`): that is Fig. 2b. Is
#    Psi_D lower? Do two sensors share a trajectory, as in the paper, and why
#    is that allowed when the noise is uncorrelated?
# 2. Replace D by A or E (`criterion = "A"`) for the mobile design. Do the
#    trajectories change much? Evaluate each design under all four criteria
#    (`plan.criteria_hifi`).
# 3. Refine the candidate grid of the convex baseline (`candidates = 21`).
#    How much does the relaxation's bound move, and the refined design?
# 4. Plot Psi_D against max_speed for 0.1, 0.2, ..., 1.0. Where does more
#    speed stop paying, and why (think of the wave's speed, 1)?
#    `cases/studies/fig2a_speed_sensors.toml` runs this sweep at full resolution.
