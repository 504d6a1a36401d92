"""Exact discrete sensitivities vs finite-difference sensitivities, side by side.

    python benchmarks/bench_sensitivities.py [--quick] [--repeats N] [--nx NX --nt NT]

"exact": one `Diffusion2D.solve`, which steps the state and the 3 sensitivity
equations together, sharing the one LU factorization of I - dt/2 A(theta).

"FD": what a user would write by hand without sensitivities: a plain state-only
Crank-Nicolson solver of the same discretization (the operators of
`model.operators()`, the model's own source term), run once per perturbed theta,
each run factorizing its own I - dt/2 A(theta'):
  central  g_i = (y(theta + d_i e_i) - y(theta - d_i e_i)) / (2 d_i), 1 + 2*3 = 7 solves
  forward  g_i = (y(theta + d_i e_i) - y(theta)) / d_i,               1 + 3   = 4 solves
with d_i = eps^(1/3) max(|theta_i|, 1) (central) and eps^(1/2) max(|theta_i|, 1)
(forward). The baseline is not handicapped: the source is evaluated once per
time step and shared by all its solves.

Both paths end in the same post-processing (cubic-spline fit of the fields and
the FIM quadrature of `oed.fim.fisher_information`), so "time to FIM" compares
what a user waits for; the solver-only times subtract the measured
post-processing. The operators are assembled once, outside all timings.

Case: Fig. 2a at its initial positions, theta = (0.1, 0.6, 0.8), wave forcing,
3 static sensors (0.1,0.1), (0.1,0.5), (0.1,0.9), sigma = 1, t in [0, 1].
FIM errors are against a reference: the order-2 Richardson extrapolation of
exact-sensitivity FIMs at nx=120/nt=240 and nx=160/nt=320 (benchmarks/convergence.py).

Memory: tracemalloc peak of one run of each path (Python and NumPy allocations;
SuperLU's factors live in C memory that tracemalloc does not see, so their size
is printed separately from nnz(L) + nnz(U)).

Set OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 for reproducible timings.
"""

from __future__ import annotations

import argparse
import datetime
import gc
import os
import platform
import sys
import time
import tracemalloc

import numpy as np
import scipy
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from oed.fim import fisher_information
from oed.fleet import Path, Sensor
from oed_diffusion.model import DEFAULT_NT, DEFAULT_NX, Diffusion2D, DiffusionSolution
from timing import best_of  # benchmarks/timing.py: the script's folder is on sys.path

THETA = np.array([0.1, 0.6, 0.8])
SENSORS = [Sensor(Path.static(p)) for p in ([0.1, 0.1], [0.1, 0.5], [0.1, 0.9])]
HORIZON = 1.0
FLOOR = 1e-3


# -- the hand-written baseline -------------------------------------------------

def forcing_history(model: Diffusion2D, times: np.ndarray) -> np.ndarray:
    """The model's source at the interior nodes at every time node, (nt+1, n*n)."""
    x1, x2 = np.meshgrid(model.nodes[1:-1], model.nodes[1:-1], indexing="ij")
    x1, x2 = x1.ravel(), x2.ravel()
    return np.array([model._source(t, (), x1, x2) for t in times])


def solve_state(ops, theta, forcing: np.ndarray, dt: float) -> np.ndarray:
    """Crank-Nicolson for y' = A(theta) y + F, y(0) = 0: the state at every time node."""
    a = sum(t * op for t, op in zip(theta, ops))
    eye = sp.identity(a.shape[0], format="csc")
    lu = splu((eye - dt / 2 * a).tocsc())
    explicit = (eye + dt / 2 * a).tocsr()
    y = np.zeros_like(forcing)
    for k in range(forcing.shape[0] - 1):
        y[k + 1] = lu.solve(explicit @ y[k] + dt / 2 * (forcing[k] + forcing[k + 1]))
    return y


