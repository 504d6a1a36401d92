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
# # 3. Mobile actuators and Table 1
#
# Section 6.2 of Tricaud and Chen: no forcing but mobile actuators, each a
# Gaussian source 1000 exp(-50 |x - x_a(t)|^2) (eq. 54) moving at speed at most
# 0.7, and the sensors given. Where should the actuators drive so that the
# sensors learn theta best? Table 1 reports Psi_D for five sensor setups with
# 1, 2 and 3 actuators.
#
# This notebook takes setup 3 (three static sensors at (0.1, 0.7), (0.5, 0.2),
# (0.6, 0.4)) and shows
#
# 1. why more actuators can only help, and by at least how much: stacking;
# 2. the landscape of local optima a multi-start finds for one actuator;
# 3. the best two actuators against that bound.
#
# Coarse settings, so that it needs about 15 s of CPU time: a 20 x 20 grid with 40
# steps (default 60 x 60, 120), a modal reduced model of 12 modes (default 40)
# on 6 collocation elements, 3 starts, and no full-fidelity polish. The
# published cells (`cases/table1/`, `docs/actuators.md`) use the default grid,
# 40 modes and a full-fidelity polish; `oed run cases/table1/case3_1act.toml`
# prints Psi_D = -25.255 for one actuator, about 0.65 above this notebook's coarse
# optimum: compare differences between designs here, not absolute values.

# %%
import matplotlib.pyplot as plt
import numpy as np

import oed

SETUP_3 = """
[model]
name = "diffusion2d"
theta = [0.1, -0.05, 0.2]    # theta^0, section 6.2
forcing = "none"             # eq. 52: the actuators are the only input
actuator_amplitude = 1000.0  # eq. 54
actuator_width = 50.0        # eq. 54
nx = 20                      # coarse, for speed (default 60)
nt = 40                      # (default 120)

[[sensors]]
static = [0.1, 0.7]          # Table 1, setup 3
[[sensors]]
static = [0.5, 0.2]
[[sensors]]
static = [0.6, 0.4]
"""


def actuators_on(path, k):
    """The case with k actuators all on the same given path (a TOML path: static or waypoints)."""
    return oed.parse_case(SETUP_3 + "".join(f"[[actuators]]\n{path}\n" for _ in range(k)), name=f"stacked{k}")


# %% [markdown]
# ## Stacking: M = k^2 M_1
#
# The PDE is linear in its input and has no other forcing, so the state of k
# actuators on one path is k times the state of one, and so are the
# sensitivities g. The FIM is quadratic in g: M_k = k^2 M_1, and with m = 3
# parameters
#
#     Psi_D(k) = -log det(k^2 M_1) = Psi_D(1) - 2 m log k = Psi_D(1) - 6 log k.
#
# A design with k free actuators can always put them all on the best path of
# one, so its optimum is at least 6 log k better than the one-actuator optimum:
# 4.16 for two, 6.59 for three. We check the identity on a given path.

# %%
PATH = "waypoints = [[0.2, 0.2], [0.8, 0.5]]   # from t = 0 to t = 1"
single = oed.evaluate(actuators_on(PATH, 1))
for k in (2, 3):
    stacked = oed.evaluate(actuators_on(PATH, k))
    drop = single.criteria["D"] - stacked.criteria["D"]
    print(f"{k} actuators on one path: Psi_D {stacked.criteria['D']:.6f}, drop {drop:.6f}, 6 log k = {6 * np.log(k):.6f}")
    np.testing.assert_allclose(stacked.fim, k**2 * single.fim, rtol=1e-9)
    assert abs(drop - 6 * np.log(k)) < 1e-8

# %% [markdown]
# The paper's Table 1, setup 3, reports 10.904 for one actuator, 7.36 for two
# and 5.8136 for three: drops of 3.54 and 5.09, less than 4.16 and 6.59.
# Stacking its one-actuator design would have done better, so its designs
# with more actuators are not optimal
# (the paper's values are scaled differently from eq. 8, but a constant
# scaling of M moves every cell by the same amount and leaves the differences
# alone).

# %%
table1_setup3 = {1: 10.904, 2: 7.36, 3: 5.8136}  # Tricaud and Chen, Table 1
for k in (2, 3):
    print(f"paper: drop 1 -> {k} actuators {table1_setup3[1] - table1_setup3[k]:.3f}, "
          f"stacking gives {6 * np.log(k):.3f}")

