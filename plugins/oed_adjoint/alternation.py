"""Joint designs against one role at a time: the baselines a joint optimum must beat.

Given a problem that designs sensors and actuators together, `role_problem`
freezes one role on given paths and designs the other, and `alternate`
optimizes actuators for fixed sensors, then sensors for those actuators, and so
on, each stage warm-started from the last paths, until a round gains less than
`tolerance` in Psi at high fidelity (a block-coordinate descent: every stage
can only keep or lower Psi, so it stops). Psi is always the high-fidelity
criterion of the whole fleet.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable

import numpy as np

from oed.core.geometry import Path
from oed.core.problem import DesignProblem, Vehicle
from oed.design.planner import Guess, Plan


def role_problem(problem: DesignProblem, role: str, paths: dict[str, Path]) -> DesignProblem:
    """`problem` with only `role` designed; the other designed vehicles follow `paths` (by name)."""
    def frozen(v: Vehicle) -> Vehicle:
        path = paths[v.name]
        source = v.actuator.moved(path) if v.actuator is not None else None  # a given actuator drives its input
        return replace(v, path=path, actuator=source, dynamics=None, region=None)

    return problem.with_vehicles([v if not v.designed or v.role == role else frozen(v) for v in problem.vehicles])


def guess_from(problem: DesignProblem, paths: dict[str, Path], samples: int = 101) -> Guess:
    """A warm start for `problem`'s designed vehicles along `paths` (single integrators: state = position)."""
    times = np.linspace(problem.window.t0, problem.window.tf, samples)
    states = tuple(paths[v.name].position(times) for v in problem.designed)
    controls = tuple(np.vstack([np.diff(s, axis=0)[:1], np.diff(s, axis=0)]) / (times[1] - times[0]) for s in states)
    return Guess(times, states, controls)


def paths_of(plan: Plan) -> dict[str, Path]:
    return {name: plan.path(name) for name in plan.names}


def alternate(problem: DesignProblem, planner: Callable[[], object], paths: dict[str, Path], first: str = "actuator",
              rounds: int = 8, tolerance: float = 1e-4) -> tuple[list[dict], dict[str, Path]]:
    """Block-coordinate descent over the roles from `paths` (every designed vehicle's): (history, final paths).

    Stops when a stage gains less than `tolerance`: the other role was optimized for these paths just before,
    so neither role alone can improve any more.
    """
    history, best, role = [], np.inf, first
    for stage in range(2 * rounds):
        sub = role_problem(problem, role, paths)
        chosen = planner()
        chosen.setup(sub)
        plan = chosen.make_step(sub.theta, sub.window, None, sub.prior_fim, guess_from(sub, paths))
        gain = best - plan.value_hifi
        if plan.value_hifi < best:
            paths, best = {**paths, **paths_of(plan)}, plan.value_hifi
        history.append({"stage": stage + 1, "designed": role, "psi_hifi": plan.value_hifi, "status": plan.status,
                        "projected_gradient_norm": plan.info.get("projected_gradient_norm")})
        if stage >= 1 and gain < tolerance:
            break
        role = "sensor" if role == "actuator" else "actuator"
    return history, paths