def fd_fields(model: Diffusion2D, theta: np.ndarray, scheme: str) -> tuple[np.ndarray, np.ndarray]:
    """[y, g_1..g_m] at the interior nodes by finite differences: (nt+1, m+1, n*n), and times."""
    times = np.linspace(0.0, HORIZON, model.nt + 1)
    dt = HORIZON / model.nt
    ops = model.operators()
    forcing = forcing_history(model, times)
    m = len(theta)
    fields = np.empty((model.nt + 1, m + 1, model.nx**2))
    fields[:, 0] = solve_state(ops, theta, forcing, dt)
    eps = np.finfo(float).eps
    for i in range(m):
        e = np.zeros(m)
        if scheme == "central":
            d = eps ** (1 / 3) * max(abs(theta[i]), 1.0)
            e[i] = d
            fields[:, i + 1] = (solve_state(ops, theta + e, forcing, dt) - solve_state(ops, theta - e, forcing, dt)) / (2 * d)
        else:
            d = eps**0.5 * max(abs(theta[i]), 1.0)
            e[i] = d
            fields[:, i + 1] = (solve_state(ops, theta + e, forcing, dt) - fields[:, 0]) / d
    return fields, times


def to_solution(model: Diffusion2D, fields: np.ndarray, times: np.ndarray, theta) -> DiffusionSolution:
    n, nt1, m1 = model.nx, fields.shape[0], fields.shape[1]
    full = np.zeros((nt1, m1, n + 2, n + 2))
    full[:, :, 1:-1, 1:-1] = fields.reshape(nt1, m1, n, n)
    return DiffusionSolution(times, full, theta, model.parameter_names, None)


# -- the measured paths -----------------------------------------------------------

def run_exact(model):
    return fisher_information(model.solve(THETA, HORIZON), SENSORS)


def run_fd(model, scheme):
    fields, times = fd_fields(model, THETA, scheme)
    return fisher_information(to_solution(model, fields, times, THETA), SENSORS)


def run_state_only(model):
    times = np.linspace(0.0, HORIZON, model.nt + 1)
    return solve_state(model.operators(), THETA, forcing_history(model, times), HORIZON / model.nt)


def peak_mb(fn) -> float:
    gc.collect()
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()


def scaled_error(m, ref) -> float:
    return float(np.max(np.abs(m - ref) / np.maximum(np.abs(ref), FLOOR * np.abs(ref).max())))


