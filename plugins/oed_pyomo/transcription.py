"""The Mayer-form sensor-trajectory problem (eqs. 35-43) as a pyomo.dae NLP.

Variables on t in [0, t_f]: the vehicle states s_j(t) and controls u_j(t)
(piecewise constant on each finite element), the sensitivities g_j(t) at each
sensor, and the FIM states r(t) with

    scale * dr/dt = svec( sum_j g_j g_j^T / sigma_j^2 ),   r(0) = 0        (eq. 35)

so that M = scale * Smat(r(t_f)) + M_prior (eq. 36); `scale` (the guess's mean
FIM eigenvalue) keeps r of order one. The objective is the criterion of M
(eq. 39) in the smooth form its plugin supplies. g_j(t) = g(x_j(t), t) comes
from a Chebyshev surrogate of the high-fidelity solution fitted at the
collocation times and compressed to low rank (`surrogate.py`). Collocation is Lagrange-Radau by default:
with ncp points per element it integrates r with order 2 ncp - 1 in time.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from oed.design import Design, SensorDesignProblem
from oed.validate import build_options
from oed.errors import InputError, SolverError
from oed.fim import lower_triangle_indices, smat
from oed.plugins import registry
from oed_pyomo.surrogate import ChebyshevField

SCHEMES = ("LAGRANGE-RADAU", "LAGRANGE-LEGENDRE")


@dataclass
class TrajectoryOptions:
    nfe: int = 20  # finite elements
    ncp: int = 3  # collocation points per element
    scheme: str = "LAGRANGE-RADAU"
    surrogate_tolerance: float = 2e-3  # relative error of the (compressed) Chebyshev fit of g
    degree: int = 0  # fixed surrogate degree (0: the lowest meeting the tolerance)
    starts: int = 4  # multi-start: the given start (at rest) plus random ones
    seed: int = 0
    solver: str = "casadi-ipopt"
    max_iter: int = 1000
    tol: float = 1e-6  # Ipopt's KKT tolerance; the surrogate's own error is ~1e-3
    progress: bool = True

    def __post_init__(self):
        for name, low in (("nfe", 1), ("ncp", 1), ("starts", 1), ("max_iter", 1), ("degree", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InputError(f"design.transcription.{name}", f"must be an integer >= {low}, got {value!r}")
        if self.scheme not in SCHEMES:
            raise InputError("design.transcription.scheme", f"must be one of {', '.join(SCHEMES)}, got {self.scheme!r}")
        if self.seed < 0:
            raise InputError("design.transcription.seed", f"must be an integer >= 0, got {self.seed}")
        if not 0 < self.tol < 1:
            raise InputError("design.transcription.tol", f"must lie in (0, 1), got {self.tol}")
        if not 0 < self.surrogate_tolerance < 1:
            raise InputError("design.transcription.surrogate_tolerance",
                             f"must lie in (0, 1), got {self.surrogate_tolerance}")


@dataclass
class Guess:
    """A consistent starting point: states, controls, sensitivities and FIM states."""

    states: np.ndarray  # (N, K, ns)
    controls: np.ndarray  # (N, K, nu)
    g: np.ndarray  # (N, K, m)
    r: np.ndarray  # (K, m(m+1)/2), unscaled

    @property
    def fim(self) -> np.ndarray:
        return smat(self.r[-1])


class SensorTrajectoryOptimizer:
    """Optimize N sensor trajectories by direct collocation; multi-start; hifi re-check."""

    def __init__(self, **options):
        self.options = build_options(TrajectoryOptions, options, "design.transcription")
        self.prepare = registry().get("solvers", self.options.solver, "design.transcription.solver").factory

    def unavailable_reason(self) -> str | None:
        """Why the chosen solver cannot run on this machine (None if it can); `oed run` asks before any work."""
        reason = getattr(self.prepare, "unavailable_reason", lambda: None)()
        return f"{self.options.solver!r} cannot run here: {reason}" if reason else None

    def _say(self, message: str) -> None:
        if self.options.progress:
            print(f"[oed] {message}", file=sys.stderr, flush=True)

    # -- the NLP ---------------------------------------------------------------

    def discretize(self, problem: SensorDesignProblem):
        """The variables on the collocation grid; constraints come in `constrain`."""
        import pyomo.dae as dae
        import pyomo.environ as pyo

        opts, vehicle = self.options, problem.vehicle
        m = len(problem.solution.parameter_names)
        model = pyo.ConcreteModel("sensor_trajectories")
        model.t = dae.ContinuousSet(bounds=(0.0, problem.horizon))
        model.J = pyo.RangeSet(0, len(problem.initial_positions) - 1)
        model.S = pyo.RangeSet(0, len(vehicle.state_names) - 1)
        model.U = pyo.RangeSet(0, len(vehicle.control_names) - 1)
        model.P = pyo.RangeSet(0, m - 1)
        model.R = pyo.RangeSet(0, m * (m + 1) // 2 - 1)
        model.s = pyo.Var(model.J, model.S, model.t)
        model.u = pyo.Var(model.J, model.U, model.t)
        model.g = pyo.Var(model.J, model.P, model.t, initialize=0.0)
        model.r = pyo.Var(model.R, model.t, initialize=0.0)
        model.ds = dae.DerivativeVar(model.s, wrt=model.t)
        model.dr = dae.DerivativeVar(model.r, wrt=model.t)
        discretizer = pyo.TransformationFactory("dae.collocation")
        discretizer.apply_to(model, nfe=opts.nfe, ncp=opts.ncp, scheme=opts.scheme)
        discretizer.reduce_collocation_points(model, var=model.u, ncp=1, contset=model.t)
        return model, np.array(sorted(model.t))

    def constrain(self, model, problem: SensorDesignProblem, field: ChebyshevField, times, scale: float) -> None:
        """Bounds, starts, dynamics (eq. 11), FIM states (eq. 35), region and distance (eqs. 13-16)."""
        import pyomo.environ as pyo

        vehicle = problem.vehicle
        pos = vehicle.position_indices
        lo, hi = np.array(problem.region.lower), np.array(problem.region.upper)
        sb, cb = vehicle.state_bounds, vehicle.control_bounds
        for j in model.J:
            for t in model.t:
                for k in model.S:
                    low, up = sb.lower[k], sb.upper[k]
                    if k in pos:
                        low, up = max(low, lo[pos.index(k)]), min(up, hi[pos.index(k)])
                    model.s[j, k, t].setlb(None if math.isinf(low) else low)
                    model.s[j, k, t].setub(None if math.isinf(up) else up)
                for k in model.U:
                    model.u[j, k, t].setlb(cb.lower[k])
                    model.u[j, k, t].setub(cb.upper[k])
            if problem.fixed_initial:  # eqs. 17-18: the start is given, or a decision variable
                for i, k in enumerate(pos):
                    model.s[j, k, 0.0].fix(float(problem.initial_positions[j, i]))
            for k, value in vehicle.initial_conditions.items():
                model.s[j, k, 0.0].fix(value)
        for q in model.R:
            model.r[q, 0.0].fix(0.0)

        t_index = {t: k for k, t in enumerate(times)}
        cache = {}  # each rule builds all components of a (sensor, time) at once

        def modes_rule(mdl, j, t, r):
            if ("u", j, t) not in cache:
                cache["u", j, t] = field.mode_expressions(mdl.field_xi[j, 0, t], t_index[t])
            return cache["u", j, t][r]

        # Named expressions are written once and shared (the NL writer copies out anything
        # else): the reference coordinates, and the modes u_r(xi_1) used by all m components of g.
        later = [t for t in model.t if t != 0.0]  # Radau collocation never uses t = 0, and g(x, 0) = 0
        model.field_xi = pyo.Expression(model.J, [0, 1], later,
                                        rule=lambda mdl, j, a, t: field.reference(mdl.s[j, pos[a], t], a))
        model.field_modes = pyo.Expression(model.J, later, range(field.rank), rule=modes_rule)

        def field_rule(mdl, j, i, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            if ("g", j, t) not in cache:
                modes = [mdl.field_modes[j, t, r] for r in range(field.rank)]
                cache["g", j, t] = field.field_expressions(modes, mdl.field_xi[j, 1, t], t_index[t])
            return mdl.g[j, i, t] == cache["g", j, t][i]

        def dynamics_rule(mdl, j, k, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            rhs = vehicle.rhs([mdl.s[j, q, t] for q in mdl.S], [mdl.u[j, q, t] for q in mdl.U], pyo)
            return mdl.ds[j, k, t] == rhs[k]

        rows, cols = lower_triangle_indices(len(model.P))
        weights = 1.0 / problem.sigmas**2

        def fim_rule(mdl, q, t):
            if t == 0.0:
                return pyo.Constraint.Skip
            a, b = int(rows[q]), int(cols[q])
            return scale * mdl.dr[q, t] == sum(float(weights[j]) * mdl.g[j, a, t] * mdl.g[j, b, t] for j in mdl.J)

        model.field = pyo.Constraint(model.J, model.P, model.t, rule=field_rule)
        model.dynamics = pyo.Constraint(model.J, model.S, model.t, rule=dynamics_rule)
        model.fim_states = pyo.Constraint(model.R, model.t, rule=fim_rule)
        if problem.keep_out:  # eq. 14 with b(x) = r^2 - |x - c|^2
            discs = range(len(problem.keep_out))
            model.keep_out = pyo.Constraint(model.J, discs, model.t, rule=lambda mdl, j, d, t: sum(
                (mdl.s[j, k, t] - problem.keep_out[d][0][i]) ** 2 for i, k in enumerate(pos))
                >= problem.keep_out[d][1] ** 2)
        if problem.min_distance > 0:  # eq. 16
            n = len(problem.initial_positions)
            pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
            model.distance = pyo.Constraint(pairs, model.t, rule=lambda mdl, i, j, t: sum(
                (mdl.s[i, k, t] - mdl.s[j, k, t]) ** 2 for k in pos) >= problem.min_distance**2)

    def set_objective(self, model, problem: SensorDesignProblem, scale: float, fim_guess: np.ndarray) -> None:
        """Psi of M / scale = Smat(r(t_f)) + prior / scale (eqs. 36, 39); replaces a previous one.

        The criterion sees M in units of `scale` (entries of order one whatever
        the sigmas), which changes Psi by a constant or a positive factor (D, A,
        E) or not at all (Turing), never the optimal trajectories.
        """
        import pyomo.environ as pyo

        for name in ("objective", "criterion"):
            if hasattr(model, name):
                model.del_component(name)
        m = len(model.P)
        rows, cols = lower_triangle_indices(m)
        tf = model.t.last()
        prior = self._prior(problem)
        fim = [[None] * m for _ in range(m)]
        for q in range(len(rows)):
            a, b = int(rows[q]), int(cols[q])
            fim[a][b] = fim[b][a] = model.r[q, tf] + float(prior[a, b]) / scale
        criterion = registry().create("criteria", problem.criterion, "design.criterion")
        model.criterion = pyo.Block()  # auxiliary variables of the criterion's smooth form
        try:
            expr = criterion.nlp_objective(fim, model.criterion, fim_guess / scale)
        except NotImplementedError as exc:
            raise InputError("design.criterion", str(exc)) from None
        model.objective = pyo.Objective(expr=expr, sense=pyo.minimize)

    @staticmethod
    def _prior(problem):
        m = len(problem.solution.parameter_names)
        return np.zeros((m, m)) if problem.prior_fim is None else problem.prior_fim

    # -- initial guesses -----------------------------------------------------------

    def starts(self, problem: SensorDesignProblem):
        """Start 0: the given starts with the vehicle's first-guess control (at rest for integrators);
        then random constant controls (and random free starts)."""
        rng = np.random.default_rng(self.options.seed)
        cb = problem.vehicle.control_bounds
        lo, hi = np.array(problem.region.lower), np.array(problem.region.upper)
        n, nu = len(problem.initial_positions), len(cb.lower)
        for k in range(self.options.starts):
            if k == 0:
                yield problem.initial_positions.copy(), np.tile(problem.vehicle.first_guess_control(), (n, 1))
                continue
            starts = problem.initial_positions.copy()
            if not problem.fixed_initial:
                starts = rng.uniform(lo, hi, size=starts.shape)
            side = np.where(rng.random((n, nu)) < 0.5, np.array(cb.lower), np.array(cb.upper))
            yield starts, rng.uniform(0.2, 0.8, size=(n, nu)) * side

    def guess(self, problem, field, times, starts, controls) -> Guess:
        """Constant controls from the starts, simulated and clipped into the region."""
        vehicle = problem.vehicle
        pos = list(vehicle.position_indices)
        lo, hi = np.array(problem.region.lower), np.array(problem.region.upper)
        n = len(starts)
        states = np.zeros((n, times.size, len(vehicle.state_names)))
        per_time = np.repeat(np.asarray(controls)[:, None, :], times.size, axis=1)
        for j in range(n):
            states[j] = vehicle.simulate(vehicle.initial_state(starts[j]), times, per_time[j])
            states[j][:, pos] = np.clip(states[j][:, pos], lo, hi)  # a guess only: keep it admissible
        return self.guess_from_states(problem, field, times, states, per_time)

    def guess_from_design(self, problem, field, times, design) -> Guess:
        """A previous design (e.g. the last plan, or another criterion's optimum) as the start."""
        states = np.array([[np.interp(times, design.times, design.states[j, :, q]) for q in range(design.states.shape[2])]
                           for j in range(design.states.shape[0])]).transpose(0, 2, 1)
        later = np.clip(np.searchsorted(design.times, times, side="left"), 0, design.times.size - 1)
        return self.guess_from_states(problem, field, times, states, design.controls[:, later, :])

    def guess_from_states(self, problem, field, times, states, controls) -> Guess:
        """Sensitivities and FIM states consistent with the given vehicle states."""
        pos = list(problem.vehicle.position_indices)
        n, m = states.shape[0], field.coefficients.shape[1]
        rows, cols = lower_triangle_indices(m)
        g = np.zeros((n, times.size, m))
        rate = np.zeros((times.size, len(rows)))
        for j in range(n):
            g[j] = field.evaluate(states[j][:, pos], np.arange(times.size))
            g[j, 0] = 0.0
            rate += g[j][:, rows] * g[j][:, cols] / problem.sigmas[j] ** 2
        r = np.concatenate([np.zeros((1, len(rows))),
                            np.cumsum((rate[1:] + rate[:-1]) / 2 * np.diff(times)[:, None], axis=0)])
        return Guess(states, controls, g, r)

    @staticmethod
    def apply_guess(model, guess: Guess, times, scale: float) -> None:
        for j in model.J:
            for k, t in enumerate(times):
                for q in model.S:
                    if not model.s[j, q, t].fixed:
                        model.s[j, q, t].set_value(float(guess.states[j, k, q]), skip_validation=True)
                for q in model.U:
                    model.u[j, q, t].set_value(float(guess.controls[j, k, q]), skip_validation=True)
                for i in model.P:
                    model.g[j, i, t].set_value(float(guess.g[j, k, i]))
        for q in model.R:
            for k, t in enumerate(times):
                if not model.r[q, t].fixed:
                    model.r[q, t].set_value(float(guess.r[k, q] / scale))

    # -- the run -------------------------------------------------------------------

    def optimize(self, problem: SensorDesignProblem, on_start=None, warm_start: Design | None = None) -> Design:
        """Every start solved; the best optimal one (by its high-fidelity criterion) returned.

        `warm_start`, a previous design, is tried first. `on_start(design, report)`
        is called after each start, e.g. to save it.
        """
        opts = self.options
        reason = self.unavailable_reason()
        if reason:
            raise InputError("design.transcription.solver", reason)
        prepare = self.prepare
        timings = {"pde": problem.pde_seconds}
        timings |= dict.fromkeys(("surrogate_fit", "model_build", "nl_write", "casadi_build", "ipopt", "hifi_check"), 0.0)
        clock = time.perf_counter()
        model, times = self.discretize(problem)
        timings["model_build"] += time.perf_counter() - clock

        clock = time.perf_counter()
        degrees = {"degrees": (opts.degree,)} if opts.degree else {}
        field, err = ChebyshevField.fit_to_tolerance(problem.solution, times, problem.domain, opts.surrogate_tolerance,
                                                     **degrees)
        timings["surrogate_fit"] = time.perf_counter() - clock
        self._say(f"surrogate: Chebyshev degree {err['degree']}, rank {err['rank']}, max relative error {err['max_rel_error']:.2e} against "
                  f"the high-fidelity sensitivities ({err['check_points']} check points, {times.size} collocation times)")

        prior = self._prior(problem)
        guesses = [self.guess(problem, field, times, *start) for start in self.starts(problem)]
        if warm_start is not None:
            guesses.insert(0, self.guess_from_design(problem, field, times, warm_start))
        m = len(prior)
        # r is scaled by the guesses' mean eigenvalue; the largest, in case a start sees nothing
        scale = max(max(float(np.trace(g.fim + prior)) / m for g in guesses), 1e-12)
        clock = time.perf_counter()
        self.constrain(model, problem, field, times, scale)
        timings["model_build"] += time.perf_counter() - clock

        criterion = registry().create("criteria", problem.criterion, "design.criterion")
        solver = None
        best, reports = None, []
        for k, guess in enumerate(guesses):
            clock = time.perf_counter()
            self.apply_guess(model, guess, times, scale)
            # a tiny ridge keeps the criterion's auxiliary variables defined at a singular guess
            fim_guess = guess.fim + prior + 1e-8 * scale * np.eye(m)
            if solver is None:
                self.set_objective(model, problem, scale, fim_guess)
            else:
                criterion.nlp_initialize(model.criterion, fim_guess / scale)
            timings["model_build"] += time.perf_counter() - clock
            if solver is None:  # built once: later starts change values only
                self._say("building the NLP and its exact derivatives (once for all starts) ...")
                solver = prepare(model, options={"max_iter": opts.max_iter, "tol": opts.tol}, tee=False)
            try:
                result = solver.solve()
            except KeyboardInterrupt:
                if best is None:
                    raise
                self._say(f"interrupted: returning the best of the {len(reports)} finished starts")
                best.info["interrupted"] = True
                break
            for key in ("nl_write", "casadi_build"):
                timings[key] = result.timings.get(key, 0.0)
            timings["ipopt"] += result.timings.get("ipopt", 0.0)
            clock = time.perf_counter()
            design = self.read_design(model, problem, times, scale, result)
            timings["hifi_check"] += time.perf_counter() - clock
            report = {"start": k, "status": result.status, "optimal": result.optimal, "iterations": result.iterations,
                      "criterion_nlp": design.criteria_nlp[problem.criterion],
                      "criterion_hifi": design.criteria_hifi[problem.criterion],
                      "ipopt_seconds": round(result.timings.get("ipopt", 0.0), 3),
                      "shared_trajectories": [[a, b] for a, b, _ in design.coinciding()]}
            reports.append(report)
            shared = "".join(f", {a} = {b}" for a, b in report["shared_trajectories"])
            self._say(f"start {k + 1}/{len(guesses)}: {result.status}, {result.iterations} iterations, "
                      f"Psi_{problem.criterion}: nlp {_fmt(report['criterion_nlp'])}, "
                      f"high-fidelity {_fmt(report['criterion_hifi'])}{shared}")
            if on_start is not None:
                on_start(design, report)
            if result.optimal and (best is None or design.value_hifi < best.value_hifi):
                best = design
        if best is None:
            statuses = ", ".join(sorted({r["status"] for r in reports}))
            if statuses == "Infeasible_Problem_Detected" and (problem.min_distance > 0 or problem.keep_out):
                fields = [f for f, used in (("design.min_distance", problem.min_distance > 0),
                                            ("design.keep_out", bool(problem.keep_out))) if used]
                raise InputError(" / ".join(fields), f"Ipopt finds no admissible trajectories from any of the "
                                 f"{len(reports)} starts: most likely the vehicles cannot keep these constraints "
                                 f"in the region")
            raise SolverError(f"no start of {len(reports)} reached a locally optimal solution (Ipopt statuses: {statuses})")
        values = [r["criterion_hifi"] for r in reports if r["optimal"] and r["criterion_hifi"] is not None]
        best.starts = reports
        best.timings = timings
        best.info.update({
            "surrogate": err,
            "collocation": {"scheme": opts.scheme, "nfe": opts.nfe, "ncp": opts.ncp, "points": int(times.size)},
            "spread": {"best": min(values), "worst": max(values), "optimal_starts": len(values), "starts": len(reports)},
            "solver": opts.solver,
        })
        return best

    def read_design(self, model, problem, times, scale, result) -> Design:
        import pyomo.environ as pyo

        vehicle = problem.vehicle
        states = np.array([[[pyo.value(model.s[j, q, t]) for q in model.S] for t in times] for j in model.J])
        controls = np.array([[[pyo.value(model.u[j, q, t]) for q in model.U] for t in times] for j in model.J])
        r_final = np.array([pyo.value(model.r[q, times[-1]]) for q in model.R])
        fim_nlp = scale * smat(r_final) + self._prior(problem)
        # Ipopt may overstep a bound by its bound_relax_factor (1e-8); keep the re-check inside the region
        lo, hi = np.array(problem.region.lower), np.array(problem.region.upper)
        positions = states[:, :, list(vehicle.position_indices)]
        if np.any(positions < lo - 1e-6) or np.any(positions > hi + 1e-6):
            raise SolverError(f"the solver returned positions outside the region by more than 1e-6 ({result.status})")
        positions = np.clip(positions, lo, hi)
        design = Design.from_trajectories(
            problem, fim_nlp, status=result.status, optimal=result.optimal, iterations=result.iterations,
            times=times, positions=positions, controls=controls, states=states,
        )
        design.info["nlp_size"] = {"variables": result.n_variables, "constraints": result.n_constraints}
        return design


def _fmt(value):
    return "n/a" if value is None else f"{value:.5g}"
