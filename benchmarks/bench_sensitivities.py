"""One `Diffusion2D.solve` against its previous stepping, its floor, and finite differences.

    python benchmarks/bench_sensitivities.py [--quick] [--repeats N] [--nx NX --nt NT] [--profile]

Part 1, the solve itself. "solve": `Diffusion2D.solve` as it is, one 4-column LU
solve per step ([y^{k+1}, g^k] together, the sensitivities one step behind),
MMD_AT_PLUS_A ordering, the spline fit as two batched products. "previous": the
stepping it replaced, kept here as `previous_solve`: COLAMD ordering (SuperLU's
default), per step a 1-column solve for the state and then a 3-column solve for
the sensitivities, explicit products with I + dt/2 A, and the spline fit by
`oed.core.spline.fit_coefficients` plus a moveaxis copy. Both yield the same fields
(checked here to 1e-12 relative) and the same spline coefficients. "floor": one
factorization + nt 4-column triangular solve pairs (L then U) with the solve's
LU, nothing else. The time split times each part of the solve on its own.

Part 2, exact sensitivities vs finite differences. "exact": one
`Diffusion2D.solve`, which steps the state and the 3 sensitivity equations
together, sharing the one LU factorization of I - dt/2 A(theta).

"FD": what a user would write by hand without sensitivities: a plain state-only
Crank-Nicolson solver of the same discretization (the operators of
`model.operators()`, the model's own source term), run once per perturbed theta,
each run factorizing its own I - dt/2 A(theta') (with the model's ordering):
  central  g_i = (y(theta + d_i e_i) - y(theta - d_i e_i)) / (2 d_i), 1 + 2*3 = 7 solves
  forward  g_i = (y(theta + d_i e_i) - y(theta)) / d_i,               1 + 3   = 4 solves
with d_i = eps^(1/3) max(|theta_i|, 1) (central) and eps^(1/2) max(|theta_i|, 1)
(forward). The baseline is not handicapped: the source is evaluated once per
time step and shared by all its solves.

Both paths end in the same post-processing (cubic-spline fit of the fields and
the FIM quadrature of `oed.core.fim.fisher_information`), so "time to FIM" compares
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
import cProfile
import datetime
import gc
import io
import os
import platform
import pstats
import sys
import time
import tracemalloc

import numpy as np
import scipy
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from oed.core import spline
from oed.core.fim import fisher_information
from oed.core.fleet import Path, Sensor
from oed_diffusion.model import DEFAULT_NT, DEFAULT_NX, Diffusion2D, DiffusionSolution
from oed_diffusion.stepping import PERMC_SPEC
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
    lu = splu((eye - dt / 2 * a).tocsc(), permc_spec=PERMC_SPEC)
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
    """Interior fields (nt+1, m+1, n*n) as a solution, padded in the (time, x1, x2, field) layout of the solve."""
    n, nt1, m1 = model.nx, fields.shape[0], fields.shape[1]
    full = np.zeros((nt1, n + 2, n + 2, m1))
    full[:, 1:-1, 1:-1, :] = np.moveaxis(fields.reshape(nt1, m1, n, n), 1, 3)
    return DiffusionSolution(times, np.moveaxis(full, 3, 1), theta, model.parameter_names, None)


# -- the previous stepping of Diffusion2D.solve (the baseline of part 1) -----------

def previous_solve(model: Diffusion2D, theta, horizon: float = HORIZON) -> tuple[np.ndarray, np.ndarray]:
    """The solve as it was: node fields (nt+1, m+1, n+2, n+2) and spline coefficients (nt+1, n+4, n+4, m+1)."""
    n, nt = model.nx, model.nt
    dt = horizon / nt
    ops = model.operators()
    a = sum(t * op for t, op in zip(theta, ops))
    eye = sp.identity(n * n, format="csc")
    lu = splu((eye - dt / 2 * a).tocsc())
    explicit = (eye + dt / 2 * a).tocsr()
    x1, x2 = np.meshgrid(model.nodes[1:-1], model.nodes[1:-1], indexing="ij")
    x1, x2 = x1.ravel(), x2.ravel()
    times = np.linspace(0.0, horizon, nt + 1)
    m = len(theta)
    fields = np.zeros((nt + 1, m + 1, n * n))
    f_old = model._source(0.0, (), x1, x2)
    for k in range(nt):
        f_new = model._source(times[k + 1], (), x1, x2)
        y_old, g_old = fields[k, 0], fields[k, 1:]
        y_new = lu.solve(explicit @ y_old + dt / 2 * (f_old + f_new))
        y_sum = y_old + y_new
        rhs = (explicit @ g_old.T) + dt / 2 * np.column_stack([op @ y_sum for op in ops])
        fields[k + 1, 0] = y_new
        fields[k + 1, 1:] = lu.solve(rhs).T
        f_old = f_new
    full = np.zeros((nt + 1, m + 1, n + 2, n + 2))
    full[:, :, 1:-1, 1:-1] = fields.reshape(nt + 1, m + 1, n, n)
    return full, np.ascontiguousarray(np.moveaxis(spline.fit_coefficients(full, (2, 3)), 1, 3))


def cn_matrix(model: Diffusion2D, theta) -> sp.csc_matrix:
    a = sum(t * op for t, op in zip(theta, model.operators()))
    return (sp.identity(model.nx**2, format="csc") - HORIZON / model.nt / 2 * a).tocsc()


def solve_parts(model: Diffusion2D, repeats: int) -> dict[str, float]:
    """Best-of times of the parts of one solve and of the previous one, each on its own."""
    n, nt, m1 = model.nx, model.nt, len(THETA) + 1
    matrix = cn_matrix(model, THETA)
    rhs = np.asfortranarray(np.random.default_rng(0).standard_normal((n * n, m1)))
    lu, lu_previous = splu(matrix, permc_spec=PERMC_SPEC), splu(matrix)
    x1, x2 = np.meshgrid(model.nodes[1:-1], model.nodes[1:-1], indexing="ij")
    x1, x2 = x1.ravel(), x2.ravel()
    times = np.linspace(0.0, HORIZON, nt + 1)
    solution = model.solve(THETA, HORIZON)
    fields = solution.node_fields
    previous_layout = np.ascontiguousarray(fields)  # the previous solve's fields were (time, field, x1, x2)
    parts = {
        "factorization": lambda: splu(matrix, permc_spec=PERMC_SPEC),
        "triangular solves": lambda: [lu.solve(rhs) for _ in range(nt)],
        "source": lambda: [model._source(t, (), x1, x2) for t in times],
        "spline fit": lambda: DiffusionSolution(solution.times, fields, THETA, model.parameter_names, None),
        "previous factorization": lambda: splu(matrix),
        "previous triangular solves": lambda: [(lu_previous.solve(rhs[:, 0]), lu_previous.solve(rhs[:, 1:]))
                                               for _ in range(nt)],
        "previous spline fit": lambda: np.ascontiguousarray(np.moveaxis(spline.fit_coefficients(
            previous_layout, (2, 3)), 1, 3)),
    }
    best = {name: np.inf for name in parts}
    for _ in range(repeats):
        for name, fn in parts.items():
            best[name] = min(best[name], best_of(fn, 1))
    return best


def profile_solve(model: Diffusion2D, lines: int = 12) -> str:
    profiler = cProfile.Profile()
    profiler.enable()
    model.solve(THETA, HORIZON)
    profiler.disable()
    out = io.StringIO()
    pstats.Stats(profiler, stream=out).strip_dirs().sort_stats("tottime").print_stats(lines)
    return out.getvalue()


def report_solve(model: Diffusion2D, repeats: int, profile: bool) -> None:
    """Part 1: the solve against its previous stepping, its floor, and its time split."""
    solution = model.solve(THETA, HORIZON)
    previous_fields, previous_coef = previous_solve(model, THETA)
    scale = np.abs(previous_fields).max(axis=(0, 2, 3))
    field_diff = np.max(np.abs(solution.node_fields - previous_fields).max(axis=(0, 2, 3)) / scale)
    coef_diff = np.abs(solution._coef - previous_coef).max() / np.abs(previous_coef).max()
    times = {"solve": np.inf, "previous": np.inf}
    for _ in range(repeats):  # interleaved, so that background load hits both alike
        times["solve"] = min(times["solve"], best_of(lambda: model.solve(THETA, HORIZON), 1))
        times["previous"] = min(times["previous"], best_of(lambda: previous_solve(model, THETA), 1))
    parts = solve_parts(model, repeats)
    matrix = cn_matrix(model, THETA)
    nnz = {spec: (lambda lu: lu.L.nnz + lu.U.nnz)(splu(matrix, permc_spec=spec))
           for spec in ("COLAMD", "MMD_AT_PLUS_A", "MMD_ATA", "NATURAL")}
    nt = model.nt
    solve, previous = times["solve"], times["previous"]
    floor = parts["factorization"] + parts["triangular solves"]
    print("== part 1: Diffusion2D.solve (state + 3 sensitivities + spline fit)")
    print(f"same result: fields differ from the previous stepping by {field_diff:.1e} (max over fields of "
          f"max|diff| / max|field|), spline coefficients by {coef_diff:.1e}")
    print(f"{'':<44} {'seconds':>9} {'x floor':>8}")
    print(f"{'solve (now)':<44} {solve:9.4f} {solve / floor:8.2f}")
    print(f"{'previous stepping (COLAMD, 1+3 columns/step)':<44} {previous:9.4f} {previous / floor:8.2f}")
    print(f"{'floor: 1 factorization + nt 4-column solves':<44} {floor:9.4f} {1.0:8.2f}")
    print(f"speedup (previous / now) = {previous / solve:.2f}x; now / floor = {solve / floor:.2f}x")
    print()
    print(f"time split, each part timed on its own (nt = {nt} steps), best of {repeats}:")
    print(f"{'part':<26} {'now s':>8} {'% solve':>8} {'previous s':>11} {'% prev':>7}")
    rest_now = solve - parts["factorization"] - parts["triangular solves"] - parts["source"] - parts["spline fit"]
    rest_prev = (previous - parts["previous factorization"] - parts["previous triangular solves"] - parts["source"]
                 - parts["previous spline fit"])
    rows = [
        ("factorization (splu)", parts["factorization"], parts["previous factorization"]),
        ("triangular solves", parts["triangular solves"], parts["previous triangular solves"]),
        ("source F at the nodes", parts["source"], parts["source"]),
        ("spline fit (all fields)", parts["spline fit"], parts["previous spline fit"]),
        ("rest (RHS, products, copies)", rest_now, rest_prev),
    ]
    for label, now, prev in rows:
        print(f"{label:<26} {now:8.4f} {100 * now / solve:7.1f}% {prev:11.4f} {100 * prev / previous:6.1f}%")
    print("triangular solves: now nt x one 4-column solve (+1 column first, 3 columns last, not in the floor);")
    print("                   previous nt x (1-column + 3-column); spline fit: DiffusionSolution(...) now")
    print(f"LU nonzeros nnz(L) + nnz(U) by permc_spec: " + ", ".join(f"{k} {v}" for k, v in nnz.items())
          + f"  (the solve uses {PERMC_SPEC})")
    if profile:
        print()
        print("cProfile of one solve (sorted by own time):")
        print(profile_solve(model))
    print()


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
    parser.add_argument("--profile", action="store_true", help="also print a cProfile of one solve")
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

    model = Diffusion2D(nominal=THETA, forcing="wave", nx=args.nx, nt=args.nt)
    model.operators()  # assembled once, shared by every path below
    print()
    report_solve(model, repeats, args.profile)

    print("== part 2: exact sensitivities vs finite differences")
    start = time.perf_counter()
    ref = reference_fim(fine, coarse)
    print(f"# reference FIM: Richardson (order 2) of nx={coarse[0]}/nt={coarse[1]} and nx={fine[0]}/nt={fine[1]} "
          f"({time.perf_counter() - start:.1f} s)")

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
    lu = splu((sp.identity(n * n, format="csc") - (HORIZON / args.nt) / 2 * a).tocsc(), permc_spec=PERMC_SPEC)
    lu_mb = (lu.L.nnz + lu.U.nnz) * 12 / 1e6  # float64 value + int32 index per nonzero

    rows = [
        ("exact (Diffusion2D.solve)", "exact", "1 (+3 sens.)", 1, m_exact, None),
        ("FD central", "FD central", "7", 7, m_central, g_err_c),
        ("FD forward", "FD forward", "4", 4, m_forward, g_err_f),
        ("state only (no sensitivities)", "state only", "1", 1, None, None),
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
