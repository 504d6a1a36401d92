"""The FEM model's cost per unknown, and its cost against the FD model at equal FIM error.

Setting: Fig. 2a's three static sensors (theta = 0.1, 0.6, 0.8, the wave; `a-static` of
benchmarks/convergence.py, the configuration with the largest error), nt = 120 for both models.
err_M is the worst relative FIM entry error against a reference: P2 on n = 48 with the time step
extrapolated from nt = 240/480 (benchmarks/fem_convergence.py shows it within 2e-4 of the FD
model's own converged value). Times are the best of 3 solves, measured in one run, so the ratios are
meaningful even on a loaded machine; the absolute seconds are not.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_fem.py [--memory | --room [CASE]]

--memory instead compares `FEMModel.memory_estimate` with the growth of the peak resident memory over
one solve, each in a fresh process (on a machine short of memory the peak can read low).

--room instead times the planner on the room case (cases/fem/room.toml, or CASE): `oed run`'s design
(every start, the high-fidelity re-checks), its wall time and the planner's stages, with the load average
before and after, since on a machine shared with other work the wall time says little without it.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from oed.core.fim import fisher_information
from oed.core.fleet import Path, Sensor
from oed_diffusion.model import Diffusion2D
from oed_fem.model import FEMModel

THETA = [0.1, 0.6, 0.8]
SENSORS = [Sensor(Path.static(p)) for p in ([0.1, 0.1], [0.1, 0.5], [0.1, 0.9])]


def timed(model):
    best, solution = np.inf, None
    for _ in range(3):
        start = time.perf_counter()
        solution = model.solve(THETA)
        best = min(best, time.perf_counter() - start)
    return best, fisher_information(solution, SENSORS)


def error(fim, ref):
    scale = np.maximum(np.abs(ref), 1e-3 * np.abs(ref).max())
    return float(np.max(np.abs(fim - ref) / scale))


MEMORY_SCRIPT = ("import resource; from oed_fem.model import FEMModel; m = FEMModel(element={!r}, n={}, nt={}); "
                 "e = m.memory_estimate().bytes; r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss; m.solve(); "
                 "print(e, (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - r) * 1024)")


def memory() -> None:
    import subprocess

    print("element    n    nt   estimate_MB   measured_MB")
    for element, n, nt in (("P2", 96, 10), ("P1", 160, 10), ("P2", 48, 200), ("P2", 24, 120)):
        out = subprocess.run([sys.executable, "-c", MEMORY_SCRIPT.format(element, n, nt)], capture_output=True,
                             text=True, check=True).stdout.split()
        print(f"{element:>7} {n:4d} {nt:5d}   {int(out[0]) / 1e6:11.1f}   {int(out[1]) / 1e6:11.1f}", flush=True)


def room(path: str) -> None:
    import os

    import oed

    case = oed.load_case(path)
    before = os.getloadavg()
    print(f"{path}: planner {case.design.planner.name}, load average {before[0]:.2f} {before[1]:.2f} "
          f"{before[2]:.2f} (1, 5, 15 min) on {os.cpu_count()} cores", flush=True)
    start = time.perf_counter()
    result = oed.optimize(case)
    wall = time.perf_counter() - start
    after = os.getloadavg()
    print(f"starts {len(result.starts)}, best: {result.status}, Psi_{result.criterion} {result.plan.value_hifi:.6g} "
          f"at high fidelity")
    print(f"planner wall time {wall:.1f} s; by stage (s): " + ", ".join(
        f"{k} {v:.1f}" for k, v in sorted(result.timings.items()) if isinstance(v, (int, float))))
    print(f"load average after {after[0]:.2f} {after[1]:.2f} {after[2]:.2f}", flush=True)


def main() -> int:
    if "--memory" in sys.argv[1:]:
        memory()
        return 0
    if "--room" in sys.argv[1:]:
        rest = sys.argv[sys.argv.index("--room") + 1:]
        room(rest[0] if rest else "cases/fem/room.toml")
        return 0
    coarse = fisher_information(FEMModel(n=48, nt=240).solve(THETA), SENSORS)
    fine = fisher_information(FEMModel(n=48, nt=480).solve(THETA), SENSORS)
    ref = fine + (fine - coarse) / 3
    rows = []
    print("model          unknowns  solve_s  us/unknown/step   err_M")
    for label, model, unknowns in (
            [(f"FD nx={nx}", Diffusion2D(nx=nx), nx * nx) for nx in (20, 30, 40, 60, 80)]
            + [(f"FEM P1 n={n}", FEMModel(element="P1", n=n), (n - 1) ** 2) for n in (32, 64, 96)]
            + [(f"FEM P2 n={n}", FEMModel(element="P2", n=n), (2 * n - 1) ** 2) for n in (8, 12, 16, 20, 24)]):
        seconds, fim = timed(model)
        err = error(fim, ref)
        rows.append((label, seconds, err))
        print(f"{label:<14} {unknowns:8d} {seconds:8.3f}  {1e6 * seconds / unknowns / 120:15.3f}   {err:.2e}", flush=True)
    print("\nat equal FIM error: for each FD grid, the cheapest FEM mesh at least as accurate")
    for label, seconds, err in rows:
        if not label.startswith("FD"):
            continue
        better = [(s, l, e) for l, s, e in rows if not l.startswith("FD") and e <= err]
        if better:
            s, l, e = min(better)
            print(f"  {label} (err {err:.2e}, {seconds:.3f} s): {l} (err {e:.2e}, {s:.3f} s), time ratio FEM/FD "
                  f"{s / seconds:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
