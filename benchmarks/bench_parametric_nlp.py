"""Re-planning without rebuilding: one parametric NLP against a rebuild for every solve.

    python benchmarks/bench_parametric_nlp.py [--replans 9] [--drift 0.05] [--nfe 20 --ncp 3] [--quick]

The online scheme re-plans every 0.1 of the horizon with a new parameter
estimate. This script builds, on Fig. 2a's case (3 single-integrator sensors,
D-optimal), a pyomo.dae NLP shaped like the sensor-trajectory problem
(eqs. 35-43) over the remaining window [t0, 1] in normalized time tau in
[0, 1], t = t0 + T tau:

    ds_j/dtau = T u_j,   dr/dtau = T / scale * svec(sum_j g_j g_j^T / sigma_j^2),   r(0) = 0
    g_j(tau_k) = sum_r u_r(xi_1) w_ir(xi_2)   (the rank-R Chebyshev surrogate, in the power basis of xi)
    min Psi_D(Smat(r(1)) + M_prior / scale)

whose surrogate coefficients (at every collocation time), window length T,
start positions s_j(0), prior FIM and 1/scale are Pyomo Vars with lb = ub:
the NLP parameters of `CasadiIpopt(model, parameters=...)`.

Re-plan k (k = 1..--replans) has t0 = 0.1 k, theta drifted by --drift (5%)
from the previous one (each entry up or down, seeded), a new PDE solution and
surrogate fit at the new collocation times (same degree and rank), the
start positions and accumulated FIM of the previous plan at t0 as start and
prior, and the previous plan shifted to the new window as primal start. Each
re-plan is solved, from that same start, three ways in the same run:

  rebuild      the parameters fixed (so the NL file holds them as constants, as
               today's route does) and a new CasadiIpopt: NL write + CasADi build + Ipopt
  param cold   the parametric NLP built once: solve(values), primal start only
  param warm   the same with the previous plan's multipliers: solve(values, warm=previous.warm)

The rebuild route here reuses the Pyomo model; today's route also rebuilds that
(printed once as "pyomo model"), so its measured cost is a lower bound. The
plan carried forward is the warm one; the three routes' Psi are compared.

Set OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 for reproducible timings.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

# -- settings -------------------------------------------------------------------------------------
CASE = Path(__file__).resolve().parents[1] / "cases" / "fig2a.toml"
REPLANS = 9  # re-plans after the first plan
EVERY = 0.1  # re-plan interval, fraction of the horizon
DRIFT = 0.05  # relative change of each theta entry per re-plan
SEED = 0
SURROGATE_TOLERANCE = 2e-3  # as the transcription's default
IPOPT = {"tol": 1e-6, "max_iter": 1000}  # as the transcription's defaults


def collocation_points(nfe: int, ncp: int) -> np.ndarray:
    """The tau points of pyomo.dae's Radau collocation on [0, 1]."""
    import pyomo.dae as dae
    import pyomo.environ as pyo

    probe = pyo.ConcreteModel()
    probe.tau = dae.ContinuousSet(bounds=(0.0, 1.0))
    probe.x = pyo.Var(probe.tau)
    probe.dx = dae.DerivativeVar(probe.x, wrt=probe.tau)
    pyo.TransformationFactory("dae.collocation").apply_to(probe, nfe=nfe, ncp=ncp, scheme="LAGRANGE-RADAU")
    return np.array(sorted(probe.tau))


