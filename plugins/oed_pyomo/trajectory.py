"""What every trajectory NLP of the Pyomo.dae planners shares, on normalized time tau in [0, 1]: the vehicles'
states s and controls u (eq. 11), the sensitivities g read by the sensors and the FIM states r (eq. 35), their
collocation, bounds and rows, the NLP parameters pinned by lb = ub, and the start values of the variables."""

from __future__ import annotations

import math

import numpy as np

from oed.core.criteria import Criterion
from oed.core.fim import lower_triangle_indices, svec
from oed.core.problem import DesignProblem
from oed.design.planner import default_guesses, resample
from oed.errors import InputError


def require_nlp_form(criterion: Criterion, planner: str) -> None:
    """The Pyomo.dae planners' objective is the criterion's smooth NLP form (`Criterion.nlp_objective`)."""
    if not criterion.nlp_form:
        kind = type(criterion)
        raise InputError("design.criterion", f"criterion '{criterion.name}' ({kind.__module__}.{kind.__qualname__}) "
                         f"has no smooth NLP form (nlp_form: it implements no nlp_objective), which the {planner} "
                         f"planner optimizes; use the reduced_space planner")


def pin(var, value) -> None:
    """Fix an NLP parameter by lb = ub; after the NL import its column moves into CasADi's parameters `p`."""
    value = float(value)
    var.set_value(value, skip_validation=True)
    var.setlb(value)
    var.setub(value)


def pin_scale_and_prior(model, scale: float, prior: np.ndarray) -> None:
    """The parameters every trajectory NLP shares: the FIM's scale and the prior in its units."""
    pin(model.scale, scale)
    for q, value in enumerate(svec(prior / scale)):
        pin(model.prior[q], value)


def cumulative_fim(g: np.ndarray, sigmas, times: np.ndarray) -> np.ndarray:
    """FIM states r (K, m(m+1)/2) of readings g (N, K, m) with noise `sigmas` at `times`: the trapezoid rule
    of eq. 35, r(t0) = 0; what the NLP's r starts from."""
    m = g.shape[2]
    rows, cols = lower_triangle_indices(m)
    rate = sum(g[n][:, rows] * g[n][:, cols] / float(sigma) ** 2 for n, sigma in enumerate(sigmas))
    return np.concatenate([np.zeros((1, len(rows))),
                           np.cumsum((rate[1:] + rate[:-1]) / 2 * np.diff(times)[:, None], axis=0)])


def apply_trajectory_guess(model, tau, states, controls, g, r_scaled) -> None:
    """Start values of the variables every trajectory NLP shares (`trajectory_model`); fixed ones are kept."""
    for j in model.J:
        for k, t in enumerate(tau):
            for q in model.S:
                if not model.s[j, q, t].fixed:
                    model.s[j, q, t].set_value(float(states[j][k, q]), skip_validation=True)
            for q in model.U:
                model.u[j, q, t].set_value(float(controls[j][k, q]), skip_validation=True)
    for k, t in enumerate(tau):
        if t == 0.0:  # g(0) and r(0) are in no constraint (r(0) = 0 is fixed)
            continue
        for n in model.N:
            for i in model.P:
                model.g[n, i, t].set_value(float(g[n, k, i]))
        for q in model.R:
            if not model.r[q, t].fixed:
                model.r[q, t].set_value(float(r_scaled[k, q]))


