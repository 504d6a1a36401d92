"""The FEM model's estimate of a FIM's discretization error (`FEMModel.fim_error`).

The same experiment is solved on the model's mesh family (`oed_fem.family`) at spacing 2h with nt/2 steps
and at 4h with nt/4 and nt/2 (`LEVELS`); `oed.core.fim_error.richardson_estimate` turns the four FIMs into the signed
space and time parts of M - M*, the space order observed in h_eff = sqrt(area / degrees of freedom) and
capped at what the family reaches (p + 1 for P_p; 2 lambda on a uniform mesh with a singular corner,
`oed_fem.grading`). The coarser meshes of a polygon are new meshes of it (nested for the structured grid,
not for Triangle's), so the differences carry a little of each mesh's own pattern besides the
asymptotic error. Cost: about 1/8 + 1/64 + 1/32 of the solve plus three assemblies (docs/fem.md measures it).
"""

from __future__ import annotations

import copy
import time

import numpy as np

from oed.core.fim_error import FIMError, Level, richardson_estimate

from oed_fem.family import effective_h

#: the fewest steps the coarsest level may have
MIN_STEPS = 2
#: each level's h_eff at least this many times the finer one's: closer levels are the same mesh, or nearly
MIN_RATIO = 1.25
#: the coarser levels (spacing factor, time-step factor): L1 = (2h, 2dt), L2 = (4h, 4dt), L3 = (4h, 2dt)
LEVELS = ((2, 2), (4, 4), (4, 2))


def with_mesh(model, mesh, spacing: float | None, nt: int):
    """A copy of the model on `mesh` (of its family at `spacing`) with nt steps, assembled anew, never adapted."""
    out = copy.copy(model)
    out.mesh, out.spacing, out.nt = mesh, spacing, int(nt)
    out.n = None if model.n is None else max(2, int(np.ceil(1 / spacing - 1e-9)))  # as the family meshes it
    out._assembled = None
    out._pending = False  # a level of an estimate is solved as it is
    out.__dict__.pop("_error_levels", None)
    return out


def _coarse(model, spacing: float, nt: int):
    """The model on its family's mesh at `spacing` with nt steps, kept on the model with its assembly (levels
    of one mesh share it, and a later estimate on the same mesh, as a run's re-check after its tolerance
    was met, builds none); `FEMModel.use` drops them with the mesh they were made for."""
    cache = model.__dict__.setdefault("_error_levels", {})
    if (spacing, nt) not in cache:
        sibling = next((c for (s, _), c in cache.items() if s == spacing), None)
        if sibling is not None:  # the same mesh, other steps: its assembly is reused
            cache[spacing, nt] = copy.copy(sibling)
            cache[spacing, nt].nt = nt
        else:
            cache[spacing, nt] = with_mesh(model, model.family.at(spacing), spacing, nt)
    return cache[spacing, nt]


def _level(model, solution, fim, grid: dict) -> Level:
    return Level(fim(solution), effective_h(model.family.area(model.mesh), model.n_dofs),
                 float(solution.times[-1]) / model.nt, {**grid, "dofs": model.n_dofs}, 0.0)


def fim_error(model, solution, fim) -> FIMError | None:
    """The estimate of the module docstring; None where nt is too small for nt/4 steps, or the coarser meshes
    are not coarser (a mesh file already near the coarsest mesh of its polygon)."""
    nt = solution.times.size - 1
    if nt // 4 < MIN_STEPS:
        return None
    theta, horizon, actuators = solution.theta, float(solution.times[-1]), solution.actuators
    spacing = model.spacing if model.spacing is not None else model.mesh.h  # a file's mesh: its longest edge
    levels = [_level(model, solution, fim, {"nt": nt})]
    for factor, slower in LEVELS:
        clock = time.perf_counter()
        steps = nt // slower
        level_model = _coarse(model, factor * spacing, steps)
        level = _level(level_model, level_model.solve(theta, horizon, actuators), fim, {"nt": steps})
        levels.append(Level(level.fim, level.h, level.dt, level.grid, time.perf_counter() - clock))
    if not levels[0].h * MIN_RATIO < levels[1].h < levels[3].h / MIN_RATIO:
        return None  # a mesh (a coarse file's) whose coarser meshes are no coarser: nothing to extrapolate from
    cap = model.family.order_cap(model.mesh)
    dofs = "/".join(str(lv.grid["dofs"]) for lv in levels[1:])
    steps = "/".join(str(lv.grid["nt"]) for lv in levels[1:])
    method = f"Richardson from 3 coarser meshes ({dofs} dofs, nt = {steps})"  # the orders follow
    return richardson_estimate(levels, cap, method, "h_eff = sqrt(area/dofs)")
