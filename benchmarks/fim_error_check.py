"""The estimated error of a FIM and of Psi_D (`oed.core.fim_error`) against the true error, and what it costs.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/fim_error_check.py

On the unit square, docs/convergence.md's configurations (a-static: Fig. 2's three static sensors;
a-moving: one sensor moving with the wave; c-centre: one centre sensor), for the finite-difference model
(nx = 30, 40, 60, 80 with nt = 2 nx) and the FEM model (P2, n = 12, 16, 24, 32, nt = 120 or 60). The truth:
FD, Richardson (order 2) of nx = 119/nt = 240 and nx = 159/nt = 320; FEM, P2 on n = 64 with the time step
extrapolated from nt = 240 and 480 (docs/fem.md). And a manufactured case with the exact FIM: kappa = theta
constant (0.5), f = sin(pi x1) sin(pi x2), so y = c(t) sin(pi x1) sin(pi x2) with c' = -lambda c + 1,
lambda = 2 pi^2 theta, and g = dc/dtheta sin sin in closed form; M = sin^2(pi x_s) ... int_0^1 (dc/dtheta)^2 dt
by adaptive quadrature (scipy.integrate.quad, to 1e-13), for a sensor at (0.3, 0.6).

Then two checks of the method's choices. (1) The time part from the 4h mesh against the true time error
(M(nt) - M(2 nt)) * 4/3 on the evaluated grid, beside the same from the 2h mesh. (2) Psi_D's error by
first-order propagation of the signed matrix estimate, <grad Psi_D, S + T> (S as reported, and S from the 2h
level alone), and by the entrywise bound sum |grad Psi_D|_ij |dM|_ij, beside the criterion's own estimate
(what `oed.core.fim_error` reports) and the truth.

Columns: est_rel / true_rel, the largest FIM entry error relative to sqrt(M_ii M_jj), estimated and true;
entries, the range of est / true over the entries whose true error is above 1e-3 of the largest; est_D /
true_D, Psi_D's; cost, the CPU seconds of the estimate over those of the solve and FIM it qualifies
(assembly included: a fresh model).
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.integrate import quad

from oed.core.fim import fisher_information
from oed.core.fim_error import Level, _Parts
from oed.core.fleet import Path, Sensor
from oed.plugins import default_registry
from oed_diffusion.model import Diffusion2D
from oed_fem.model import FEMModel

CONFIGS = {
    "a-static": [Sensor(Path.static(p)) for p in ([0.1, 0.1], [0.1, 0.5], [0.1, 0.9])],
    "a-moving": [Sensor(Path.waypoints([[0.1, 0.5], [0.9, 0.5]], 0.0, 1.0))],
    "c-centre": [Sensor(Path.static([0.5, 0.5]))],
}
THETA = 0.5
MMS_SENSOR = (0.3, 0.6)


def psi_d(fim):
    sign, logdet = np.linalg.slogdet(np.atleast_2d(fim))
    return -logdet if sign > 0 else math.inf


def relative(e, fim):
    d = np.sqrt(np.abs(np.diag(np.atleast_2d(fim))))
    return np.abs(np.atleast_2d(e)) / np.outer(d, d)


def fims(make, configs=CONFIGS):
    solution = make().solve()
    return {k: fisher_information(solution, s) for k, s in configs.items()}


def references():
    a, b = fims(lambda: Diffusion2D(nx=119, nt=240)), fims(lambda: Diffusion2D(nx=159, nt=320))
    r = 160 / 120
    fd = {k: b[k] + (b[k] - a[k]) / (r**2 - 1) for k in CONFIGS}
    a, b = fims(lambda: FEMModel(n=64, nt=240)), fims(lambda: FEMModel(n=64, nt=480))
    fem = {k: b[k] + (b[k] - a[k]) / 3 for k in CONFIGS}
    return fd, fem


def exact_mms_fim() -> np.ndarray:
    lam = 2 * np.pi**2 * THETA

    def dc_dtheta(t):
        e = math.exp(-lam * t)
        return 2 * np.pi**2 * (lam * t * e - 1 + e) / lam**2

    integral = quad(lambda t: dc_dtheta(t) ** 2, 0.0, 1.0, epsabs=1e-15, epsrel=1e-13)[0]
    phi = math.sin(math.pi * MMS_SENSOR[0]) * math.sin(math.pi * MMS_SENSOR[1])
    return np.array([[phi**2 * integral]])


def row(label, make, sensors, truth, criteria) -> None:
    model = make()
    clock = time.process_time()
    solution = model.solve()
    fim = fisher_information(solution, sensors)
    seconds = time.process_time() - clock
    clock = time.process_time()
    error = model.fim_error(solution, lambda s: fim if s is solution else fisher_information(s, sensors))
    cost = time.process_time() - clock
    error.with_criteria(criteria)
    true = relative(fim - truth, fim)
    est = relative(error.fim, fim)
    iu = np.triu_indices(fim.shape[0])
    big = true[iu] > 1e-3 * true.max()
    ratios = est[iu][big] / true[iu][big]
    true_d = abs(psi_d(fim) - psi_d(truth))
    print(f"{label:<26} {error.orders['space']:6.2f} {est.max():10.2e} {true.max():10.2e}  "
          f"[{ratios.min():5.2f}, {ratios.max():6.2f}] {error.criteria['D']:10.2e} {true_d:10.2e} "
          f"{error.criteria['D'] / true_d:7.2f} {cost / seconds:6.2f}", flush=True)


def main() -> int:
    criteria = default_registry().criteria()
    print(f"# fim_error_check -- {time.strftime('%Y-%m-%d %H:%M')}; the references take a minute")
    fd_ref, fem_ref = references()
    header = (f"{'case':<26} {'p_obs':>6} {'est_rel':>10} {'true_rel':>10}  {'entries est/true':>15} "
              f"{'est_D':>10} {'true_D':>10} {'D ratio':>7} {'cost':>6}")
    print(header)
    for nx in (30, 40, 60, 80):
        for name, sensors in CONFIGS.items():
            row(f"FD nx={nx} nt={2 * nx} {name}", lambda: Diffusion2D(nx=nx, nt=2 * nx), sensors, fd_ref[name],
                criteria)
    for n, nt in ((12, 60), (16, 120), (24, 120), (32, 120)):
        for name, sensors in CONFIGS.items():
            row(f"FEM n={n} nt={nt} {name}", lambda: FEMModel(n=n, nt=nt), sensors, fem_ref[name], criteria)
    exact = exact_mms_fim()
    forcing = lambda x1, x2, t: np.sin(np.pi * x1) * np.sin(np.pi * x2) + 0 * t  # noqa: E731
    sensors = [Sensor(Path.static(list(MMS_SENSOR)))]
    print(f"# manufactured: exact M = {exact[0, 0]:.12e}")
    for nx in (20, 40, 60):
        row(f"MMS FD nx={nx} nt={2 * nx}", lambda: Diffusion2D(basis="constant", forcing=forcing, nx=nx, nt=2 * nx),
            sensors, exact, criteria)
    for n in (8, 16, 24):
        row(f"MMS FEM n={n} nt=120", lambda: FEMModel(basis="constant", forcing=forcing, n=n, nt=120), sensors,
            exact, criteria)
    time_part_check()
    propagation_check(fd_ref, criteria)
    return 0


def time_part_check() -> None:
    print("# the time part: its estimate's error relative to the true time error (largest entry)")
    for label, make, n, n1, n3 in (("FD nx=60", lambda n, nt: Diffusion2D(nx=n, nt=nt), 60, 29, 14),
                                   ("FEM n=24", lambda n, nt: FEMModel(n=n, nt=nt), 24, 12, 6)):
        nt = 120
        solutions = [make(n, nt).solve(), make(n, 2 * nt).solve(), make(n1, nt // 2).solve(), make(n1, nt // 4).solve(),
                     make(n3, nt // 2).solve(), make(n3, nt // 4).solve()]
        for name, sensors in CONFIGS.items():
            m0, m0_fine, a, b, c, d = (fisher_information(x, sensors) for x in solutions)
            true = (m0 - m0_fine) * 4 / 3
            scale = (1 / (nt // 2)) ** 2 - (1 / (nt // 4)) ** 2
            from_2h, from_4h = (a - b) / scale * (1 / nt) ** 2, (c - d) / scale * (1 / nt) ** 2
            largest = relative(true, m0).max()
            print(f"{label} {name:<9} true time part {largest:.2e}; error of the estimate from 2h "
                  f"{relative(from_2h - true, m0).max() / largest:.2f}, from 4h {relative(from_4h - true, m0).max() / largest:.2f}")


def propagation_check(fd_ref, criteria) -> None:
    print("# Psi_D's error: first order from the matrix estimate, the entrywise bound, the criterion's own estimate")
    for name in ("a-static", "c-centre"):
        sensors = CONFIGS[name]
        model = Diffusion2D(nx=40, nt=80)
        solution = model.solve()
        fim = fisher_information(solution, sensors)
        error = model.fim_error(solution, lambda s: fisher_information(s, sensors)).with_criteria(criteria)
        gradient = criteria["D"].gradient(fim)
        first_order = abs(float(np.sum(gradient * (error.space + error.time))))
        bound = float(np.sum(np.abs(gradient) * error.fim))
        # the space part from the 2h level alone (Richardson's classic form): how right it is entry by entry,
        # and what it gives Psi_D to first order
        levels = [Level(np.array(g["fim"]), g["h"], g["dt"]) for g in error.levels]
        parts = _Parts.of([lv.fim for lv in levels], levels)
        alone = -parts.d1 / ((levels[1].h / levels[0].h) ** error.orders["space_used"] - 1) + parts.time
        true_error = fim - fd_ref[name]
        entrywise = float(np.max(np.abs(alone - true_error) / np.abs(true_error)))
        d = np.sqrt(np.diag(fim))
        print(f"FD nx=40 {name:<9} true {abs(psi_d(fim) - psi_d(fd_ref[name])):.2e}; <grad, S + T> {first_order:.2e}; "
              f"with S from 2h alone (within {entrywise:.0%} of M - M* in every entry) "
              f"{abs(float(np.sum(gradient * alone))):.2e}; sum |grad| |dM| {bound:.2e}; the criterion's own "
              f"(reported) {error.criteria['D']:.2e}; condition of M scaled by sqrt(M_ii M_jj) "
              f"{np.linalg.cond(fim / np.outer(d, d)):.1e}")


if __name__ == "__main__":
    raise SystemExit(main())
