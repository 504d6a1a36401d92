"""Real time: the wall time per segment of the online experiment, against rebuilding the planner every time.

    python benchmarks/bench_online.py [--case cases/fig10.toml] [--seed 0]

Runs the default case (Fig. 10: 3 sensors, sigma = 1e-3, re-plan every 0.1, Richardson-extrapolated
61 x 61 x 200 design grid) twice in one process, with the same seed:

  loop      the interlaced strategy as `oed online` runs it: the NLP built once and re-solved warm (with
            Ipopt's multipliers), the estimator's last PDE solve at theta_hat put into the planner's cache
  rebuild   the same loop, but every re-plan builds a new planner (surrogate degree and rank, Pyomo model, NL
            write, CasADi build) on a new design problem, which solves the PDE at theta_hat itself: a second
            solve per segment, as without the shared cache (its setup's solve at theta^0 is given to it)

and prints per segment the wall time of estimate + re-plan with its split (PDE, least squares, surrogate
refit, Ipopt) and the medians, their ratio, and the CPU time over the wall time (well below 1: the cores
were shared). The target is a median <= 0.5 s per segment for the loop on 2 cores.

Set OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 for reproducible timings.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

from oed.design.planner import Planner
from timing import machine_line, timed_online_run

CASE = Path(__file__).resolve().parents[1] / "cases" / "fig10.toml"


class Rebuilding(Planner):
    """A planner that is built anew for every plan (on a new design problem): the baseline. A `Planner`, so that
    the first plan's driver (`oed.design.optimize`) takes it as any other."""

    def __init__(self, case, registry, problem):
        self.case, self.registry, self.given = case, registry, problem

    def setup(self, problem):
        self.problem = problem

    def make_step(self, theta, window, start_state=None, prior_fim=None, warm=None):
        from oed.closedloop.experiment import build_experiment

        clock = time.perf_counter()
        fresh = build_experiment(self.case, self.registry)
        fresh.problem.remember(self.given.solve(self.given.theta))  # setup's solve at theta^0 is not counted
        fresh.planner.setup(fresh.problem)
        built = time.perf_counter() - clock
        plan = fresh.planner.make_step(theta, window, start_state, prior_fim, warm)
        plan.timings["setup"] = built
        return plan

    def warm_state(self):
        return None


def run(case, registry, rebuild: bool, seed: int):
    from oed.closedloop.experiment import build_experiment

    experiment = build_experiment(case, registry, seed)
    if rebuild:
        experiment.planner = Rebuilding(case, registry, experiment.problem)
    return timed_online_run(experiment)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default=str(CASE))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import oed
    from oed.plugins import default_registry

    registry = default_registry()
    case = oed.load_case(args.case, registry, check_design=False)
    print(machine_line())
    print(f"case {Path(args.case).name}: {case.title}")
    results = {}
    for route in ("loop", "rebuild"):
        setup, rows = run(case, registry, route == "rebuild", args.seed)
        results[route] = rows
        print(f"{route}: setup (truth, planner, first plan) {setup:.2f} s")
    print(f"{'t':>4} | {'loop s':>7} {'pde':>6} {'lsq':>6} {'refit':>6} {'ipopt':>6} {'cpu/wall':>8} | "
          f"{'rebuild s':>9} {'pde':>6} {'build':>6} {'ipopt':>6}")
    for a, b in zip(results["loop"], results["rebuild"]):
        sa, sb = a.seconds, b.seconds
        build = sb.get("replan", 0.0) - sb.get("prior", 0.0) - sum(sb.get(k, 0.0) for k in ("refit", "ipopt",
                                                                                          "nlp_update", "hifi_check"))
        print(f"{a.t:4.1f} | {sa['total']:7.3f} {sa.get('pde', 0):6.3f} {sa.get('least_squares', 0):6.3f} "
              f"{sa.get('refit', 0):6.3f} {sa.get('ipopt', 0):6.3f} {sa['cpu'] / max(sa['total'], 1e-9):8.2f} | "
              f"{sb['total']:9.3f} {sb.get('pde', 0):6.3f} {build:6.3f} {sb.get('ipopt', 0):6.3f}")
    timed = {r: [s for s in rows if s.plan is not None] for r, rows in results.items()}  # estimate + re-plan
    median = {r: statistics.median(s.seconds["total"] for s in rows) for r, rows in timed.items()}
    cpu = sum(s.seconds["cpu"] for s in timed["loop"]) / sum(s.seconds["total"] for s in timed["loop"])
    solves = [s.pde_solves.get("planner", 0) for s in timed["loop"]]
    print(f"median per segment (estimate + re-plan, {len(timed['loop'])} segments): loop "
          f"{median['loop']:.3f} s, rebuild {median['rebuild']:.3f} s; rebuild / loop = "
          f"{median['rebuild'] / median['loop']:.1f}x")
    shared = " (well below 1: the cores were shared, the times are longer than on idle ones)" if cpu < 0.9 else ""
    print(f"target median <= 0.5 s: {'met' if median['loop'] <= 0.5 else 'NOT met'}; the loop's CPU time / wall "
          f"time {cpu:.2f}{shared}; PDE solves by the loop's planner: {sum(solves)}")
    final = {r: rows[-1].theta_hat for r, rows in results.items()}
    print(f"final theta_hat: loop {final['loop']}, rebuild {final['rebuild']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
