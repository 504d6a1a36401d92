"""Psi_D's error and the time against the FEM model's `tolerance`: uniform against corner-graded meshes.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_fem_tolerance.py [--quick]

Two domains with re-entrant corners, the paper's theta^0 and wave (eqs. 47-48), three static sensors
beside the corners (our choice):
  L-shape: the unit square without its upper right quarter (one corner of 3 pi / 2 at (0.5, 0.5));
  square with a hole: the unit square without [0.4, 0.6]^2 (four such corners).
For each tolerance and refinement (`refinement = "uniform"` or `"graded"`), FEMModel(tolerance=...)
meets its tolerance for the sensors' FIM (`meet_tolerance`: rounds of solve + estimate); the columns are
its wall and CPU time (all rounds), the final mesh's degrees of freedom and nt, the estimated and the true
largest FIM entry error relative to sqrt(M_ii M_jj), and the estimated and true error of Psi_D = -log det M.

The truth M*: P2 on the graded mesh at h = H_REF with nt = 120, plus the time error of nt = 120 removed by
Richardson from the graded mesh at 2 H_REF with nt = 120 and 240 (Crank-Nicolson, order 2); printed with
it, the change of M from 2 H_REF to H_REF at nt = 120 (which bounds the reference's space error).
`--quick`: the tolerances 1e-2 and 3e-3 only, and the reference at 2 H_REF (for a trial run).
`--alignment`: instead, Psi_D's error on the graded L-shape for h = 0.09 ... 0.03, with the sensors moved by
0, 0.012 and 0.025 in x1 and x2: a P2 field's value at a point depends on where the point falls in its
triangle, so the error is not a smooth function of h.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time

import numpy as np

from oed.core.fim import fisher_information
from oed.core.fleet import Path, Sensor
from oed.plugins import default_registry
from oed_fem.model import FEMModel

SQUARE = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
DOMAINS = {
    "L-shape": dict(polygon=[[0.0, 0.0], [1.0, 0.0], [1.0, 0.5], [0.5, 0.5], [0.5, 1.0], [0.0, 1.0]], holes=[],
                    sensors=[[0.45, 0.9], [0.9, 0.45], [0.6, 0.45]]),
    "square with a hole": dict(polygon=SQUARE, holes=[[[0.4, 0.4], [0.6, 0.4], [0.6, 0.6], [0.4, 0.6]]],
                               sensors=[[0.3, 0.5], [0.7, 0.7], [0.5, 0.25]]),
}
TOLERANCES = (1e-2, 3e-3, 1e-3)
H_REF = 0.0125
FIXED = (0.05, 0.025, 0.0125)  # uniform meshes of a given h: the estimate against the truth, and its cost


def psi_d(fim: np.ndarray) -> float:
    sign, logdet = np.linalg.slogdet(fim)
    return -logdet if sign > 0 else math.inf


def relative(e: np.ndarray, fim: np.ndarray) -> float:
    d = np.sqrt(np.abs(np.diag(fim)))
    return float(np.max(np.abs(e) / np.outer(d, d)))


def model(spec: dict, **options) -> FEMModel:
    return FEMModel(domain="polygon", polygon=spec["polygon"], holes=spec["holes"] or None, **options)


def reference(spec: dict, sensors, h: float) -> np.ndarray:
    def fim(h, nt):
        return fisher_information(model(spec, h=h, nt=nt, refinement="graded").solve(), sensors)

    fine, coarse, coarse_dt = fim(h, 120), fim(2 * h, 120), fim(2 * h, 240)
    time_error = (coarse - coarse_dt) * 4 / 3  # of nt = 120
    star = fine - time_error
    print(f"#   M*: graded h = {h} (nt = 120) minus the time error of nt = 120; space change from h = {2 * h}: "
          f"{relative(fine - coarse, star):.1e} of sqrt(M_ii M_jj) (Psi_D {abs(psi_d(fine) - psi_d(coarse)):.1e}); "
          f"time error removed {relative(time_error, star):.1e}; Psi_D* = {psi_d(star):.6f}")
    return star


def tolerance_rows(spec: dict, sensors, star: np.ndarray, tolerances, criteria) -> None:
    goal = lambda s: fisher_information(s, sensors)  # noqa: E731
    for refinement in ("uniform", "graded"):
        for tol in tolerances:
            m = model(spec, tolerance=tol, refinement=refinement)
            clock, cpu = time.perf_counter(), time.process_time()
            solution, error = m.meet_tolerance(goal)
            seconds, cpu = time.perf_counter() - clock, time.process_time() - cpu
            fim = goal(solution)
            error.with_criteria(criteria)
            true_d = abs(psi_d(fim) - psi_d(star))
            est_rel, true_rel = float(np.max(error.relative(fim))), relative(fim - star, star)
            print(f"{refinement:>8} {tol:8.0e} {seconds:8.1f} {cpu:7.1f} {m.n_dofs:8d} {m.nt:5d} {len(m.adaptation['rounds']):6d} "
                  f"{est_rel:10.2e} {true_rel:10.2e} {error.criteria['D']:10.2e} {true_d:10.2e} "
                  f"{'yes' if true_rel <= tol else 'NO':>8}", flush=True)


def fixed_rows(spec: dict, sensors, star: np.ndarray, criteria) -> None:
    for h in FIXED:
        clock = time.process_time()
        m = model(spec, h=h)  # its mesh, as the estimate builds its coarser ones
        solution = m.solve()
        fim = fisher_information(solution, sensors)
        seconds = time.process_time() - clock
        clock = time.process_time()
        error = m.fim_error(solution, lambda s: fim if s is solution else fisher_information(s, sensors))
        cost = time.process_time() - clock
        error.with_criteria(criteria)
        print(f"{h:8.4f} {m.n_dofs:8d} {seconds:8.2f} {cost / seconds:6.2f} {error.orders['space']:6.2f} "
              f"{error.orders['space_used']:6.2f} {float(np.max(error.relative(fim))):10.2e} "
              f"{relative(fim - star, star):10.2e} {error.criteria['D']:10.2e} {abs(psi_d(fim) - psi_d(star)):10.2e}",
              flush=True)


def alignment() -> None:
    spec = DOMAINS["L-shape"]
    reference_solution = model(spec, h=H_REF, refinement="graded").solve()
    spacings = (0.09, 0.08, 0.07, 0.06, 0.05, 0.04, 0.03)
    solutions = [model(spec, h=h, refinement="graded").solve() for h in spacings]
    print("Psi_D error on the graded L-shape (nt = 120, against graded h = 0.0125), sensors moved by (s, s)")
    print("     s " + "".join(f"{h:>10}" for h in spacings))
    for shift in (0.0, 0.012, 0.025):
        sensors = [Sensor(Path.static([x + shift, y + shift])) for x, y in spec["sensors"]]
        truth = psi_d(fisher_information(reference_solution, sensors))
        print(f"{shift:6.3f} " + "".join(f"{psi_d(fisher_information(s, sensors)) - truth:+10.1e}" for s in solutions))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--alignment", action="store_true")
    args = parser.parse_args()
    if args.alignment:
        alignment()
        return 0
    criteria = default_registry().criteria()
    tolerances = TOLERANCES[:2] if args.quick else TOLERANCES
    print(f"# bench_fem_tolerance -- {time.strftime('%Y-%m-%d %H:%M')}, python {platform.python_version()}, "
          f"{os.cpu_count()} cpus, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, load average "
          f"{os.getloadavg()[0]:.1f}")
    for name, spec in DOMAINS.items():
        sensors = [Sensor(Path.static(p)) for p in spec["sensors"]]
        print(f"\n== {name}: sensors at {spec['sensors']}")
        star = reference(spec, sensors, 2 * H_REF if args.quick else H_REF)
        print("refinement      tol   wall_s   cpu_s     dofs    nt rounds    est_rel   true_rel      est_D     true_D  met")
        tolerance_rows(spec, sensors, star, tolerances, criteria)
        print("uniform h, given: the estimate against the truth; cost = its CPU time / the mesh, solve and FIM's")
        print("       h     dofs  solve_s   cost  p_obs p_used    est_rel   true_rel      est_D     true_D")
        fixed_rows(spec, sensors, star, criteria)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
