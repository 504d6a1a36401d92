"""The cheap model of the global phase (oed/design/search.py) against the full PDE: error and cost, in one run.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_search.py [--case cases/table1/case3_1act.toml]

For a case with designed actuators and given static sensors (default: Table 1, setup 3, one actuator), on the
case's grid: the response kernels' g at the sensors, Psi and dPsi/d knots against a full PDE solve and its
discrete adjoint (`oed.core.gradients.criterion_gradient`) along random feasible walks, and the time of one cheap
evaluation (value and gradient) as a fraction of one full solve + adjoint, both measured here (best of 5).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from timing import best_of

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    import oed
    from oed.core.geometry import Path as Trajectory
    from oed.core.gradients import criterion_gradient
    from oed.design.search import Knots, SearchOptions, seed_knots
    from oed.design.search_models import ActuatorCheapModel

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", default=str(ROOT / "cases" / "table1" / "case3_1act.toml"))
    parser.add_argument("--paths", type=int, default=3)
    args = parser.parse_args(argv)
    case = oed.load_case(args.case)
    problem = oed.design_problem(case)
    clock = time.perf_counter()
    cheap = ActuatorCheapModel(problem, problem.theta, problem.window, problem.prior_fim)
    build = time.perf_counter() - clock
    print(f"case {Path(args.case).name}: {cheap.description}; built in {build:.2f} s")
    space = Knots(problem, problem.window, SearchOptions().segments)
    walks = [k for kind, k in seed_knots(problem, space, SearchOptions(starts=5 * args.paths, seed=1), cheap)
             if kind.startswith("walk")][:args.paths]
    sensors = [v.sensor() for v in problem.of_role("sensor")]
    for j, knots in enumerate(walks):
        actuators = [v.input(Trajectory(space.times, k)) for v, k in zip(problem.designed, knots)]
        solution = problem.model.solve(problem.theta, problem.horizon, actuators)
        full = criterion_gradient(solution, sensors, problem.criterion, problem.prior_fim, problem.window)
        positions = np.array([Trajectory(space.times, k).position(cheap.response.times) for k in knots])
        t = cheap.response.observation_times
        g = cheap.response.sample(positions)
        g_full = np.array([solution.evaluate(s.path.position(t), t).g for s in sensors])
        value, gradient = cheap.value_and_gradient(space.times, knots)
        grad_full = np.array(full.actuators)
        print(f"walk {j}: g error {np.abs(g - g_full).max() / np.abs(g_full).max():.1e} of max |g|; Psi cheap "
              f"{value:.6f}, full {full.value:.6f} (difference {value - full.value:+.1e}); gradient error "
              f"{np.abs(gradient - grad_full).max() / np.abs(grad_full).max():.1e} of its largest entry")
    knots = walks[0]
    actuators = [v.input(Trajectory(space.times, k)) for v, k in zip(problem.designed, knots)]

    def full_evaluation():
        solution = problem.model.solve(problem.theta, problem.horizon, actuators)
        criterion_gradient(solution, sensors, problem.criterion, problem.prior_fim, problem.window)

    step = [0.0]

    def cheap_evaluation():  # a new point each time: nothing cached
        step[0] += 1e-7
        cheap.value_and_gradient(space.times, knots + step[0])

    full_seconds, cheap_seconds = best_of(full_evaluation), best_of(cheap_evaluation)
    print(f"one evaluation of Psi and its gradient: full PDE + adjoint {full_seconds:.3f} s, cheap model "
          f"{1000 * cheap_seconds:.1f} ms: {full_seconds / cheap_seconds:.0f}x less (best of 5 each, this run)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
