"""Fig. 2a end to end: PDE, surrogate, NLP build, CasADi, Ipopt, high-fidelity re-check.

    python benchmarks/bench_fig2a.py [--quick] [--starts N] [--nfe N --ncp N] [--repeats N] [--runs N] [--no-scaling]

What `oed run cases/fig2a.toml` does, without the plot and the files:
`oed.load_case`, `oed.design_problem(case)`, `oed.build_planner(case)` and
`oed.optimize(problem, planner)`: the planner's setup (PDE solve, surrogate
degree and rank, NLP written and differentiated once), then a plan from each
start (refit, Ipopt, high-fidelity re-check); the best start by its
high-fidelity criterion is returned.

The unit of cost is one PDE + sensitivities solve, `case.solve()`, best of
--repeats (default 3), measured in the same process before the run. The
run's wall time is printed in seconds and as a multiple of that unit.

Time split (the result's timings):
  PDE            PDE + sensitivity solves (once: the problem caches the solution per theta)
  surrogate_fit  setup: Chebyshev fits to tolerance (degrees, then ranks, each checked on a 37x37 grid per time);
                 then one refit at fixed degree and rank per start
  model_build    setup: pyomo.dae discretization, parameters, constraints; then guesses and parameter values per start
  nl_write       Pyomo's NL writer (once per run)
  casadi_build   NlpBuilder.import_nl + nlpsol('ipopt', expand=True) with the parameters in p (once per run)
  ipopt          Ipopt's iterations, summed over the starts
  hifi_check     the FIM of the optimized trajectories from the high-fidelity solution, every start
  other          wall - everything above (case loading, plan assembly, ...)
Imports of pyomo, pyomo.dae and casadi happen before the clock starts and are
printed separately; a cold `oed run` pays them too.

Scaling table (skipped with --no-scaling): the same problem at nfe in (5, 10,
20) with ncp = 3, one start each, reusing the run's PDE solution. With --quick:
nfe in (4, 8), ncp = 2. With --runs N every run is repeated N times and the
per-stage minima are printed (the wall time is the minimum wall, so the stages
need not add up to it exactly).

Set OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 for reproducible timings.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import gc
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

import oed
from timing import best_of  # benchmarks/timing.py: the script's folder is on sys.path

CASE = Path(__file__).resolve().parents[1] / "cases" / "fig2a.toml"
STAGES = ("surrogate_fit", "model_build", "nl_write", "casadi_build", "ipopt", "hifi_check")


def load(path: Path, **planner):
    """The case with [design.planner] options overridden in memory (the file is not touched)."""
    case = oed.load_case(path)
    chosen = case.design.planner
    options = {**chosen.options, **{k: v for k, v in planner.items() if v is not None}}
    design = dataclasses.replace(case.design, planner=dataclasses.replace(chosen, options=options))
    return dataclasses.replace(case, design=design)


class Design:
    """The best plan with the run's report, under the names this script prints."""

    def __init__(self, result):
        plan = result.plan
        self.criterion, self.iterations, self.starts = plan.criterion, plan.iterations, result.starts
        self.positions, self.fim_hifi = plan.positions, plan.fim_hifi
        self.criteria_nlp, self.criteria_hifi = plan.criteria_model, plan.criteria_hifi
        self.info = {**plan.info, **result.info}


def one_run(path: Path, solution=None, **planner):
    """(design, seconds per stage incl. 'PDE' and 'other', wall seconds, solution) of one end-to-end run."""
    gc.collect()
    start = time.perf_counter()
    case = load(path, **planner)
    problem = oed.design_problem(case)
    if solution is not None:
        problem.remember(solution)
    result = oed.optimize(problem, oed.build_planner(case))
    wall = time.perf_counter() - start
    t = result.timings
    split = {"PDE": problem.stats["pde_seconds"],
             **{k: t.get(k, 0.0) + t.get(f"setup.{k}", 0.0) for k in STAGES}}
    split["other"] = wall - sum(split.values())
    return Design(result), split, wall, problem.solve()


def expression_size(design, n_sensors: int, n_params: int) -> tuple[int, int, int]:
    """Multiply-adds of the surrogate in the NLP: (modes, weights, collocation times that carry them).

    Per sensor and time, R modes u_r(xi_1) of p+1 Horner terms each (named expressions, written
    once) and m components sum_r u_r w_ir(xi_2) with R Horner polynomials of p+1 terms each.
    """
    p, rank = design.info["surrogate"]["degree"], design.info["surrogate"].get("rank")
    rank = p + 1 if rank is None else rank
    times = design.info["collocation"]["points"] - 1  # no field constraint at t = 0
    per = n_sensors * times
    return rank * (p + 1) * per, n_params * rank * (p + 1) * per, times


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kB


