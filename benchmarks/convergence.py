"""Grid convergence of the Fisher information matrix of `Diffusion2D`.

    python benchmarks/convergence.py [--quick]

For each configuration (the paper's settings, see CONFIGS) the FIM M is computed
on a sequence of grids nx = 10 .. 160 with nt = 2 nx, plus nt = nx and nt = 4 nx at
a few nx to see whether the space or the time error dominates. The reference M*
is the Richardson extrapolation of the two finest grids assuming order 2,
M* = M_f + (M_f - M_c) / (r^2 - 1), r = h_c / h_f, entry by entry (and likewise
for the D criterion value).

Columns:
  solve_s   wall time of one `Diffusion2D.solve` (state + 3 exact sensitivities,
            spline fit included; best of 3 when it is below 1 s)
  err_M     max_ij |M_ij - M*_ij| / max(|M*_ij|, 1e-3 max|M*|)
  err_D     |D - D*| with D = -log det M
  p_M, p_D  observed order between this grid and the previous one,
            log(err_prev / err) / log(h_prev / h); it is 2 by construction for
            the finest pair (marked *), since M* was extrapolated from it
  p3_M, p3_D  observed order from this and the two previous grids without any
            reference, solving |d1| / |d2| = (h1^p - h2^p) / (h2^p - h3^p) for
            successive differences d1 = M1 - M2, d2 = M2 - M3 (max over entries
            of the scaled |d|; signed for D, 'osc' if the differences alternate)

Set OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 for reproducible timings.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import sys
import time

import numpy as np
import scipy
from scipy.optimize import brentq

from oed.core.fim import fisher_information
from oed.core.fleet import Path, Sensor
from oed_diffusion.model import GaussianSource
from oed_diffusion.model import DEFAULT_NT, DEFAULT_NX, Diffusion2D

TOLERANCE = 0.005  # 0.5 %
FLOOR = 1e-3  # entries below FLOOR * max|M*| are measured relative to FLOOR * max|M*|

# One solve per distinct (theta, forcing, actuators); several FIMs share it.
SOLVES = {
    "wave": dict(nominal=(0.1, 0.6, 0.8), forcing="wave", actuators=()),
    "table1": dict(
        nominal=(0.1, -0.05, 0.2),
        forcing="none",
        actuators=(GaussianSource(Path.waypoints([[0.3, 0.7], [0.7, 0.3]], 0.0, 1.0)),),
    ),
}

CONFIGS = {
    "a-static": (
        "Fig. 2 setting, 3 static sensors (0.1,0.1),(0.1,0.5),(0.1,0.9); theta=(0.1,0.6,0.8), wave",
        "wave",
        [Sensor(Path.static(p)) for p in ([0.1, 0.1], [0.1, 0.5], [0.1, 0.9])],
    ),
    "a-moving": (
        "Fig. 2 setting, 1 sensor moving with the wave (0.1,0.5)->(0.9,0.5), t in [0,1]",
        "wave",
        [Sensor(Path.waypoints([[0.1, 0.5], [0.9, 0.5]], 0.0, 1.0))],
    ),
    "b-table1": (
        "Table-1 setting: theta=(0.1,-0.05,0.2), no wave, actuator (0.3,0.7)->(0.7,0.3); "
        "sensors (0.1,0.2)->(0.6,0.7) and static (0.5,0.5)",
        "table1",
        [Sensor(Path.waypoints([[0.1, 0.2], [0.6, 0.7]], 0.0, 1.0)), Sensor(Path.static([0.5, 0.5]))],
    ),
    "c-centre": (
        "1 static sensor at the centre (0.5,0.5); theta=(0.1,0.6,0.8), wave",
        "wave",
        [Sensor(Path.static([0.5, 0.5]))],
    ),
}


def d_criterion(fim: np.ndarray) -> float:
    sign, logdet = np.linalg.slogdet(fim)
    return -logdet if sign > 0 else math.inf


def solve_all(nx: int, nt: int) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """Solve every SOLVES entry on one grid; return solve seconds and the FIMs of CONFIGS."""
    seconds, fims = {}, {}
    for key, spec in SOLVES.items():
        best, solution = math.inf, None
        for attempt in range(3):
            model = Diffusion2D(nominal=spec["nominal"], forcing=spec["forcing"], nx=nx, nt=nt)
            start = time.perf_counter()
            solution = model.solve(horizon=1.0, actuators=spec["actuators"])
            best = min(best, time.perf_counter() - start)
            if best > 1.0:
                break
        seconds[key] = best
        for name, (_, solve_key, sensors) in CONFIGS.items():
            if solve_key == key:
                fims[name] = fisher_information(solution, sensors)
        del solution
    return seconds, fims


def richardson(fine, coarse, r: float, order: float = 2.0):
    return fine + (fine - coarse) / (r**order - 1.0)


def scaled_error(m: np.ndarray, ref: np.ndarray) -> float:
    scale = np.maximum(np.abs(ref), FLOOR * np.abs(ref).max())
    return float(np.max(np.abs(m - ref) / scale))


def three_grid_order(r12: float, h: tuple[float, float, float]) -> float:
    """p with r12 = (h1^p - h2^p) / (h2^p - h3^p); nan if none in (0.05, 12)."""
    if not np.isfinite(r12) or r12 <= 0:
        return math.nan

    def f(p):
        return (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p) - r12

    lo, hi = 0.05, 12.0
    if f(lo) * f(hi) > 0:
        return math.nan
    return brentq(f, lo, hi)


def fmt_order(p, exact=False) -> str:
    if p is None:
        return "-"
    if isinstance(p, str):
        return p
    if not np.isfinite(p):
        return "n/a"
    return f"{p:.2f}" + ("*" if exact else "")


def report_configuration(name, description, solve_key, results, main_runs, variant_nx, candidate_runs, h, r, r_t):
    """One configuration's tables (the nt = 2 nx sequence with its observed orders, then space against time at
    fixed nx) against its Richardson reference: (errors, passes) per run."""
    m_f, m_c = results[main_runs[-1]][1][name], results[main_runs[-2]][1][name]
    ref = richardson(m_f, m_c, r)
    ref_d = richardson(d_criterion(m_f), d_criterion(m_c), r)
    # How much M* depends on its own assumptions: the dt ratio instead of the
    # h ratio, and the next-coarser pair of grids.
    alt_ratio = scaled_error(richardson(m_f, m_c, r_t), ref)
    m_cc = results[main_runs[-3]][1][name]
    alt_pair = scaled_error(richardson(m_c, m_cc, h[main_runs[-3]] / h[main_runs[-2]]), ref)

    print()
    print(f"== {name}: {description}")
    with np.printoptions(precision=6, suppress=False, linewidth=150):
        print(f"   M* = {np.array2string(ref, prefix='        ')}")
    print(f"   D* = -log det M* = {ref_d:.6f};  M* uncertainty: {alt_ratio:.1e} (dt ratio for r), "
          f"{alt_pair:.1e} (extrapolated from nx={main_runs[-3][0]}/{main_runs[-2][0]} instead)")
    header = f"   {'nx':>4} {'nt':>4} {'solve_s':>8} {'err_M':>9} {'err_D':>9} {'p_M':>6} {'p_D':>6} {'p3_M':>6} {'p3_D':>6}  {'<=0.5%':>6}"
    print(header)
    errors, passes = {}, {}
    prev = None
    for k, run in enumerate(main_runs):
        seconds, fims = results[run]
        m = fims[name]
        e_m, e_d = scaled_error(m, ref), abs(d_criterion(m) - ref_d)
        errors[run], passes[run] = e_m, e_m <= TOLERANCE
        p_m = p_d = p3_m = p3_d = None
        if prev is not None:
            last = k == len(main_runs) - 1
            ratio = math.log(h[prev[0]] / h[run])  # prev[0] is the previous run
            p_m = math.log(prev[1] / e_m) / ratio if e_m > 0 and prev[1] > 0 else math.nan
            p_d = math.log(prev[2] / e_d) / ratio if e_d > 0 and prev[2] > 0 else math.nan
            p_m, p_d = (p_m, last), (p_d, last)
        if k >= 2:
            r0, r1, r2 = main_runs[k - 2], main_runs[k - 1], run
            m0, m1 = results[r0][1][name], results[r1][1][name]
            scale = np.maximum(np.abs(ref), FLOOR * np.abs(ref).max())
            d1 = np.max(np.abs(m0 - m1) / scale)
            d2 = np.max(np.abs(m1 - m) / scale)
            hh = (h[r0], h[r1], h[r2])
            p3_m = three_grid_order(d1 / d2, hh)
            dd1 = d_criterion(m0) - d_criterion(m1)
            dd2 = d_criterion(m1) - d_criterion(m)
            p3_d = "osc" if dd1 * dd2 < 0 else three_grid_order(dd1 / dd2, hh)
        print(f"   {run[0]:4d} {run[1]:4d} {seconds[solve_key]:8.3f} {e_m:9.2e} {e_d:9.2e} "
              f"{fmt_order(*p_m) if p_m else '-':>6} {fmt_order(*p_d) if p_d else '-':>6} "
              f"{fmt_order(p3_m):>6} {fmt_order(p3_d):>6}  {'yes' if e_m <= TOLERANCE else 'no':>6}")
        prev = (run, e_m, e_d)
    print("   space vs time at fixed nx: nt = nx / 2nx / 4nx, and nt=inf = Richardson in dt from 2nx, 4nx")
    print("   (err_M at nt=inf is the space error alone; t-part = err_M of M(nx, nt) against M(nx, inf))")
    print(f"   {'nx':>4} {'nt':>4} {'solve_s':>8} {'err_M':>9} {'err_D':>9} {'t-part':>9}  {'<=0.5%':>6}")
    for nx in variant_nx:
        m_space = richardson(results[(nx, 4 * nx)][1][name], results[(nx, 2 * nx)][1][name], 2.0)
        for run in [(nx, nx), (nx, 2 * nx), (nx, 4 * nx)]:
            seconds, fims = results[run]
            m = fims[name]
            e_m, e_d = scaled_error(m, ref), abs(d_criterion(m) - ref_d)
            e_t = float(np.max(np.abs(m - m_space) / np.maximum(np.abs(ref), FLOOR * np.abs(ref).max())))
            errors[run], passes[run] = e_m, e_m <= TOLERANCE
            print(f"   {run[0]:4d} {run[1]:4d} {seconds[solve_key]:8.3f} {e_m:9.2e} {e_d:9.2e} {e_t:9.2e}  "
                  f"{'yes' if e_m <= TOLERANCE else 'no':>6}")
        e_s = scaled_error(m_space, ref)
        print(f"   {nx:4d}  inf {'':>8} {e_s:9.2e} {abs(d_criterion(m_space) - ref_d):9.2e} {'':>9}  "
              f"{'yes' if e_s <= TOLERANCE else 'no':>6}")
    for run in candidate_runs:
        seconds, fims = results[run]
        m = fims[name]
        e_m, e_d = scaled_error(m, ref), abs(d_criterion(m) - ref_d)
        errors[run], passes[run] = e_m, e_m <= TOLERANCE
    return errors, passes


def summary(results, errors, passes, main_runs, candidate_runs) -> None:
    """Every configuration's error per grid, the coarsest grid within the tolerance, the default's verdict."""
    print()
    print(f"== Summary (tolerance {TOLERANCE:.1%} on every FIM entry, reference M* above)")
    print("   err_M per configuration; solve_s = one 'wave' + one 'table1' solve")
    print(f"   {'nx':>4} {'nt':>4} {'solve_s':>8}  " + " ".join(f"{name:>9}" for name in CONFIGS) + f"  {'worst':>9}  all")

    def summary_row(run):
        worst = max(errors[name][run] for name in CONFIGS)
        print(f"   {run[0]:4d} {run[1]:4d} {sum(results[run][0].values()):8.3f}  "
              + " ".join(f"{errors[name][run]:9.2e}" for name in CONFIGS)
              + f"  {worst:9.2e}  {'yes' if worst <= TOLERANCE else 'no'}")

    for run in main_runs:
        summary_row(run)
    if candidate_runs:
        print("   candidate defaults off the sequence:")
        for run in candidate_runs:
            summary_row(run)
    ok = [run for run in main_runs if all(passes[name][run] for name in CONFIGS)]
    # coarsest grid from which on every finer grid of the sequence passes too
    stable = None
    for k in range(len(main_runs)):
        if all(all(passes[name][run] for name in CONFIGS) for run in main_runs[k:]):
            stable = main_runs[k]
            break
    if ok:
        binding = max(CONFIGS, key=lambda name: errors[name][ok[0]])
        print(f"   coarsest grid (nt = 2 nx) with every configuration within {TOLERANCE:.1%}: "
              f"nx={ok[0][0]}, nt={ok[0][1]} (largest error {errors[binding][ok[0]]:.2e}, {binding})")
        if stable and stable != ok[0]:
            print(f"   (and every finer grid of the sequence passes from nx={stable[0]}, nt={stable[1]} on)")
    else:
        print(f"   no grid of the sequence has every configuration within {TOLERANCE:.1%}")
    if ok and ok[0] == main_runs[-1]:
        print("   (the finest grid passes only by construction of M*; refine further)")
    # h^2 scaling from the finest failing grid of the sequence, per configuration
    need = 0
    for name in CONFIGS:
        failing = [run for run in main_runs if not passes[name][run]]
        if failing:
            nx, _ = failing[-1]
            need = max(need, math.ceil((nx + 1) * math.sqrt(errors[name][failing[-1]] / TOLERANCE) - 1))
    if need:
        print(f"   estimate from err ~ h^2 at the finest failing grid: nx >= {need}, nt = 2 nx")

    default = (DEFAULT_NX, DEFAULT_NT)
    print()
    if default in results:
        verdict = {name: passes[name][default] for name in CONFIGS}
        print(f"   current default nx={DEFAULT_NX}, nt={DEFAULT_NT}: "
              + ", ".join(f"{name} {errors[name][default]:.2e} ({'ok' if v else 'FAILS'})" for name, v in verdict.items()))
        if all(verdict.values()):
            print(f"   -> the default meets {TOLERANCE:.1%} for every configuration")
        else:
            suggestion = f"nx={ok[0][0]}, nt={ok[0][1]}" if ok else "a finer grid than tested"
            print(f"   -> the default does NOT meet {TOLERANCE:.1%} for every configuration; "
                  f"coarsest tested grid that does: {suggestion}")
    else:
        print(f"   current default nx={DEFAULT_NX}, nt={DEFAULT_NT} is not among the grids run")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="few coarse grids (smoke test; errors are not converged)")
    args = parser.parse_args(argv)

    if args.quick:
        grids = [10, 20, 30, 40]
        variant_nx = [20]
    else:
        grids = [10, 20, 30, 40, 60, 80, 120, 160]
        variant_nx = [20, 40, 80]
    main_runs = [(nx, 2 * nx) for nx in grids]
    variant_runs = [(nx, nt) for nx in variant_nx for nt in (nx, 4 * nx)]
    # candidate defaults between the tested nx (not part of the sequence)
    candidate_runs = [] if args.quick else [(50, 50), (50, 100), (60, 60)]

    print(f"# oed FIM grid convergence, Diffusion2D -- {datetime.datetime.now().isoformat(timespec='seconds')}")
    print(f"# python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"{platform.machine()}, {os.cpu_count()} cpus, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"# command: python {' '.join(sys.argv)}")
    print("# h = 1/(nx+1), dt = 1/nt, horizon [0, 1]; sigma = 1 for every sensor")
    if args.quick:
        print("# --quick: smoke test; the reference comes from coarse grids, so the errors are only indicative")
    print()

    results: dict[tuple[int, int], tuple[dict, dict]] = {}
    for nx, nt in main_runs + variant_runs + candidate_runs:
        start = time.perf_counter()
        results[(nx, nt)] = solve_all(nx, nt)
        print(f"  solved nx={nx:4d} nt={nt:4d} in {time.perf_counter() - start:7.2f} s (all configurations)", flush=True)
    print()

    (nx_c, nt_c), (nx_f, nt_f) = main_runs[-2], main_runs[-1]
    h = {run: 1.0 / (run[0] + 1) for run in results}
    r = h[main_runs[-2]] / h[main_runs[-1]]
    r_t = nt_f / nt_c
    print(f"Reference M*: Richardson, order 2, from nx={nx_c}/nt={nt_c} and nx={nx_f}/nt={nt_f}, "
          f"r = h_c/h_f = {r:.4f} (dt ratio {r_t:.4f})")

    passes: dict[str, dict[tuple[int, int], bool]] = {}
    errors: dict[str, dict[tuple[int, int], float]] = {}
    for name, (description, solve_key, _) in CONFIGS.items():
        errors[name], passes[name] = report_configuration(name, description, solve_key, results, main_runs,
                                                          variant_nx, candidate_runs, h, r, r_t)
    summary(results, errors, passes, main_runs, candidate_runs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
