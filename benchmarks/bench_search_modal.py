"""The modal cheap model of the global phase (`oed.design.search_models.ModalCheapModel`) against the full PDE.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_search_modal.py [--modes 40,60,100,150]
        [--cases cases/table1/case4_1act.toml,...] [--paths 4]

For cases the response kernels cannot do (moving given sensors: Table 1's setups 4 and 5; joint designs: the
wave case), on the case's own grid: Psi of the case's criterion along random feasible walks of every designed
vehicle (the global phase's `walk` starts), from the modal cheap model at each mode count and from the full PDE
(`DesignProblem.recheck`); the largest error in Psi, the largest error in a difference of Psi between two walks
(what ranking needs), whether the designs rank as at full fidelity (pairs more than 1e-3 apart there); the same at the local optima SLSQP reaches
from those walks on the cheap model with the most modes (`oed.design.search.local_optimum`; good designs, where the
global phase's ranking matters); the cost of one cheap evaluation (value and
gradient, best of 5) and of building the cheap model, all measured in this run.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from timing import best_of

ROOT = Path(__file__).resolve().parents[1]
CASES = ("cases/table1/case4_1act.toml", "cases/table1/case5_1act.toml", "cases/joint/wave_1act.toml")


def report(problem, space, cheap, modes, label, designs):
    from oed.core.problem import Trajectories

    full = np.array([problem.recheck(Trajectories(space.times, k)).criteria[problem.criterion.name] for k in designs])
    print(f"  {label}: full-PDE Psi_{problem.criterion.name} " + ", ".join(f"{v:.4f}" for v in full))
    for r in modes:
        values = np.array([cheap[r].value_and_gradient(space.times, k)[0] for k in designs])
        error = values - full
        spread = np.abs(error[:, None] - error[None, :]).max()
        apart = np.abs(full[:, None] - full[None, :]) > 1e-3  # designs the full PDE tells apart (not the same optimum)
        ranks = bool(np.all(np.sign(values[:, None] - values[None, :])[apart]
                            == np.sign(full[:, None] - full[None, :])[apart]))
        step = [0.0]

        def evaluation(model=cheap[r]):  # a new point each time: nothing cached
            step[0] += 1e-7
            model.value_and_gradient(space.times, designs[0] + step[0])

        seconds = best_of(evaluation)
        print(f"  {r:4d} modes: Psi error max {np.abs(error).max():.1e} (" + ", ".join(f"{e:+.1e}" for e in error)
              + f"), of differences {spread:.1e}; ranks as the full PDE (pairs > 1e-3 apart): {ranks}; one evaluation "
              f"{1000 * seconds:.1f} ms; built in {cheap[r].build_seconds:.1f} s")


def main(argv=None) -> int:
    import oed
    from oed.design.search import Knots, SearchOptions, local_optimum, seed_knots
    from oed.design.search_models import ModalCheapModel

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--modes", default="40,60,100,150")
    parser.add_argument("--paths", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=60, help="SLSQP iterations to the local optima")
    args = parser.parse_args(argv)
    modes = [int(r) for r in args.modes.split(",")]
    for name in args.cases.split(","):
        problem = oed.design_problem(oed.load_case(ROOT / name))
        space = Knots(problem, problem.window, SearchOptions().segments)
        cheap = {}
        for r in modes:
            clock = time.perf_counter()
            cheap[r] = ModalCheapModel(problem, problem.theta, problem.window, problem.prior_fim, modes=r)
            cheap[r].build_seconds = time.perf_counter() - clock
        print(f"{Path(name).name} ({problem.solve(problem.theta).discretization.describe()})")
        walks = [k for kind, k in seed_knots(problem, space, SearchOptions(starts=5 * args.paths, seed=1),
                                               cheap[modes[-1]]) if kind.startswith("walk")][:args.paths]
        optima = [local_optimum(cheap[modes[-1]], space, k, args.iterations)[1] for k in walks]
        for label, designs in (("walks", walks), ("local optima", optima)):
            report(problem, space, cheap, modes, label, designs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