def scaling_table(args, scaling, solution, unit: float, n_sensors: int, n_params: int, crit: str) -> None:
    """The nfe scaling rows: one start each on the run's PDE solution, per-stage minima of --runs."""
    nfes, sncp = scaling
    print(f"\n== scaling in the time discretization: ncp={sncp}, one start each, the run's PDE solution reused"
          f"{f'; per-stage minima of {args.runs} runs' if args.runs > 1 else ''}")
    print(f"{'nfe':>4} {'pts':>4} {'deg':>4} {'R':>3} {'err':>8} {'vars':>6} {'cons':>6} {'madds':>8} "
          f"{'fit s':>6} {'build s':>7} {'nl s':>6} {'casadi s':>8} {'ipopt s':>7} {'iter':>5} {'hifi s':>6} "
          f"{'total s':>7} {'x PDE':>6} {'Psi NLP':>9} {'Psi hifi':>9}")
    for n in nfes:
        reps = [one_run(args.case, solution=solution, nfe=n, ncp=sncp, starts=1) for _ in range(args.runs)]
        d = reps[0][0]
        s = {k: min(r[1][k] for r in reps) for k in reps[0][1]}
        w = min(r[2] for r in reps)
        madds = sum(expression_size(d, n_sensors, n_params)[:2])
        sz, su = d.info["nlp_size"], d.info["surrogate"]
        print(f"{n:>4} {d.info['collocation']['points']:>4} {su['degree']:>4} {su.get('rank', su['degree'] + 1):>3} {su['max_rel_error']:8.1e} "
              f"{sz['variables']:>6} {sz['constraints']:>6} {madds:>8} {s['surrogate_fit']:6.2f} "
              f"{s['model_build']:7.2f} {s['nl_write']:6.2f} {s['casadi_build']:8.2f} {s['ipopt']:7.2f} "
              f"{d.iterations:>5} {s['hifi_check']:6.3f} {w:7.2f} {w / unit:6.0f} "
              f"{d.criteria_nlp[crit]:9.5f} {d.criteria_hifi[crit]:9.5f}")
    print("columns: pts collocation time points; deg/R/err the surrogate's degree, rank and max relative error; madds")
    print("         the surrogate's multiply-adds in the NLP; total = wall of the run without the PDE solve (reused)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", type=Path, default=CASE, help="case file (default cases/fig2a.toml)")
    parser.add_argument("--quick", action="store_true", help="smaller run: nfe=8, ncp=2; scaling over nfe (4, 8)")
    parser.add_argument("--starts", type=int, default=None, help="multi-start count (default: the case's, 4)")
    parser.add_argument("--nfe", type=int, default=None, help="finite elements (default: the case's, 20; 8 with --quick)")
    parser.add_argument("--ncp", type=int, default=None, help="collocation points per element (default 3; 2 with --quick)")
    parser.add_argument("--repeats", type=int, default=3, help="best of N for the PDE baseline (default 3)")
    parser.add_argument("--runs", type=int, default=1,
                        help="repeat each end-to-end run (and scaling row), keep per-stage minima (default 1)")
    parser.add_argument("--no-scaling", action="store_true", help="skip the nfe scaling table")
    args = parser.parse_args(argv)
    nfe = args.nfe if args.nfe is not None else (8 if args.quick else None)
    ncp = args.ncp if args.ncp is not None else (2 if args.quick else None)
    scaling = ((4, 8), 2) if args.quick else ((5, 10, 20), 3)

    import casadi
    import pyomo

    print(f"# oed Fig. 2a end-to-end benchmark -- {datetime.datetime.now().isoformat(timespec='seconds')}")
    print(f"# python {platform.python_version()}, numpy {np.__version__}, pyomo {pyomo.version.version}, "
          f"casadi {casadi.__version__}, {platform.machine()}, {os.cpu_count()} cpus, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, load average {os.getloadavg()[0]:.1f}")
    print(f"# command: python {' '.join(sys.argv)}")

    clock = time.perf_counter()
    import pyomo.dae  # noqa: F401
    import pyomo.environ  # noqa: F401
    from oed_pyomo import nlsolve, planner  # noqa: F401
    imports = time.perf_counter() - clock

    case = load(args.case, nfe=nfe, ncp=ncp, starts=args.starts)
    opts = oed.build_planner(case).options
    print(f"# case: {args.case.name}: {case.title}")
    print(f"# grid nx={getattr(case.model, 'nx', '?')}, nt={getattr(case.model, 'nt', '?')}; planner nfe={opts.nfe}, ncp={opts.ncp} "
          f"({opts.scheme}), starts={opts.starts}, surrogate tolerance {opts.surrogate_tolerance:g}, "
          f"solver {opts.solver}, tol {opts.tol:g}")

    unit = best_of(case.solve, args.repeats)
    print(f"\nbaseline unit: one PDE + 3 sensitivities solve (case.solve), best of {args.repeats}: {unit:.3f} s")
    print(f"imports (pyomo.environ, pyomo.dae, casadi, plugin; before the clock, not in the wall time): {imports:.2f} s")

    runs = [one_run(args.case, nfe=nfe, ncp=ncp, starts=args.starts) for _ in range(args.runs)]
    design, _, _, solution = runs[0]
    split = {k: min(r[1][k] for r in runs) for k in runs[0][1]}
    wall = min(r[2] for r in runs)
    walls = ", ".join(f"{r[2]:.2f}" for r in runs)

    n_sensors, n_params = design.positions.shape[0], design.fim_hifi.shape[0]
    modes, weights, carrying = expression_size(design, n_sensors, n_params)
    sur, col, nlp = design.info["surrogate"], design.info["collocation"], design.info["nlp_size"]
    crit = design.criterion
    print(f"\n== end-to-end run ({args.runs} run{'s' if args.runs > 1 else ''}; "
          f"{'per-stage minima, ' if args.runs > 1 else ''}wall {walls} s)")
    print(f"wall time: {wall:.2f} s = {wall / unit:.0f} x one PDE + sensitivities solve")
    print(f"{'stage':<14} {'seconds':>8} {'% wall':>7} {'x PDE':>7}")
    for key, seconds in split.items():
        print(f"{key:<14} {seconds:8.2f} {100 * seconds / wall:6.1f}% {seconds / unit:7.1f}")
    print(f"{'wall':<14} {wall:8.2f} {100.0:6.1f}% {wall / unit:7.1f}")
    print(f"NLP: {nlp['variables']} variables, {nlp['constraints']} constraints; collocation {col['scheme']} "
          f"nfe={col['nfe']}, ncp={col['ncp']}: {col['points']} time points")
    print(f"surrogate: Chebyshev degree p={sur['degree']}, rank R={sur.get('rank', 'full')}, "
          f"max relative error {sur['max_rel_error']:.2e} "
          f"(per parameter {', '.join(f'{e:.1e}' for e in sur['per_parameter'])}; {sur['check_points']} check points)")
    rank = sur.get("rank", sur["degree"] + 1)
    print(f"surrogate in the NLP, multiply-adds: modes R(p+1) = {rank * (sur['degree'] + 1)} + weights m R(p+1) = "
          f"{n_params * rank * (sur['degree'] + 1)} per sensor and time, x {n_sensors} sensors x {carrying} times "
          f"= {modes + weights:,} (uncompressed m (p+1)^2 would be {n_params * (sur['degree'] + 1) ** 2 * n_sensors * carrying:,})")
    print(f"{'start':>5} {'status':<18} {'iter':>5} {'ipopt s':>8} {'Psi_' + crit + ' NLP':>11} {'Psi_' + crit + ' hifi':>11}")
    for r in design.starts:
        nlp_v = "n/a" if r.criterion_nlp is None else f"{r.criterion_nlp:.6f}"
        hifi_v = "n/a" if r.criterion_hifi is None else f"{r.criterion_hifi:.6f}"
        print(f"{r.start:>5} {r.status:<18} {r.iterations:>5} {r.solver_seconds:8.2f} {nlp_v:>11} {hifi_v:>11}")
    best_nlp, best_hifi = design.criteria_nlp[crit], design.criteria_hifi[crit]
    spread = design.info["spread"]
    print(f"best: Psi_{crit} NLP {best_nlp:.6f}, high fidelity {best_hifi:.6f} (NLP - hifi {best_nlp - best_hifi:+.1e}); "
          f"{spread['optimal_starts']}/{spread['starts']} starts optimal, hifi spread "
          f"{spread['worst'] - spread['best']:.1e}")

    if not args.no_scaling:
        scaling_table(args, scaling, solution, unit, n_sensors, n_params, crit)
    print(f"\npeak RSS of this process: {rss_mb():.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
