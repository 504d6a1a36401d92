"""`[model] tolerance`: the mesh and time step refined until the estimated error of every FIM entry meets it.

The goal is a FIM: the one of the experiment the model is first evaluated for (`FEMModel.meet_tolerance`:
`oed evaluate` and `oed run` pass the case's sensors at their given or starting paths), or, for a model
solved alone, the FIM of observing the whole domain, int_0^T int_Omega g g^T dx dt (`FEMSolution.domain_fim`).
From a coarse start (spacing diameter / START_CELLS, the given nt) each round solves on the family's mesh
(graded towards singular corners unless `refinement = "uniform"`), estimates the error
(`oed_fem.error`: space part S and time part T, each entry relative to sqrt(M_ii M_jj)), and stops when
every entry's estimate is within the tolerance. Otherwise a part over what the other leaves of the tolerance
(with a 20% margin) is refined by what its observed order says it needs (h by (target / S)^(1/p), nt by
(T / target)^(1/2)), by at least 1.25 and at most 4 times per round (2 while the observed space order is
below half of what the mesh can reach: the levels are not yet asymptotic and overstate the error). Before a mesh is built its size is predicted from the last one
(degrees of freedom ~ h^-2) and checked against the memory limit, so an unreachable tolerance is refused
with its field named instead of exhausting the machine.
"""

from __future__ import annotations

import math
import time

import numpy as np

from oed.core.validate import format_bytes, memory_limit
from oed.errors import InputError, SolverError

from oed_fem.error import fim_error, with_mesh

#: the first spacing: the domain's diameter (its bounding box's diagonal) over this many cells
START_CELLS = 12
#: rounds of refinement before the tolerance is declared out of reach
MAX_ROUNDS = 8
#: per round, h falls and nt grows by at least MIN_STEP and at most MAX_STEP
MIN_STEP, MAX_STEP = 1.25, 4.0


def start_spacing(points) -> float:
    """The first round's spacing for a domain spanned by `points` (vertices of its outline), or None if they
    are not numbers (the mesher then names the field)."""
    try:
        points = np.asarray(points, dtype=float).reshape(-1, 2)
    except (TypeError, ValueError):
        return None
    return float(np.hypot(*(points.max(axis=0) - points.min(axis=0)))) / START_CELLS


def _shares(error, fim: np.ndarray) -> tuple[float, float]:
    """The largest space and time parts (times the safety factor), relative to sqrt(M_ii M_jj)."""
    d = np.sqrt(np.abs(np.diag(fim)))
    scale = np.outer(d, d)
    return (float(np.max(error.safety * np.abs(error.space) / scale)),
            float(np.max(error.safety * np.abs(error.time) / scale)))


def _check_size(model, spacing: float, nt: int, dofs_now: int, spacing_now: float) -> None:
    """Refuse, naming model.tolerance, a round whose predicted solve exceeds the memory limit."""
    dofs = dofs_now * (spacing_now / spacing) ** 2 * 1.2  # the grading adds a little at each halving
    m = len(model.parameters)
    cells = dofs / (4.0 if model.element == "P2" else 1.0) * 2
    need = 8 * (m + 1) * (nt + 1) * dofs + model.bytes_per_triangle * cells
    limit, where = memory_limit()
    if need > limit:
        raise InputError("model.tolerance", f"{model.tolerance:g} needs about {dofs:.3g} degrees of freedom and "
                         f"{nt} steps (spacing {spacing:.3g}), {format_bytes(need)} for one solve, over the limit of "
                         f"{format_bytes(limit)} ({where}); give a larger tolerance")


def meet(model, fim, theta, horizon: float, actuators):
    """Refine the model's mesh and nt until the estimated error of fim(solution) meets model.tolerance (module
    docstring); the model keeps the last ones. Returns (solution, its FIMError, the rounds' report)."""
    tol = model.tolerance
    spacing, nt = model.spacing, model.nt
    rounds, clock = [], time.perf_counter()
    space = time_part = math.nan
    for _ in range(MAX_ROUNDS):
        solution = model.solve_as_is(theta, horizon, actuators)
        computed = fim(solution)
        error = fim_error(model, solution, lambda s: computed if s is solution else fim(s))
        if error is None:  # the mesh is too coarse to have two coarser ones: halve it and look again
            _check_size(model, spacing / 2, nt, model.n_dofs, spacing)
            spacing /= 2
            model.use(with_mesh(model, model.family.at(spacing), spacing, nt))
            continue
        space, time_part = _shares(error, computed)
        rounds.append({"spacing": round(spacing, 6), "nt": nt, "dofs": model.n_dofs, "space": space,
                       "time": time_part, "order": error.orders.get("space")})
        if np.max(error.relative(computed)) <= tol:  # every entry, space and time parts together
            return solution, error, {"rounds": rounds, "seconds": time.perf_counter() - clock}
        new_spacing, new_nt = spacing, nt
        # each part aims at what the other leaves of the tolerance (at least half), with a 20% margin
        space_target = 0.8 * (tol - min(time_part, tol / 2))
        time_target = 0.8 * (tol - min(space, tol / 2))
        if space > space_target:
            p, observed, cap = (error.orders.get(k, math.nan) for k in ("space_used", "space", "space_cap"))
            # an order observed far below what the mesh can reach says the levels are not yet asymptotic and
            # the estimate overstates: refine by at most 2 then, and look again
            largest = MAX_STEP if observed >= cap / 2 else 2.0
            new_spacing = spacing / min(largest, max(MIN_STEP, (space / space_target) ** (1 / p)))
        if time_part > time_target:
            new_nt = 4 * math.ceil(nt * min(MAX_STEP, max(MIN_STEP, math.sqrt(time_part / time_target))) / 4)
        _check_size(model, new_spacing, new_nt, model.n_dofs, spacing)
        spacing, nt = new_spacing, new_nt
        model.use(with_mesh(model, model.family.at(spacing), spacing, nt))
    raise SolverError(f"model.tolerance: {tol:g} not met in {MAX_ROUNDS} rounds of refinement (last estimate: "
                      f"space {space:.2g}, time {time_part:.2g} of sqrt(M_ii M_jj))")