# %% [markdown]
# ## One actuator: the landscape of local optima
#
# The design problem is not convex: Ipopt ends at a local optimum that depends
# on where it starts. The planner runs several starts (the given position at
# rest, then random ones), re-checks each optimum with the full PDE and keeps
# the best. `result.starts` reports every start; `result.info["spread"]`
# counts the *distinct* optima (the same Psi_D and the same paths, up to
# relabelling the actuators).

# %%
DESIGN = """
[design]
criterion = "D"
optimize = ["actuators"]     # the sensors are given (section 3)

[design.actuators]
initial_positions = "free"   # the start is optimized too (eq. 31)

[design.actuators.vehicle]
name = "single_integrator"   # eq. 55
max_speed = 0.7              # eq. 56

[design.planner]
name = "pyomo_modal"
modes = 12                   # coarse reduced model (default 40)
nfe = 6                      # (default 10)
starts = {starts}
polish = ""                  # no full-fidelity polish, for speed

[design.search]
enabled = false              # the global phase ahead of the planner (on by default, docs/actuators.md) left
                             # out: this notebook shows the planner's own starts, and stays short
"""


def free_actuators(points, starts):
    text = SETUP_3 + "".join(f"[[actuators]]\nstatic = {list(p)}\n" for p in points)
    return oed.parse_case(text + DESIGN.format(starts=starts), name=f"free{len(points)}")


one = oed.optimize(free_actuators([(0.3, 0.3)], starts=3))
print(f"{'start':>5} {'status':>16} {'iter':>5} {'Psi_D NLP':>10} {'Psi_D PDE':>10}")
for s in one.starts:
    print(f"{s.start:5d} {s.status:>16} {s.iterations:5d} {s.criterion_nlp:10.4f} {s.criterion_hifi:10.4f}")
spread = one.info["spread"]
print(f"distinct optima: {spread['distinct_optima']} of {spread['starts']} starts, Psi_D: {spread['optima']}")

at_rest = oed.evaluate(actuators_on("static = [0.3, 0.3]", 1)).criteria["D"]
assert one.optimal and one.value_hifi == min(s.criterion_hifi for s in one.starts if s.optimal)
assert one.value_hifi < at_rest - 1  # moving the actuator pays: by more than a factor e in det M
assert abs(one.criteria_nlp["D"] - one.value_hifi) < 0.5  # the 12-mode model errs by a few tenths here

# %% [markdown]
# ## Two actuators against the bound
#
# With two actuators the planner adds one start of its own: the one-actuator
# problem optimized and both actuators put on its path, so the search begins
# at least 6 log 2 below the one-actuator optimum. Its result must keep that
# bound (up to the reduced model's error). On this coarse model the best two
# actuators found are exactly that: both on the one-actuator path (the full
# model and more starts find designs that split up, `docs/actuators.md`).

# %%
two = oed.optimize(free_actuators([(0.3, 0.3), (0.7, 0.7)], starts=1))
bound = one.value_hifi - 6 * np.log(2)
print(f"two actuators: Psi_D {two.value_hifi:.4f} (bound from stacking the best single design: {bound:.4f})")
print("starts:", [(s.start, s.origin or "given", round(s.criterion_hifi, 4)) for s in two.starts])
print("actuators sharing a path (names, largest gap):", two.plan.coinciding())
assert two.optimal and two.value_hifi <= bound + 0.01

fig, axes = plt.subplots(1, 2, figsize=(8, 4))
for ax, result, title in ((axes[0], one, "one actuator"), (axes[1], two, "two actuators")):
    for path in result.positions_of("actuator").values():
        ax.plot(path[:, 0], path[:, 1], "b-")
        ax.plot(*path[0], "bo", mfc="none")
        ax.plot(*path[-1], "bv")
    for s in (0.1, 0.7), (0.5, 0.2), (0.6, 0.4):
        ax.plot(*s, "rx", ms=9)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_title(f"{title}: Psi_D = {result.value_hifi:.2f}", fontsize=9)
plt.show()

# %% [markdown]
# ## Exercises
#
# 1. Run the one-actuator problem with 8 starts and another `seed`
#    (`[design.planner] seed = 1`). How many
#    distinct optima appear, and how often is the best one reached? What does
#    that say about trusting a single start?
# 2. Keep the two actuators apart (`min_distance = 0.2` in
#    `[design.actuators]`). How much Psi_D does that cost against the stacked
#    design, and where do they drive? Compare with the paper's Figs. 4-8.
# 3. Add a third actuator. Is the gain from the second to the third larger or
#    smaller than 6 log(3/2), the stacking bound's increment?
# 4. Raise `modes` to 20 and 40. How do the NLP's Psi_D and the PDE's
#    re-check converge toward each other?
