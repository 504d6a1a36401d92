"""The estimated error of a FIM and of Psi_D (`oed.core.fim_error`) against the true error, and what it costs.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/fim_error_check.py [--part square|corners]

On the unit square, docs/convergence.md's configurations (a-static: Fig. 2's three static sensors;
a-moving: one sensor moving with the wave; c-centre: one centre sensor), for the finite-difference model
(nx = 30, 40, 60, 80 with nt = 2 nx) and the FEM model (P2, n = 12, 16, 24, 32, nt = 120 or 60). The truth:
FD, Richardson (order 2) of nx = 119/nt = 240 and nx = 159/nt = 320; FEM, P2 on n = 64 with the time step
extrapolated from nt = 240 and 480 (docs/fem.md). And a manufactured case with the exact FIM: kappa = theta
constant (0.5), f = sin(pi x1) sin(pi x2), so y = c(t) sin(pi x1) sin(pi x2) with c' = -lambda c + 1,
lambda = 2 pi^2 theta, and g = dc/dtheta sin sin in closed form; M = sin^2(pi x_s) ... int_0^1 (dc/dtheta)^2 dt
by adaptive quadrature (scipy.integrate.quad, to 1e-13), for a sensor at (0.3, 0.6).

Domains with re-entrant corners (`--part corners`), bench_fem_tolerance.py's: the L-shape (one corner of
3 pi / 2) and the unit square with the hole [0.4, 0.6]^2 (four), each with three static sensors beside the
corners, P2 with nt = 120 on uniform meshes of h = 0.05, 0.025, 0.0125 and corner-graded ones of h = 0.05,
0.025. The truth: P2 on the corner-graded mesh of h = 0.0125, its time error of nt = 120 removed by
Richardson from the graded mesh of h = 0.025 at nt = 120 and 240 (the space change from 0.025 to 0.0125 is
printed: it bounds the reference's own error). Then the L-shape's sensors moved by (s, s), s = 0.012 and
0.025, on meshes of h = 0.09 ... 0.04: on coarse meshes a P2 field's point values make the error a
non-smooth function of h, where the extrapolation is least reliable.

Then two checks of the method's choices. (1) The time part from the 4h mesh against the true time error
(M(nt) - M(2 nt)) * 4/3 on the evaluated grid, beside the same from the 2h mesh. (2) Psi_D's error by
first-order propagation of the signed matrix estimate, <grad Psi_D, S + T> (S as reported, and S from the 2h
level alone), and by the entrywise bound sum |grad Psi_D|_ij |dM|_ij, beside the criterion's own estimate
(what `oed.core.fim_error` reports) and the truth.

Columns: p_obs, the space order the estimate observed; true_rel / est_rel, the largest FIM entry error
relative to sqrt(M_ii M_jj), true (against the reference) and estimated; entries est/true, the range of
est / true over the entries whose true error is above 1e-3 of the largest (>= 1: covered; the upper end says
how far it over-estimates); true_D / est_D, Psi_D's absolute error, and D ratio = est_D / true_D; solve_s,
the CPU seconds of the evaluation the estimate qualifies (a fresh model: its mesh and assembly, the solve
and the FIM, as `oed evaluate` does them); cost, the estimate's CPU seconds over those; covers, whether
every such entry and Psi_D are covered. A summary line closes the table.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
from scipy.integrate import quad

from oed.core.fim import fisher_information
from oed.core.fim_error import Level, _Parts
from oed.core.fleet import Path, Sensor
from oed.plugins import default_registry
from oed_diffusion.model import Diffusion2D
from oed_fem.model import FEMModel

from bench_fem_tolerance import DOMAINS, model as polygon_model, reference  # this folder's: the same domains

CONFIGS = {
    "a-static": [Sensor(Path.static(p)) for p in ([0.1, 0.1], [0.1, 0.5], [0.1, 0.9])],
    "a-moving": [Sensor(Path.waypoints([[0.1, 0.5], [0.9, 0.5]], 0.0, 1.0))],
    "c-centre": [Sensor(Path.static([0.5, 0.5]))],
}
THETA = 0.5
MMS_SENSOR = (0.3, 0.6)
#: the spacing of the corner-graded reference mesh of the domains with corners
POLYGON_REF = 0.0125
#: the L-shape's sensors moved by (s, s), s in SHIFTS
SHIFTS = (0.012, 0.025)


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


def row(label, make, sensors, truth, criteria) -> dict:
    """One line of the table: the estimate of a fresh model's FIM against `truth`, and its cost."""
    clock = time.process_time()
    model = make()  # its mesh, as the estimate builds its coarser ones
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
    out = {"label": label, "covered": bool(ratios.min() >= 1 and error.criteria["D"] >= true_d),
           "ratio_d": error.criteria["D"] / true_d, "ratio_entries": (ratios.min(), ratios.max()),
           "cost": cost / seconds, "seconds": seconds}
    print(f"{label:<34} {error.orders['space']:5.2f} {true.max():9.2e} {est.max():9.2e} "
          f"[{ratios.min():5.2f}, {ratios.max():6.2f}] {true_d:9.2e} {error.criteria['D']:9.2e} "
          f"{out['ratio_d']:7.2f} {seconds:7.2f} {cost / seconds:5.2f}  {'yes' if out['covered'] else 'NO'}",
          flush=True)
    ROWS.append(out)
    return out


