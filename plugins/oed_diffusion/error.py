"""The diffusion model's estimate of a FIM's discretization error (`Diffusion2D.fim_error`).

The same experiment is solved on three coarser grids: nx' = (nx + 1) / 2 - 1 interior nodes (h' = 1/(nx'+1),
about 2h) with nt/2 steps, and nx'' = (nx' + 1) / 2 - 1 with nt/4 and nt/2; `oed.core.fim_error.richardson_estimate`
turns their FIMs into the signed space and time parts of M - M* with the space order observed (capped at 2,
the 5-point scheme's order; the FIM converges at 2.00 in docs/convergence.md). Cost: about 1/8 + 1/64 + 1/32
of the solve plus each grid's set-up, measured in docs/convergence.md.

With `richardson = true` the reported FIM is the extrapolation (4 M_h - M_2h)/3 of two grids, whose error is of
higher order than coarser grids resolve: the estimate given is that of the finer plain grid (its coarse
partner is the extrapolation's own second solve), an upper bound of the extrapolation's error, not an
estimate of it.
"""

from __future__ import annotations

import copy
import time

from oed.core.fim_error import FIMError, Level, richardson_estimate

#: the space order of the 5-point scheme: the cap of the observed order
ORDER = 2.0
#: the coarsest grid a level may have (the model's own minimum)
MIN_NX = 4


def coarser(model, nx: int, nt: int):
    """A plain (not extrapolated) copy of the model on an nx x nx grid with nt steps, every step kept."""
    out = copy.copy(model)
    out.nx, out.nt = nx, nt
    out.richardson = False
    out.store_every = 1
    if model.startup_steps:  # the same span of backward-Euler start, in the coarser steps
        out.startup_steps = max(1, min(nt - 1, round(model.startup_steps * nt / model.nt)))
    out._operators = out._stacked = None
    out.__dict__.pop("_coarse_model", None)
    out.__dict__.pop("_error_levels", None)
    return out


def _level(model, nx, nt, theta, horizon, actuators, fim, solution=None) -> Level:
    clock = time.perf_counter()
    if solution is None:
        solution = _coarse(model, nx, nt).solve_on_grid(theta, horizon, actuators)
    return Level(fim(solution), 1.0 / (nx + 1), horizon / nt, {"nx": nx, "nt": nt}, time.perf_counter() - clock)


def _coarse(model, nx: int, nt: int):
    """The coarser copy, kept on the model with its operators (levels of one nx share them, and a later
    estimate on the same grid builds none)."""
    cache = model.__dict__.setdefault("_error_levels", {})
    key = (model.nx, model.nt, nx, nt)
    if key not in cache:
        sibling = next((c for (a, b, x, _), c in cache.items() if (a, b, x) == key[:3]), None)
        cache[key] = coarser(model, nx, nt)
        if sibling is not None:
            cache[key]._operators, cache[key]._stacked = sibling.operators(), sibling._stacked_operators()
    return cache[key]


def fim_error(model, solution, fim) -> FIMError | None:
    """The estimate of the module docstring; None where the grid is too coarse for three coarser levels."""
    extrapolated = model.richardson
    fine = solution.fine if extrapolated else solution
    nx, nt = fine.discretization.grid["nx"], fine.discretization.grid["nt"]
    nx1 = (nx + 1) // 2 - 1
    nx3 = (nx1 + 1) // 2 - 1
    if nx3 < MIN_NX or nt < 8:
        return None
    theta, horizon, actuators = solution.theta, float(solution.times[-1]), solution.actuators
    clock = time.perf_counter()
    levels = [Level(fim(fine), 1.0 / (nx + 1), horizon / nt, {"nx": nx, "nt": nt})]
    levels.append(_level(model, nx1, nt // 2, theta, horizon, actuators, fim,
                         solution.coarse if extrapolated else None))
    levels.append(_level(model, nx3, nt // 4, theta, horizon, actuators, fim))
    levels.append(_level(model, nx3, nt // 2, theta, horizon, actuators, fim))
    method = f"Richardson from 3 coarser grids (nx = {nx1}/{nx3}/{nx3}, nt = {nt // 2}/{nt // 4}/{nt // 2})"
    if extrapolated:
        method = "upper bound: the finer grid's error (the extrapolation's is of higher order); " + method
    error = richardson_estimate(levels, ORDER, method, "h = 1/(nx+1)")
    error.seconds = time.perf_counter() - clock - (levels[1].seconds if extrapolated else 0.0)
    return error
