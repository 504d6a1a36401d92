"""Mesh convergence of the FEM model's FIM in the paper's settings, and the cross-check with the FD model.

The configurations are benchmarks/convergence.py's (Fig. 2 static and moving sensors, the Table 1 setting
with a Gaussian actuator, one centre sensor). For each mesh (P1 or P2 on n x n squares cut in two) at
nt = 120 (the FD default's time step), err_M is the worst relative FIM entry error against a reference
M* (the same floor as for FD: entries below 1e-3 max|M*| are measured against that floor).

M* (FEM): P2 on n = N_REF with the time step extrapolated, M* = M(dt/2) + (M(dt/2) - M(dt)) / 3 (Crank-
Nicolson is second order in dt; the P2 space error at N_REF is below 1e-6, which the printed change
from n = N_REF / 1.5 bounds). M* (FD): Richardson of nx = 120/160 as docs/convergence.md. The two
references are independent discretizations of the same PDE: their distance bounds both.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/fem_convergence.py [--quick] [--mms]

--mms prints the manufactured-solution errors instead (y = t sin(pi x1) sin(pi x2) with kappa linear,
wind (0.3, -0.2), reaction 0.5; Crank-Nicolson is exact for y linear in t, so the L2 error at t = 1 is the
space error) and their observed orders.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from convergence import CONFIGS, SOLVES, d_criterion, richardson, scaled_error  # noqa: E402

from oed.core.fim import fisher_information  # noqa: E402
from oed_diffusion.model import Diffusion2D  # noqa: E402
from oed_fem.model import FEMModel, GaussianSource  # noqa: E402

N_REF = 64
TOLERANCE = 0.005


def fem_fims(element: str, n: int, nt: int) -> tuple[float, dict]:
    seconds, fims = 0.0, {}
    for key, spec in SOLVES.items():
        model = FEMModel(element=element, n=n, nt=nt, nominal=list(spec["nominal"]), forcing=spec["forcing"])
        actuators = tuple(GaussianSource(a.path) for a in spec["actuators"])
        start = time.perf_counter()
        solution = model.solve(horizon=1.0, actuators=actuators)
        seconds += time.perf_counter() - start
        for name, (_, solve_key, sensors) in CONFIGS.items():
            if solve_key == key:
                fims[name] = fisher_information(solution, sensors)
    return seconds, fims


def fd_fims(nx: int, nt: int) -> tuple[float, dict]:
    seconds, fims = 0.0, {}
    for key, spec in SOLVES.items():
        model = Diffusion2D(nominal=spec["nominal"], forcing=spec["forcing"], nx=nx, nt=nt)
        start = time.perf_counter()
        solution = model.solve(horizon=1.0, actuators=spec["actuators"])
        seconds += time.perf_counter() - start
        for name, (_, solve_key, sensors) in CONFIGS.items():
            if solve_key == key:
                fims[name] = fisher_information(solution, sensors)
    return seconds, fims


def manufactured_errors() -> None:
    from skfem import Basis, ElementTriP1

    theta, wind, reaction, pi = (0.1, 0.6, 0.8), (0.3, -0.2), 0.5, np.pi

    def forcing(x1, x2, t):
        u = np.sin(pi * x1) * np.sin(pi * x2)
        u1, u2 = pi * np.cos(pi * x1) * np.sin(pi * x2), pi * np.sin(pi * x1) * np.cos(pi * x2)
        kappa = theta[0] + theta[1] * x1 + theta[2] * x2
        return u + t * (wind[0] * u1 + wind[1] * u2 - (kappa * (-2 * pi**2 * u) + theta[1] * u1 + theta[2] * u2)
                        + reaction * u)

    print("element    n   dofs   L2 error   order")
    for element, sizes in (("P1", (8, 16, 32, 64)), ("P2", (4, 8, 16, 32))):
        previous = None
        for n in sizes:
            model = FEMModel(element=element, n=n, nt=20, nominal=list(theta), forcing=forcing, wind=list(wind),
                             reaction=reaction)
            solution = model.solve()
            x = model.assembled().xq.T
            weights = Basis(model.mesh.mesh, ElementTriP1(), intorder=6).dx.ravel()
            exact = np.sin(pi * x[:, 0]) * np.sin(pi * x[:, 1])
            error = np.sqrt(weights @ (solution.evaluate(x, np.ones(len(x))).y - exact) ** 2)
            order = "" if previous is None else f"{np.log2(previous / error):.2f}"
            print(f"{element:>7} {n:4d} {model.n_dofs:6d}  {error:9.3e}   {order}", flush=True)
            previous = error


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="coarser reference (n = 32), no FD reference")
    parser.add_argument("--mms", action="store_true", help="the manufactured solution's errors and orders")
    args = parser.parse_args(argv)
    if args.mms:
        manufactured_errors()
        return 0
    n_ref = 32 if args.quick else N_REF
    print(f"# reference: P2, n = {n_ref}, nt = 240 and 480, extrapolated in dt", flush=True)
    _, coarse = fem_fims("P2", n_ref, 240)
    _, fine = fem_fims("P2", n_ref, 480)
    ref = {name: richardson(fine[name], coarse[name], 2.0) for name in CONFIGS}
    _, lower = fem_fims("P2", int(n_ref / 1.5), 480)
    print("# P2 space change n = %d -> %d at nt = 480 (bounds the reference's space error): %s" % (
        int(n_ref / 1.5), n_ref, "  ".join(f"{k} {scaled_error(lower[k], fine[k]):.1e}" for k in CONFIGS)))
    if not args.quick:
        _, fd_c = fd_fims(120, 240)
        _, fd_f = fd_fims(160, 320)
        fd_ref = {name: richardson(fd_f[name], fd_c[name], 161 / 121) for name in CONFIGS}
        print("# |M*_FEM - M*_FD| (scaled, the FD reference: nx = 120/160 extrapolated): " + "  ".join(
            f"{k} {scaled_error(fd_ref[k], ref[k]):.1e}" for k in CONFIGS))
        print("# D* = -log det M*: FEM " + "  ".join(f"{k} {d_criterion(ref[k]):.6f}" for k in CONFIGS))
        print("#                   FD  " + "  ".join(f"{k} {d_criterion(fd_ref[k]):.6f}" for k in CONFIGS))
    print("element    n   dofs  solve_s  " + "  ".join(f"{k:>9}" for k in CONFIGS) + "      worst  err_D(a-static)  all")
    rows = [("P1", n) for n in (16, 32, 48, 64, 96)] + [("P2", n) for n in (8, 12, 16, 20, 24, 32)]
    if args.quick:
        rows = [("P1", 32), ("P2", 16), ("P2", 24)]
    for element, n in rows:
        seconds, fims = fem_fims(element, n, 120)
        errors = [scaled_error(fims[k], ref[k]) for k in CONFIGS]
        dofs = (n + 1) ** 2 if element == "P1" else (2 * n + 1) ** 2
        err_d = abs(d_criterion(fims["a-static"]) - d_criterion(ref["a-static"]))
        print(f"{element:>7} {n:4d} {dofs:6d} {seconds:8.3f}  " + "  ".join(f"{e:9.2e}" for e in errors)
              + f"  {max(errors):9.2e}  {err_d:15.2e}  {'yes' if max(errors) <= TOLERANCE else 'no'}", flush=True)
    seconds, fims = fd_fims(60, 120)
    errors = [scaled_error(fims[k], ref[k]) for k in CONFIGS]
    print(f"FD nx=60 (default) {seconds:8.3f}  " + "  ".join(f"{e:9.2e}" for e in errors)
          + f"  {max(errors):9.2e}   (against the FEM reference)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
