"""Re-planning without rebuilding: the Pyomo.dae planner's make_step against a rebuild for every plan.

    python benchmarks/bench_replan.py [--replans 9] [--drift 0.05] [--quick]

The online scheme (section 5) re-plans every 0.1 of the horizon with a new
estimate of theta. On Fig. 2a's case (3 single-integrator sensors, |u| <= 0.7,
D-optimal, default grid and planner settings), this script makes the first
plan over [0, 1], then re-plans at t0 = 0.1, ..., 0.9 with theta drifted by
--drift (each entry up or down, seeded) from where the vehicles are, with the
information of [0, t0] along the executed plan as prior. Each re-plan is made
in the same run three ways:

  warm        planner.make_step on the NLP built once, from the previous plan with its multipliers
  cold        the same NLP from the previous plan's states only (no multipliers)
  rebuild     a new planner (setup: surrogate degree and rank, Pyomo model, NL write, CasADi build) and one
              make_step from the same start: what every plan cost before the NLP took its changing data as
              parameters

It prints per re-plan the split (PDE, surrogate refit, Ipopt) and the medians
with their ratio; the three routes' Psi_D at high fidelity are compared. The
target is a median warm re-plan <= 0.5 s on 2 cores.

Set OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 for reproducible timings.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

CASE = Path(__file__).resolve().parents[1] / "cases" / "fig2a.toml"
EVERY = 0.1  # re-plan interval, fraction of the horizon (section 6.3 does not say; our default)
SEED = 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--replans", type=int, default=9)
    parser.add_argument("--drift", type=float, default=0.05)
    parser.add_argument("--quick", action="store_true", help="coarse grid and collocation (a smoke run)")
    args = parser.parse_args()

    import oed
    from oed.core.fim import fisher_information
    from oed.core.geometry import Window
    from oed.design.planner import Guess

    text = CASE.read_text()
    if args.quick:
        text = text.replace('forcing = "wave"', 'forcing = "wave"\nnx = 30\nnt = 60') + \
            "\n[design.planner]\nnfe = 8\nncp = 2\ndegree = 16\n"
    case = oed.parse_case(text, "fig2a")
    problem = oed.design_problem(case)
    planner = oed.build_planner(case)

    clock = time.perf_counter()
    planner.setup(problem)
    setup_seconds = time.perf_counter() - clock
    plan = planner.make_step(problem.theta, problem.window)
    print(f"oed {oed.__version__}, {platform.python_version()}, {os.cpu_count()} cores, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}")
    print(f"setup (Pyomo model, surrogate degree/rank, NL write, CasADi build): {setup_seconds:.2f} s "
          f"({', '.join(f'{k} {v:.2f}' for k, v in planner.setup_timings.items())})")
    print(f"first plan [0, 1]: {plan.status}, {plan.iterations} iterations, Psi_D {plan.criteria_hifi['D']:.6f}")

    rng = np.random.default_rng(SEED)
    theta = problem.theta.copy()
    executed = plan  # the vehicles follow the latest plan
    last_warm = planner._last
    rows = []
    print(f"{'t0':>4} {'route':>7} {'total s':>8} {'pde':>6} {'refit':>6} {'ipopt':>6} {'iter':>5} {'Psi_D hifi':>11}")
    for k in range(1, args.replans + 1):
        t0 = round(k * EVERY, 10)
        theta = theta * (1 + args.drift * rng.choice([-1.0, 1.0], size=theta.size))
        window = Window(t0, 1.0)
        start = executed.state_at(t0)
        solution = problem.solve(executed.theta)
        past = fisher_information(solution, [v.sensor(executed.path(v.name)) for v in problem.designed],
                                  Window(0.0, t0))
        results = {}

        problem.cache.clear()  # every route pays for its own PDE solve at the new theta
        planner._last = last_warm  # the previous plan and its multipliers, as in the online loop
        clock = time.perf_counter()
        warm = planner.make_step(theta, window, start, past, warm=executed)
        results["warm"] = (time.perf_counter() - clock, warm)
        last_warm = planner._last

        problem.cache.clear()
        cold_guess = Guess(executed.times, executed.states, executed.controls)  # the same start, no multipliers
        clock = time.perf_counter()
        cold = planner.make_step(theta, window, start, past, warm=cold_guess)
        results["cold"] = (time.perf_counter() - clock, cold)

        clock = time.perf_counter()  # rebuild: a new planner, set up for this plan
        fresh = oed.build_planner(case)
        fresh_problem = oed.design_problem(case)
        fresh.setup(fresh_problem)
        rebuilt = fresh.make_step(theta, window, start, past, warm=cold_guess)
        results["rebuild"] = (time.perf_counter() - clock, rebuilt)
        for route, (seconds, p) in results.items():
            t = p.timings
            print(f"{t0:4.1f} {route:>7} {seconds:8.3f} {t.get('pde', 0):6.3f} {t.get('surrogate_fit', 0):6.3f} "
                  f"{t.get('ipopt', 0):6.3f} {p.iterations:5d} {p.criteria_hifi['D']:11.6f}"
                  + ("" if p.optimal else f"  {p.status}"))
            rows.append((route, seconds, p))
        executed = warm

    med = {r: statistics.median(s for route, s, _ in rows if route == r) for r in ("rebuild", "cold", "warm")}
    its = {r: statistics.median(p.iterations for route, _, p in rows if route == r) for r in ("cold", "warm")}
    spread = max(abs(a[2].criteria_hifi["D"] - b[2].criteria_hifi["D"])
                 for a, b in zip(rows[0::3], rows[2::3]))  # warm against rebuild, per re-plan
    print(f"median re-plan: rebuild {med['rebuild']:.3f} s, cold {med['cold']:.3f} s ({its['cold']:.0f} iterations), "
          f"warm {med['warm']:.3f} s ({its['warm']:.0f} iterations)")
    print(f"speed-up of the warm re-plan over a rebuild: {med['rebuild'] / med['warm']:.1f}x "
          f"(target: warm median <= 0.5 s: {'met' if med['warm'] <= 0.5 else 'NOT met'})")
    print(f"largest |Psi_D(rebuild) - Psi_D(warm)| at high fidelity: {spread:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