def build_model(problem, nfe: int, ncp: int, degree: int, rank: int):
    """The parametric pyomo.dae model; returns (model, tau points, the parameters in value order)."""
    import pyomo.dae as dae
    import pyomo.environ as pyo

    from oed.fim import lower_triangle_indices
    from oed.plugins import registry

    vehicle, n_sensors = problem.vehicle, len(problem.initial_positions)
    m = len(problem.solution.parameter_names)
    pos = list(vehicle.position_indices)
    n = degree + 1
    model = pyo.ConcreteModel("replan")
    model.tau = dae.ContinuousSet(bounds=(0.0, 1.0))
    model.J = pyo.RangeSet(0, n_sensors - 1)
    model.S = pyo.RangeSet(0, len(vehicle.state_names) - 1)
    model.U = pyo.RangeSet(0, len(vehicle.control_names) - 1)
    model.P = pyo.RangeSet(0, m - 1)
    model.R = pyo.RangeSet(0, m * (m + 1) // 2 - 1)
    model.s = pyo.Var(model.J, model.S, model.tau)
    model.u = pyo.Var(model.J, model.U, model.tau)
    model.g = pyo.Var(model.J, model.P, model.tau, initialize=0.0)
    model.r = pyo.Var(model.R, model.tau, initialize=0.0)
    model.ds = dae.DerivativeVar(model.s, wrt=model.tau)
    model.dr = dae.DerivativeVar(model.r, wrt=model.tau)
    discretizer = pyo.TransformationFactory("dae.collocation")
    discretizer.apply_to(model, nfe=nfe, ncp=ncp, scheme="LAGRANGE-RADAU")
    discretizer.reduce_collocation_points(model, var=model.u, ncp=1, contset=model.tau)
    taus = np.array(sorted(model.tau))
    later = list(taus[1:])  # Radau never uses tau = 0
    k_of = {t: k for k, t in enumerate(later)}

    # Parameters: declared with lb = ub = a placeholder; values come with each solve.
    def parameter(*index):
        return pyo.Var(*index, initialize=0.0, bounds=(0.0, 0.0))

    model.T = parameter()
    model.inv_scale = parameter()
    model.prior = parameter(model.R)  # M_prior entries (svec order)
    model.mode_coef = parameter(range(len(later)), range(n), range(rank))  # u_r = sum_i c_ir xi_1^i
    model.weight_coef = parameter(range(len(later)), model.P, range(n), range(rank))  # w_ir likewise in xi_2

    lo, hi = np.array(problem.region.lower), np.array(problem.region.upper)
    sb, cb = vehicle.state_bounds, vehicle.control_bounds
    for j in model.J:
        for t in model.tau:
            for k in model.S:
                low, up = sb.lower[k], sb.upper[k]
                if k in pos:
                    low, up = max(low, lo[pos.index(k)]), min(up, hi[pos.index(k)])
                model.s[j, k, t].setlb(None if np.isinf(low) else float(low))
                model.s[j, k, t].setub(None if np.isinf(up) else float(up))
            for k in model.U:
                model.u[j, k, t].setlb(float(cb.lower[k]))
                model.u[j, k, t].setub(float(cb.upper[k]))
        for k in model.S:  # the start: a parameter
            model.s[j, k, 0.0].setlb(0.0), model.s[j, k, 0.0].setub(0.0)
    for q in model.R:
        model.r[q, 0.0].fix(0.0)

    domain_lo, domain_hi = np.array(problem.domain.lower), np.array(problem.domain.upper)

    def reference(x, a):
        return float(2 / (domain_hi[a] - domain_lo[a])) * x - float(2 * domain_lo[a] / (domain_hi[a] - domain_lo[a]) + 1)

    def horner(coefficients, z):
        expr = coefficients[-1]
        for c in coefficients[-2::-1]:
            expr = expr * z + c
        return expr

    model.xi = pyo.Expression(model.J, [0, 1], later, rule=lambda mdl, j, a, t: reference(mdl.s[j, pos[a], t], a))
    model.modes = pyo.Expression(model.J, later, range(rank), rule=lambda mdl, j, t, r: horner(
        [mdl.mode_coef[k_of[t], i, r] for i in range(n)], mdl.xi[j, 0, t]))
    model.field = pyo.Constraint(model.J, model.P, later, rule=lambda mdl, j, p, t: mdl.g[j, p, t] == sum(
        mdl.modes[j, t, r] * horner([mdl.weight_coef[k_of[t], p, i, r] for i in range(n)], mdl.xi[j, 1, t])
        for r in range(rank)))
    model.dynamics = pyo.Constraint(model.J, model.S, later, rule=lambda mdl, j, k, t: mdl.ds[j, k, t] == mdl.T * vehicle.rhs(
        [mdl.s[j, q, t] for q in mdl.S], [mdl.u[j, q, t] for q in mdl.U], pyo)[k])
    rows, cols = lower_triangle_indices(m)
    weights = 1.0 / problem.sigmas**2
    model.fim_states = pyo.Constraint(model.R, later, rule=lambda mdl, q, t: mdl.dr[q, t] == mdl.T * mdl.inv_scale * sum(
        float(weights[j]) * mdl.g[j, int(rows[q]), t] * mdl.g[j, int(cols[q]), t] for j in mdl.J))
    fim = [[None] * m for _ in range(m)]
    for q in range(len(rows)):
        a, b = int(rows[q]), int(cols[q])
        fim[a][b] = fim[b][a] = model.r[q, 1.0] + model.prior[q] * model.inv_scale
    model.criterion = pyo.Block()
    expr = registry().create("criteria", problem.criterion, "design.criterion").nlp_objective(fim, model.criterion, np.eye(m))
    model.objective = pyo.Objective(expr=expr)
    starts = [model.s[j, k, 0.0] for j in model.J for k in model.S]
    parameters = [model.T, model.inv_scale, model.prior, model.mode_coef, model.weight_coef, *starts]
    return model, taus, parameters


class Plan:
    """A solved window: actual times, states (N, K, ns), controls (N, K, nu), r (K, nR) unscaled + prior."""

    def __init__(self, model, times, scale, prior):
        import pyomo.environ as pyo

        taus = sorted(model.tau)
        self.times = times
        self.states = np.array([[[pyo.value(model.s[j, q, t]) for q in model.S] for t in taus] for j in model.J])
        self.controls = np.array([[[pyo.value(model.u[j, q, t]) for q in model.U] for t in taus] for j in model.J])
        self.fim_states = np.array([[pyo.value(model.r[q, t]) for q in model.R] for t in taus]) * scale
        self.prior = prior

    def accumulated(self, t):
        """Prior + FIM gathered up to t (linear in r between collocation points)."""
        return self.prior + np.array([np.interp(t, self.times, self.fim_states[:, q]) for q in range(self.fim_states.shape[1])])

    def positions_at(self, t):
        return np.array([[np.interp(t, self.times, self.states[j, :, q]) for q in range(self.states.shape[2])]
                         for j in range(self.states.shape[0])])


def guess(problem, field, times, states, controls, prior):
    """Start values consistent with the given vehicle states: g from the surrogate, r by the trapezoid rule."""
    from oed.fim import lower_triangle_indices, smat

    pos = list(problem.vehicle.position_indices)
    m = field.coefficients.shape[1]
    rows, cols = lower_triangle_indices(m)
    g = np.zeros((states.shape[0], times.size, m))
    rate = np.zeros((times.size, len(rows)))
    for j in range(states.shape[0]):
        g[j] = field.evaluate(states[j][:, pos], np.arange(times.size))
        rate += g[j][:, rows] * g[j][:, cols] / problem.sigmas[j] ** 2
    r = np.concatenate([np.zeros((1, len(rows))), np.cumsum((rate[1:] + rate[:-1]) / 2 * np.diff(times)[:, None], axis=0)])
    fim = smat(r[-1]) + smat(prior)
    scale = max(float(np.trace(fim)) / m, 1e-12)
    return {"states": states, "controls": controls, "g": g, "r": r / scale, "scale": scale, "fim": fim}


def apply_start(model, start, problem):
    from oed.plugins import registry

    taus = sorted(model.tau)
    for j in model.J:
        for k, t in enumerate(taus):
            for q in model.S:
                if k > 0:
                    model.s[j, q, t].set_value(float(start["states"][j, k, q]), skip_validation=True)
            for q in model.U:
                model.u[j, q, t].set_value(float(start["controls"][j, k, q]), skip_validation=True)
            for i in model.P:
                model.g[j, i, t].set_value(float(start["g"][j, k, i]))
    for q in model.R:
        for k, t in enumerate(taus[1:], start=1):
            model.r[q, t].set_value(float(start["r"][k, q]))
    m = start["fim"].shape[0]
    registry().create("criteria", problem.criterion, "design.criterion").nlp_initialize(
        model.criterion, start["fim"] / start["scale"] + 1e-8 * np.eye(m))


def parameter_values(field, T, scale, prior, starts):
    modes, weights = field.power_form()  # (K, n, R), (K, m, n, R); index 0 is tau = 0, never used
    return np.concatenate([[T, 1.0 / scale], prior, modes[1:].ravel(), weights[1:].ravel(), starts.ravel()])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--replans", type=int, default=REPLANS, help=f"re-plans after the first plan (default {REPLANS})")
    parser.add_argument("--drift", type=float, default=DRIFT, help=f"relative theta drift per re-plan (default {DRIFT})")
    parser.add_argument("--nfe", type=int, default=20, help="finite elements (default 20, as Fig. 2a)")
    parser.add_argument("--ncp", type=int, default=3, help="collocation points per element (default 3)")
    parser.add_argument("--quick", action="store_true", help="nfe=8, 3 re-plans")
    args = parser.parse_args(argv)
    if args.quick:
        args.nfe, args.replans = 8, min(args.replans, 3)
    if not 1 <= args.replans <= round(1 / EVERY) - 1:
        parser.error(f"--replans must lie in 1..{round(1 / EVERY) - 1}")

    import casadi
    import pyomo

    from oed.case import load_case
    from oed.design import problem_from_case
    from oed.fim import svec
    from oed_pyomo import nlsolve
    from oed_pyomo.surrogate import ChebyshevField

    print(f"# oed parametric-NLP re-planning benchmark -- {datetime.datetime.now().isoformat(timespec='seconds')}")
    print(f"# python {platform.python_version()}, numpy {np.__version__}, pyomo {pyomo.version.version}, "
          f"casadi {casadi.__version__}, {platform.machine()}, {os.cpu_count()} cpus, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, load average {os.getloadavg()[0]:.1f}")
    print(f"# command: python {' '.join(sys.argv)}")

    case = load_case(CASE)
    problem = problem_from_case(case)
    rng = np.random.default_rng(SEED)
    thetas = [np.array(case.theta, dtype=float)]
    for _ in range(args.replans):
        thetas.append(thetas[-1] * (1 + args.drift * rng.choice([-1.0, 1.0], size=thetas[0].size)))
    clock = time.perf_counter()
    solutions = [problem.solution] + [case.model.solve(th, case.horizon, case.actuators) for th in thetas[1:]]
    pde = (time.perf_counter() - clock) / max(len(thetas) - 1, 1)

    # The surrogate's structure (degree, rank) is fixed by the first window and kept.
    _, err0 = ChebyshevField.fit_to_tolerance(problem.solution, collocation_points(args.nfe, args.ncp) * case.horizon,
                                              problem.domain, SURROGATE_TOLERANCE)
    degree, rank = err0["degree"], err0["rank"]
    clock = time.perf_counter()
    model, taus, parameters = build_model(problem, args.nfe, args.ncp, degree, rank)
    pyomo_build = time.perf_counter() - clock
    print(f"# case {CASE.name}: {case.title}; nfe={args.nfe}, ncp={args.ncp} (LAGRANGE-RADAU), Ipopt {IPOPT}")
    print(f"# surrogate: degree {degree}, rank {rank} (max relative error {err0['max_rel_error']:.1e} on the first window); "
          f"theta drift {args.drift:.0%} per re-plan, seed {SEED}; PDE + sensitivities {pde:.2f} s per theta")

    def window(k):
        t0 = EVERY * k * case.horizon
        return t0, case.horizon - t0

    def fit(k):
        t0, T = window(k)
        return ChebyshevField.fit(solutions[k], t0 + T * taus, degree, problem.domain).compressed(rank)

    # -- plan 0: the first plan (cold start at rest), built once ---------------------------------------
    t0, T = window(0)
    field = fit(0)
    m = len(thetas[0])
    prior = svec(np.zeros((m, m)))
    n_s = problem.initial_positions.shape[0]
    states = np.repeat(problem.initial_positions[:, None, :], taus.size, axis=1)
    controls = np.zeros((n_s, taus.size, len(problem.vehicle.control_names)))
    start = guess(problem, field, t0 + T * taus, states, controls, prior)
    apply_start(model, start, problem)
    values = parameter_values(field, T, start["scale"], prior, problem.initial_positions)
    clock = time.perf_counter()
    solver = nlsolve.CasadiIpopt(model, parameters=parameters, options=IPOPT)
    build = time.perf_counter() - clock
    clock = time.perf_counter()
    result = solver.solve(values)
    first = time.perf_counter() - clock
    print(f"\nNLP: {result.n_variables} decision variables, {result.n_constraints} constraints, "
          f"{result.n_parameters} parameters ({len(solver.unused_parameters)} unused)")
    print(f"pyomo model (once; today's route pays it at every re-plan too): {pyomo_build:.2f} s")
    print(f"parametric build (once): {build:.2f} s = NL write {solver.timings['nl_write']:.2f} s "
          f"+ CasADi import and Ipopt function {solver.timings['casadi_build']:.2f} s")
    print(f"plan 0 (cold, at rest): {result.status}, {result.iterations} iterations, solve {first:.2f} s "
          f"(Ipopt {result.timings['ipopt']:.2f} s), Psi_{problem.criterion} {result.objective:.5f} (NLP, in units of the scale)")
    if not result.optimal:
        raise SystemExit(f"plan 0 did not converge ({result.status})")
    plan = Plan(model, t0 + T * taus, start["scale"], prior)
    warm = result.warm

    rows = []
    for k in range(1, args.replans + 1):
        t0, T = window(k)
        times = t0 + T * taus
        clock = time.perf_counter()
        field = fit(k)
        fit_s = time.perf_counter() - clock
        surrogate_error = field.error(solutions[k])["max_rel_error"]  # against the high-fidelity g, off the nodes
        prior = plan.accumulated(t0)
        starts = plan.positions_at(t0)[:, list(problem.vehicle.position_indices)]
        states = np.array([[[np.interp(t, plan.times, plan.states[j, :, q]) for q in range(plan.states.shape[2])]
                            for t in times] for j in range(n_s)])
        later = np.clip(np.searchsorted(plan.times, times, side="left"), 0, plan.times.size - 1)
        start = guess(problem, field, times, states, plan.controls[:, later, :], prior)
        values = parameter_values(field, T, start["scale"], prior, starts)

        # rebuild: the same values fixed (constants in the NL file), a new NLP
        flat = solver.parameters
        for v, x in zip(flat, values.tolist()):
            v.setlb(x), v.setub(x)  # Pyomo reports a fixed value outside the bounds as infeasible
            v.fix(x)
        apply_start(model, start, problem)
        clock = time.perf_counter()
        fresh = nlsolve.CasadiIpopt(model, options=IPOPT)
        rb = fresh.solve()
        rb_wall = time.perf_counter() - clock
        for v in flat:
            v.unfix()

        apply_start(model, start, problem)
        clock = time.perf_counter()
        cold = solver.solve(values)
        cold_wall = time.perf_counter() - clock

        apply_start(model, start, problem)
        clock = time.perf_counter()
        hot = solver.solve(values, warm=warm)
        hot_wall = time.perf_counter() - clock
        rows.append(dict(k=k, t0=t0, T=T, fit=fit_s, err=surrogate_error, rb=rb, rb_wall=rb_wall, cold=cold, cold_wall=cold_wall,
                         hot=hot, hot_wall=hot_wall))
        if not hot.optimal:
            raise SystemExit(f"re-plan {k}: the warm parametric solve did not converge ({hot.status})")
        plan = Plan(model, times, start["scale"], prior)
        warm = hot.warm

    print(f"\n== {len(rows)} re-plans, each from the previous plan shifted to [t0, 1]; seconds are wall times of the call")
    print(f"{'k':>2} {'t0':>4} {'fit s':>5} {'g err':>7} | {'rebuild: nl':>11} {'casadi':>6} {'ipopt':>6} {'iter':>4} {'wall':>5} "
          f"| {'cold: iter':>10} {'ipopt':>6} {'wall':>6} | {'warm: iter':>10} {'ipopt':>6} {'wall':>6} | {'max dPsi':>8}")
    for r in rows:
        rb, cold, hot = r["rb"], r["cold"], r["hot"]
        dpsi = max(abs(rb.objective - hot.objective), abs(cold.objective - hot.objective))
        print(f"{r['k']:>2} {r['t0']:4.1f} {r['fit']:5.2f} {r['err']:7.1e} | {rb.timings['nl_write']:11.2f} {rb.timings['casadi_build']:6.2f} "
              f"{rb.timings['ipopt']:6.2f} {rb.iterations:>4} {r['rb_wall']:5.2f} | {cold.iterations:>10} "
              f"{cold.timings['ipopt']:6.3f} {r['cold_wall']:6.3f} | {hot.iterations:>10} {hot.timings['ipopt']:6.3f} "
              f"{r['hot_wall']:6.3f} | {dpsi:8.1e}")
    med = lambda key: float(np.median([r[key] for r in rows]))  # noqa: E731
    med_t = lambda key, stage: float(np.median([r[key].timings.get(stage, 0.0) for r in rows]))  # noqa: E731
    med_i = lambda key: float(np.median([r[key].iterations for r in rows]))  # noqa: E731
    print(f"\nmedian per re-plan: rebuild {med('rb_wall'):.2f} s (NL write {med_t('rb', 'nl_write'):.2f}, CasADi build "
          f"{med_t('rb', 'casadi_build'):.2f}, Ipopt {med_t('rb', 'ipopt'):.2f}; {med_i('rb'):.0f} iterations)")
    print(f"                    param cold {med('cold_wall'):.3f} s (Ipopt {med_t('cold', 'ipopt'):.3f}, parameter update "
          f"{med_t('cold', 'parameter_update'):.3f}, model io {med_t('cold', 'model_io'):.3f}; {med_i('cold'):.0f} iterations)")
    print(f"                    param warm {med('hot_wall'):.3f} s (Ipopt {med_t('hot', 'ipopt'):.3f}, parameter update "
          f"{med_t('hot', 'parameter_update'):.3f}, model io {med_t('hot', 'model_io'):.3f}; {med_i('hot'):.0f} iterations)")
    print(f"warm-start variant built once at the first warm solve: {solver.timings.get('warm_build', 0.0):.2f} s")
    print(f"ratio rebuild / param warm: {med('rb_wall') / med('hot_wall'):.1f}x; rebuild / param cold: "
          f"{med('rb_wall') / med('cold_wall'):.1f}x (medians, same run)")
    pairs = ", ".join(f"{r['hot'].iterations}/{r['cold'].iterations}" for r in rows)
    print(f"iterations with / without multipliers (per re-plan): {pairs}")
    print("the surrogate fit ('fit s'; 'g err' its max relative error against the high-fidelity sensitivities) and the")
    print("PDE solve are outside the NLP and the same for every route; max dPsi: largest difference of the three routes' Psi.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