def trajectory_model(problem: DesignProblem, name: str, readers: int):
    """The variables every trajectory NLP shares, on tau in [0, 1]: the designed vehicles' states s and
    controls u (eq. 11), the sensitivities g read by `readers` sensors, and the FIM states r (eq. 35)."""
    import pyomo.dae as dae  # deferred: only an NLP needs Pyomo
    import pyomo.environ as pyo

    vehicle = problem.designed[0].dynamics
    m = len(problem.parameter_names)
    model = pyo.ConcreteModel(name)
    model.t = dae.ContinuousSet(bounds=(0.0, 1.0))
    model.J = pyo.RangeSet(0, len(problem.designed) - 1)
    model.S = pyo.RangeSet(0, len(vehicle.state_names) - 1)
    model.U = pyo.RangeSet(0, len(vehicle.control_names) - 1)
    model.P = pyo.RangeSet(0, m - 1)
    model.R = pyo.RangeSet(0, m * (m + 1) // 2 - 1)
    model.N = pyo.RangeSet(0, readers - 1)
    model.s = pyo.Var(model.J, model.S, model.t)
    model.u = pyo.Var(model.J, model.U, model.t)
    model.g = pyo.Var(model.N, model.P, model.t, initialize=0.0)
    model.r = pyo.Var(model.R, model.t, initialize=0.0)
    model.ds = dae.DerivativeVar(model.s, wrt=model.t)
    model.dr = dae.DerivativeVar(model.r, wrt=model.t)
    return model


def collocate(model, nfe: int, ncp: int, scheme: str) -> np.ndarray:
    """pyomo.dae collocation of `model` (controls piecewise constant: one value per element); the tau grid."""
    import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

    discretizer = pyo.TransformationFactory("dae.collocation")
    discretizer.apply_to(model, nfe=nfe, ncp=ncp, scheme=scheme)
    discretizer.reduce_collocation_points(model, var=model.u, ncp=1, contset=model.t)
    return np.array(sorted(model.t))


def collocation_points(nfe: int, ncp: int, scheme: str) -> np.ndarray:
    """The points of tau in [0, 1] that `collocate` will use with these options (from a one-variable model)."""
    import pyomo.dae as dae  # deferred (all Pyomo imports here): only an NLP needs it
    import pyomo.environ as pyo

    probe = pyo.ConcreteModel()
    probe.t = dae.ContinuousSet(bounds=(0.0, 1.0))
    probe.x = pyo.Var(probe.t)
    probe.dx = dae.DerivativeVar(probe.x, wrt=probe.t)
    pyo.TransformationFactory("dae.collocation").apply_to(probe, nfe=nfe, ncp=ncp, scheme=scheme)
    return np.array(sorted(probe.t))


def bound_vehicles(model, vehicles) -> None:
    """Each vehicle's state bounds (its region on its position), control bounds and initial conditions,
    and r(0) = 0."""
    for j, v in enumerate(vehicles):
        pos = v.dynamics.position_indices
        lo, hi = np.array(v.region.lower), np.array(v.region.upper)
        sb, cb = v.dynamics.state_bounds, v.dynamics.control_bounds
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
        for k, value in v.dynamics.initial_conditions.items():
            model.s[j, k, 0.0].fix(value)
    for q in model.R:
        model.r[q, 0.0].fix(0.0)


def dynamics_constraint(model, vehicles, duration):
    """ds_j/dtau = T f(s_j, u_j) (eq. 11 on tau = t / T); `duration` T a number or an NLP parameter."""
    import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

    def rule(mdl, j, k, t):
        if t == 0.0:
            return pyo.Constraint.Skip
        rhs = vehicles[j].dynamics.rhs([mdl.s[j, q, t] for q in mdl.S], [mdl.u[j, q, t] for q in mdl.U], pyo)
        return mdl.ds[j, k, t] == duration * rhs[k]

    return pyo.Constraint(model.J, model.S, model.t, rule=rule)


def fim_constraint(model, sigmas, duration):
    """eq. 35 in units of `scale`: scale dr/dtau = T svec(sum_n g_n g_n^T / sigma_n^2) over the readers n."""
    import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

    rows, cols = lower_triangle_indices(len(model.P))
    weights = [1.0 / float(sigma) ** 2 for sigma in sigmas]

    def rule(mdl, q, t):
        if t == 0.0:
            return pyo.Constraint.Skip
        a, b = int(rows[q]), int(cols[q])
        return mdl.scale * mdl.dr[q, t] == duration * sum(weights[n] * mdl.g[n, a, t] * mdl.g[n, b, t]
                                                          for n in mdl.N)

    return pyo.Constraint(model.R, model.t, rule=rule)


def fim_scale(fim_guess: np.ndarray, prior: np.ndarray) -> float:
    """The unit of the NLP's FIM states: the mean eigenvalue of a guess's FIM with the prior (at least 1e-12)."""
    m = fim_guess.shape[0]
    return max(float(np.trace(fim_guess + prior)) / m, 1e-12)


def criterion_objective(model, criterion: Criterion, fim_guess_scaled: np.ndarray) -> None:
    """Psi of M / scale = Smat(r(1)) + prior / scale (eqs. 36, 39).

    The criterion sees M in units of `scale` (entries of order one whatever
    the sigmas), which changes Psi by a constant or a positive factor (D, A,
    E) or not at all (Turing), never the optimal trajectories.
    """
    import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

    m = len(model.P)
    rows, cols = lower_triangle_indices(m)
    fim = [[None] * m for _ in range(m)]
    for q in range(len(rows)):
        a, b = int(rows[q]), int(cols[q])
        fim[a][b] = fim[b][a] = model.r[q, 1.0] + model.prior[q]
    model.criterion = pyo.Block()  # auxiliary variables of the criterion's smooth form
    expr = criterion.nlp_objective(fim, model.criterion, fim_guess_scaled + 1e-8 * np.eye(m))
    model.objective = pyo.Objective(expr=expr, sense=pyo.minimize)


def guess_states(problem, window, start_state, warm, times):
    """(warm, states, controls): the guess (the planner's first if None) at `times`, from where the vehicles
    are when `start_state` is given."""
    if warm is None:
        warm = default_guesses(problem, 1, window=window, starts=start_state)[0]
    states, controls = resample(warm, times)
    if start_state is not None:  # the plan starts where the vehicles are
        for j, s0 in enumerate(start_state):
            states[j][0] = np.asarray(s0, dtype=float)
    for j, v in enumerate(problem.designed):  # in a region that is not a box: a start inside, halts at its walls
        if not v.region.is_convex_box():
            pos = list(v.dynamics.position_indices)
            if not v.region.contains(states[j][:1, pos], 0.0)[0]:  # a free start drawn in the bounding box
                states[j][0, pos] = v.region.nearest_inside(states[j][:1, pos], margin=1e-9)[0]
            states[j][:, pos] = v.region.hold_inside(states[j][:, pos])
    return warm, states, controls
