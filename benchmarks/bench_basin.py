"""The basin rule of the online re-plan: its cost per re-plan and what it gains, against the warm re-plan.

    python benchmarks/bench_basin.py [--case cases/fig10.toml] [--theta-true 0.5,-0.2,0.1] [--seed 0]

Runs the interlaced strategy on the case twice in one process, with the same seed and truth:

  warm     every re-plan warm from the last plan (`[online.strategy] basin = "warm"`, the scheme before)
  global   the default rule (`oed.closedloop.loop.BasinOptions`): a small cheap global phase from where the vehicles are
           at every re-plan; the polish starts from its best when the warm plan is behind it by more than
           `basin_threshold`

and prints per segment the re-plan's wall time (the global phase's share), Ipopt's iterations, whether the
basin changed and by how much, the plan's Psi at high fidelity; then the median re-plan time of both, their
ratio, and log10 det M(theta_true) of the samples each run took (the information the oracle's paths are
measured against in docs/online.md). The ratio is measured within one run; on cores shared with other work
the absolute times are longer than on idle ones.

Set OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 for reproducible timings.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
from pathlib import Path

import numpy as np

from timing import machine_line, timed_online_run

CASE = Path(__file__).resolve().parents[1] / "cases" / "fig10.toml"


def run(case, registry, rule: str, seed: int):
    from oed.closedloop.experiment import build_experiment
    from oed.closedloop.loop import Loop

    online = dataclasses.replace(case.online, strategy="interlaced", strategy_options={"basin": rule})
    experiment = build_experiment(dataclasses.replace(case, online=online), registry, seed)
    loop = Loop(experiment)
    setup, rows = timed_online_run(experiment, loop)
    summary = loop.result().to_dict()
    return setup, rows, summary


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default=str(CASE))
    parser.add_argument("--theta-true", default="0.5,-0.2,0.1", help="the truth, comma-separated ('case': the case's)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import oed
    from oed.plugins import default_registry

    registry = default_registry()
    case = oed.load_case(args.case, registry, check_design=False)
    if args.theta_true != "case":
        truth = case.model.check_theta(np.array([float(v) for v in args.theta_true.split(",")]), "--theta-true")
        case.model.check_admissible(truth, "--theta-true")
        case = dataclasses.replace(case, online=dataclasses.replace(case.online, theta_true=truth))
    print(machine_line())
    print(f"case {Path(args.case).name}: {case.title}; theta_true = {case.online.theta_true.tolist()}, seed {args.seed}")
    results = {}
    for rule in ("warm", "global"):
        setup, rows, summary = run(case, registry, rule, args.seed)
        results[rule] = (rows, summary)
        print(f"{rule}: setup (truth, planner, first plan) {setup:.2f} s")
    print(f"{'t':>4} | {'warm s':>7} {'it':>3} {'Psi_hifi':>10} | {'global s':>8} {'phase':>6} {'it':>3} "
          f"{'Psi_hifi':>10}  basin (gap)")
    for a, b in zip(results["warm"][0], results["global"][0]):
        if a.plan is None or b.plan is None:
            continue
        basin = b.plan.basin
        word = "-" if basin is None else ("changed" if basin.changed else "kept") + (
            "" if basin.gap is None else f" ({basin.gap:+.4f})")
        print(f"{a.t:4.1f} | {a.seconds['replan']:7.3f} {a.plan.iterations:3d} {a.plan.criterion_hifi:10.4f} | "
              f"{b.seconds['replan']:8.3f} {b.seconds.get('basin', 0.0):6.3f} {b.plan.iterations:3d} "
              f"{b.plan.criterion_hifi:10.4f}  {word}")
    median = {rule: statistics.median(s.seconds["replan"] for s in rows if s.plan is not None)
              for rule, (rows, _) in results.items()}
    changed = sum(1 for s in results["global"][0] if s.plan is not None and s.plan.basin and s.plan.basin.changed)
    replans = sum(1 for s in results["global"][0] if s.plan is not None)
    print(f"median re-plan: warm {median['warm']:.3f} s, global {median['global']:.3f} s; global / warm = "
          f"{median['global'] / median['warm']:.1f}x; the basin changed at {changed} of {replans} re-plans")
    info = {rule: summary["log10_det_fim_true"] for rule, (_, summary) in results.items()}
    print(f"log10 det M(theta_true) of the samples: warm {info['warm']:.4f}, global {info['global']:.4f} "
          f"(difference {info['global'] - info['warm']:+.4f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