HEADER = (f"{'case':<34} {'p_obs':>5} {'true_rel':>9} {'est_rel':>9} {'entries est/true':>16} {'true_D':>9} "
          f"{'est_D':>9} {'D ratio':>7} {'solve_s':>7} {'cost':>5}  covers")
#: every row printed, for the summary
ROWS: list[dict] = []


def polygon_rows(criteria) -> None:
    """The FEM model on domains with re-entrant corners (bench_fem_tolerance's domains and sensors), uniform
    and corner-graded meshes, against a much finer graded mesh with its time error removed."""
    for name, spec in DOMAINS.items():
        sensors = [Sensor(Path.static(p)) for p in spec["sensors"]]
        print(f"# {name}: sensors at {spec['sensors']}")
        star = reference(spec, sensors, POLYGON_REF)
        print(HEADER)
        for refinement, spacings in (("uniform", (0.05, 0.025, 0.0125)), ("graded", (0.05, 0.025))):
            for h in spacings:
                row(f"FEM {name} {refinement} h={h}",
                    lambda: polygon_model(spec, h=h, nt=120, refinement=refinement), sensors, star, criteria)


def shifted_rows(criteria) -> None:
    """The L-shape's sensors moved by (s, s): a point value of a P2 field depends on where the point falls in
    its triangle, so on coarse meshes the error is not a smooth function of h (bench_fem_tolerance.py
    --alignment), the regime where an extrapolation from coarser meshes is least reliable."""
    spec = DOMAINS["L-shape"]
    for shift in SHIFTS:
        sensors = [Sensor(Path.static([x + shift, y + shift])) for x, y in spec["sensors"]]
        print(f"# L-shape, sensors moved by ({shift}, {shift})")
        star = reference(spec, sensors, POLYGON_REF)
        for refinement in ("uniform", "graded"):
            for h in (0.09, 0.07, 0.05, 0.04):
                row(f"FEM L-shape +{shift} {refinement} h={h}",
                    lambda: polygon_model(spec, h=h, nt=120, refinement=refinement), sensors, star, criteria)


def summary() -> None:
    d = np.array([r["ratio_d"] for r in ROWS])
    entries = np.array([r["ratio_entries"] for r in ROWS])
    cost = np.array([r["cost"] for r in ROWS])
    slow = [r for r in ROWS if r["seconds"] >= 0.1] or ROWS
    print(f"# summary over {len(ROWS)} rows: the estimate covers the true error (every entry above 1e-3 of the "
          f"largest, and Psi_D) in {sum(r['covered'] for r in ROWS)}; Psi_D over-estimated by a factor "
          f"{d.min():.2f} to {d.max():.1f} (median {np.median(d):.2f}); entries by {entries[:, 0].min():.2f} to "
          f"{entries[:, 1].max():.0f}; cost {cost.min():.2f} to {cost.max():.2f} of the evaluation (median "
          f"{np.median(cost):.2f}; where the solve takes 0.1 s or more: {max(r['cost'] for r in slow):.2f} at most)")
    for r in ROWS:
        if not r["covered"]:
            print(f"#   not covered: {r['label']}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--part", choices=("all", "square", "corners"), default="all",
                        help="the unit square and the manufactured case, the domains with corners, or both")
    args = parser.parse_args()
    criteria = default_registry().criteria()
    print(f"# fim_error_check -- {time.strftime('%Y-%m-%d %H:%M')}, load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cpus; the references take a minute or two")
    if args.part in ("all", "square"):
        unit_square_rows(criteria)
    if args.part in ("all", "corners"):
        polygon_rows(criteria)
        shifted_rows(criteria)
    summary()
    return 0


def unit_square_rows(criteria) -> None:
    fd_ref, fem_ref = references()
    print(HEADER)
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
