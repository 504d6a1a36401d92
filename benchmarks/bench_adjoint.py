"""Cost of the exact actuator-path gradient (discrete adjoint) against central finite differences.

    python benchmarks/bench_adjoint.py [--quick] [--repeats N] [--knots K] [--actuators A] [--nx NX --nt NT]

Case: section 6.2, theta = (0.1, -0.05, 0.2), no wave, Gaussian actuators
1000 exp(-50 |x - x_a(t)|^2) (eq. 54) on smooth paths of K knots each (default: 1
actuator, 21 knots), the moving sensor of Table 1's case 4, (0.1, 0.2) -> (0.6, 0.7),
sigma = 1, D-optimality, t in [0, 1], default grid nx=60, nt=120.

Measured, best of N with the paths interleaved:
  forward     `Diffusion2D.solve` with the actuators: the unit of cost
  pullback    `DiffusionSolution.pullback` of the criterion's cotangents (transposed
              evaluation, one backward sweep with the forward LU, the Gaussian's derivative)
  gradient    `oed.core.gradients.criterion_gradient` without the solve: FIM, dPsi/dM, the
              sensor gradient and the pullback
  value       `fisher_information` + Psi without the solve
  FD          central differences in every actuator path coordinate: 2 x A x K x 2 solves,
              each followed by the FIM and Psi, run once in full
Value and gradient by the adjoint cost forward + gradient; by finite differences
forward + value + FD. The FD loop runs once, so background load is not filtered
out of it as it is out of a best-of; the speedup is therefore also given with FD
at the best-of cost per solve, (1 + 2 x A x K x 2) x (forward + value), a lower
bound. The FD gradient is also compared with the adjoint one.

Set OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 for reproducible timings.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time

import numpy as np
import scipy

from oed.core.fim import fisher_information, trapezoid_weights
from oed.core.fleet import Path, Sensor
from oed.core.gradients import criterion_gradient
from oed_criteria import CRITERIA
from oed_diffusion.model import DEFAULT_NT, DEFAULT_NX, Diffusion2D, GaussianSource
from timing import best_of  # benchmarks/timing.py: the script's folder is on sys.path

THETA = np.array([0.1, -0.05, 0.2])  # section 6.2
SENSORS = [Sensor(Path.waypoints([[0.1, 0.2], [0.6, 0.7]], 0.0, 1.0))]  # Table 1, case 4
HORIZON = 1.0


def actuator_paths(count: int, knots: int) -> list[GaussianSource]:
    """Smooth loops inside the domain, one per actuator, sampled at `knots` equally spaced times."""
    t = np.linspace(0.0, HORIZON, knots)
    out = []
    for a in range(count):
        phase = 2 * np.pi * a / max(count, 1)
        points = np.column_stack([0.5 + 0.3 * np.cos(2 * np.pi * t + phase),
                                  0.5 + 0.25 * np.sin(4 * np.pi * t + phase)])
        out.append(GaussianSource(Path(t, points)))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--nx", type=int, default=DEFAULT_NX)
    parser.add_argument("--nt", type=int, default=DEFAULT_NT)
    parser.add_argument("--knots", type=int, default=21, help="knots per actuator path (default 21)")
    parser.add_argument("--actuators", type=int, default=1, help="number of actuators (default 1)")
    parser.add_argument("--step", type=float, default=1e-4, help="central-difference step (default 1e-4)")
    parser.add_argument("--repeats", type=int, default=5, help="best of N wall times (default 5)")
    parser.add_argument("--quick", action="store_true", help="smoke test: 6 knots, 2 repeats")
    args = parser.parse_args(argv)
    knots, repeats = (6, 2) if args.quick else (args.knots, args.repeats)

    model = Diffusion2D(forcing="none", nominal=THETA, nx=args.nx, nt=args.nt)
    model.operators()  # assembled once, outside all timings
    actuators = actuator_paths(args.actuators, knots)
    criterion = CRITERIA["D"]()
    n_fd = 2 * sum(a.path.points.size for a in actuators)

    print(f"# oed adjoint benchmark -- {datetime.datetime.now().isoformat(timespec='seconds')}")
    print(f"# python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, {platform.machine()}, "
          f"{os.cpu_count()} cpus, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"# command: python {' '.join(sys.argv)}")
    print(f"# case: section 6.2, theta={THETA.tolist()}, {len(actuators)} actuator(s) x {knots} knots x 2 coordinates, "
          f"1 moving sensor (case 4), D; grid nx={args.nx}, nt={args.nt}; best of {repeats}")

    solution = model.solve(THETA, HORIZON, actuators)
    result = criterion_gradient(solution, SENSORS, criterion)
    # the cotangents criterion_gradient hands to pullback, for timing the pullback alone
    t = solution.times
    weights = trapezoid_weights(t)
    g_psi = criterion.gradient(result.fim)
    g_psi = (g_psi + g_psi.T) / 2
    x = SENSORS[0].path.position(t)
    g_bar = (2 * weights / SENSORS[0].sigma ** 2)[:, None] * (solution.evaluate(x, t).g @ g_psi)
    pulled = solution.pullback(x, t, g_bar)
    assert all(np.abs(p - r).max() <= 1e-12 * np.abs(r).max() for p, r in zip(pulled, result.actuators))

    paths = {
        "forward": lambda: model.solve(THETA, HORIZON, actuators),
        "pullback": lambda: solution.pullback(x, t, g_bar),
        "gradient": lambda: criterion_gradient(solution, SENSORS, criterion),
        "value": lambda: criterion.value(fisher_information(solution, SENSORS)),
    }
    times = {name: np.inf for name in paths}
    for _ in range(repeats):
        for name, fn in paths.items():
            times[name] = min(times[name], best_of(fn, 1))

    def psi(inputs):
        return criterion.value(fisher_information(model.solve(THETA, HORIZON, inputs), SENSORS))

    start = time.perf_counter()
    fd = []
    for i, actuator in enumerate(actuators):
        grad = np.zeros_like(actuator.path.points)
        for idx in np.ndindex(grad.shape):
            values = []
            for sign in (1, -1):
                points = actuator.path.points.copy()
                points[idx] += sign * args.step
                inputs = list(actuators)
                inputs[i] = actuator.moved(Path(actuator.path.times, points))
                values.append(psi(inputs))
            grad[idx] = (values[0] - values[1]) / (2 * args.step)
        fd.append(grad)
    t_fd = time.perf_counter() - start
    scale = max(np.abs(g).max() for g in result.actuators)
    disagreement = max(np.abs(g - f).max() for g, f in zip(result.actuators, fd)) / scale

    fwd = times["forward"]
    adjoint_total = fwd + times["gradient"]
    fd_total = fwd + times["value"] + t_fd
    # the FD loop runs once, so background load is not filtered out of it as a best-of is;
    # n_fd x (best forward + best value) bounds what it would cost on a quiet machine
    fd_bound = fwd + times["value"] + n_fd * (fwd + times["value"])
    print()
    print(f"{'':<50} {'seconds':>9} {'x forward':>10}")
    rows = [
        ("forward solve (Diffusion2D.solve)", fwd),
        ("pullback (adjoint sweep + transposed evaluation)", times["pullback"]),
        ("criterion_gradient, no solve (incl. pullback)", times["gradient"]),
        ("Psi value, no solve (FIM + Psi)", times["value"]),
        (f"central FD: {n_fd} solves + FIM + Psi (run once)", t_fd),
        ("  per perturbed solve", t_fd / n_fd),
    ]
    for label, seconds in rows:
        print(f"{label:<50} {seconds:9.4f} {seconds / fwd:10.2f}")
    print()
    print(f"pullback / forward solve = {times['pullback'] / fwd:.2f}")
    print(f"value + gradient, adjoint: forward + criterion_gradient = {adjoint_total:.4f} s = "
          f"{adjoint_total / fwd:.2f} forward solves")
    print(f"value + gradient, central FD: forward + value + {n_fd} perturbed solves = {fd_total:.4f} s = "
          f"{fd_total / fwd:.1f} forward solves (at the best-of cost per solve: {fd_bound:.4f} s)")
    print(f"speedup (FD / adjoint) = {fd_total / adjoint_total:.1f}x as measured, "
          f"{fd_bound / adjoint_total:.1f}x at the best-of cost per solve")
    print(f"adjoint vs FD gradient (step {args.step:g}): max |diff| / max |gradient| = {disagreement:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