def reference_fim(fine: tuple[int, int], coarse: tuple[int, int] | None) -> np.ndarray:
    m_f = run_exact(Diffusion2D(nominal=THETA, forcing="wave", nx=fine[0], nt=fine[1]))
    if coarse is None:
        return m_f
    m_c = run_exact(Diffusion2D(nominal=THETA, forcing="wave", nx=coarse[0], nt=coarse[1]))
    r = (fine[0] + 1) / (coarse[0] + 1)  # h_coarse / h_fine, h = 1/(nx+1)
    return m_f + (m_f - m_c) / (r**2 - 1)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--nx", type=int, default=DEFAULT_NX)
    parser.add_argument("--nt", type=int, default=DEFAULT_NT)
    parser.add_argument("--repeats", type=int, default=5, help="best of N wall times (default 5)")
    parser.add_argument("--quick", action="store_true", help="smoke test: 2 repeats, reference from nx=60/80")
    args = parser.parse_args(argv)
    repeats = 2 if args.quick else args.repeats
    fine, coarse = ((80, 160), (60, 120)) if args.quick else ((160, 320), (120, 240))

    print(f"# oed sensitivity benchmark -- {datetime.datetime.now().isoformat(timespec='seconds')}")
    print(f"# python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, {platform.machine()}, "
          f"{os.cpu_count()} cpus, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"# command: python {' '.join(sys.argv)}")
    print(f"# case: Fig. 2a static sensors, theta={THETA.tolist()}, wave; grid nx={args.nx}, nt={args.nt}; "
          f"best of {repeats}")

    start = time.perf_counter()
    ref = reference_fim(fine, coarse)
    print(f"# reference FIM: Richardson (order 2) of nx={coarse[0]}/nt={coarse[1]} and nx={fine[0]}/nt={fine[1]} "
          f"({time.perf_counter() - start:.1f} s)")

    model = Diffusion2D(nominal=THETA, forcing="wave", nx=args.nx, nt=args.nt)
    model.operators()  # assembled once, shared by every path below

    # accuracy: one run of each
    m_exact = run_exact(model)
    m_central = run_fd(model, "central")
    m_forward = run_fd(model, "forward")
    sol = model.solve(THETA, HORIZON)
    g_exact = sol.node_fields[:, 1:]
    g_scale = np.abs(g_exact).max()
    fields_c, _ = fd_fields(model, THETA, "central")
    fields_f, _ = fd_fields(model, THETA, "forward")
    n = args.nx
    inner = (slice(None), slice(None), slice(1, -1), slice(1, -1))
    g_err_c = np.abs(fields_c[:, 1:] - g_exact[inner].reshape(fields_c[:, 1:].shape)).max() / g_scale
    g_err_f = np.abs(fields_f[:, 1:] - g_exact[inner].reshape(fields_f[:, 1:].shape)).max() / g_scale

    # post-processing shared by both paths (spline fit + FIM quadrature)
    fields_exact = np.concatenate([sol.node_fields[:, :1], g_exact], axis=1)[inner].reshape(args.nt + 1, 4, n * n)
    t_post = best_of(lambda: fisher_information(to_solution(model, fields_exact, sol.times, THETA), SENSORS), repeats)
    del sol, fields_c, fields_f, fields_exact, g_exact

    # timings, interleaved so that background load hits every path alike
    paths = {
        "exact": lambda: run_exact(model),
        "FD central": lambda: run_fd(model, "central"),
        "FD forward": lambda: run_fd(model, "forward"),
        "state only": lambda: run_state_only(model),
    }
    times = {name: np.inf for name in paths}
    for _ in range(repeats):
        for name, fn in paths.items():
            times[name] = min(times[name], best_of(fn, 1))
    peaks = {name: peak_mb(fn) for name, fn in paths.items()}
    a = sum(t * op for t, op in zip(THETA, model.operators()))
    lu = splu((sp.identity(n * n, format="csc") - (HORIZON / args.nt) / 2 * a).tocsc())
    lu_mb = (lu.L.nnz + lu.U.nnz) * 12 / 1e6  # float64 value + int32 index per nonzero

    rows = [
        ("exact (Diffusion2D.solve)", "exact", "1 (+3 sens.)", 1, m_exact, None),
        ("FD central", "FD central", "7", 7, m_central, g_err_c),
        ("FD forward", "FD forward", "4", 4, m_forward, g_err_f),
        ("state only (no sens., floor)", "state only", "1", 1, None, None),
    ]
    print()
    print(f"{'method':<30} {'solves':>12} {'LUs':>4} {'to FIM s':>9} {'solver s':>9} {'peak MB':>8} "
          f"{'FIM err':>9} {'vs exact':>9} {'g vs exact':>10}")
    for label, key, solves, lus, fim, g_err in rows:
        t = times[key]
        solver = t - t_post if fim is not None else t
        to_fim = f"{t:9.4f}" if fim is not None else f"{'-':>9}"
        err = f"{scaled_error(fim, ref):9.2e}" if fim is not None else f"{'-':>9}"
        diff = f"{scaled_error(fim, m_exact):9.1e}" if fim is not None and key != "exact" else f"{'-':>9}"
        gerr = f"{g_err:10.1e}" if g_err is not None else f"{'-':>10}"
        print(f"{label:<30} {solves:>12} {lus:>4} {to_fim} {solver:9.4f} {peaks[key]:8.1f} {err} {diff} {gerr}")
    print(f"{'shared post-processing':<30} {'':>12} {'':>4} {t_post:9.4f} {'':>9} "
          f"   (spline fit + FIM quadrature, in 'to FIM')")
    print(f"SuperLU factors per factorization (outside tracemalloc): {lu_mb:.2f} MB "
          f"(nnz L+U = {lu.L.nnz + lu.U.nnz})")
    print("columns: 'to FIM s' best-of wall time to the FIM; 'solver s' = that minus the shared post-processing;")
    print("         'FIM err' max_ij |M - M_ref| / max(|M_ref_ij|, 1e-3 max|M_ref|); 'vs exact' the same against the")
    print("         exact-sensitivity FIM on this grid; 'g vs exact' max |g_FD - g_exact| / max |g_exact| at the nodes")
    print()
    ex = times["exact"]
    print(f"speedup (FD central / exact) = {times['FD central'] / ex:.1f}x   "
          f"(solver only: {(times['FD central'] - t_post) / (ex - t_post):.1f}x)")
    print(f"speedup (FD forward / exact) = {times['FD forward'] / ex:.1f}x   "
          f"(solver only: {(times['FD forward'] - t_post) / (ex - t_post):.1f}x)")
    print(f"exact solver / state-only solve = {(ex - t_post) / times['state only']:.2f}x "
          f"(cost of the 3 sensitivities on top of the state)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
