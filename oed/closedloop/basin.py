"""The basin rule of an online re-plan: a typed policy (`BasinOptions`, a strategy's `[online.strategy]` table)
and the rule at work (`BasinRule.step`).

A warm re-plan stays in the basin of the plan it starts from. A strategy whose `basin_rule` is a policy (the
interlaced one, unless ``basin = "warm"``) may change basin at each re-plan: a small cheap global phase
(`oed.design.search.global_phase`) from where the vehicles are, over the rest of the horizon, at the new
estimate, with the information so far as prior; when the warm plan's criterion there (its rest of the
horizon, at high fidelity) is behind the global phase's best by more than `basin_threshold`, the polish starts
from that best instead of the warm plan. The global phase runs only when the estimate has moved by more than
`basin_trigger` since the last one ran (`relative_change`); otherwise the re-plan is warm. The global phase's
settings are the case's (`oed.closedloop.experiment.replan_search`: ``[online.search]``), its starts, grid and
seed the policy's. Each re-plan's `PlanRecord.basin` says what the rule saw and did.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from oed.core.validate import choice, integer, number
from oed.closedloop.records import BasinRecord
from oed.core.geometry import Path, Window
from oed.core.problem import Trajectories
from oed.design import search  # as a module: a test stands in for its global phase
from oed.errors import InputError, SolverError

if TYPE_CHECKING:
    from oed.core.problem import DesignProblem
    from oed.design.planner import Guess, Plan

__all__ = ["BASIN_RULES", "BasinOptions", "BasinRule", "problem_from", "relative_change"]

BASIN_RULES = ("global", "warm")
WHERE = "online.strategy"


def relative_change(theta, before) -> float:
    """max_i |theta_i - before_i| / max(|theta_i|, |before_i|) (0 where both are 0): how far an estimate moved."""
    theta, before = np.asarray(theta, dtype=float), np.asarray(before, dtype=float)
    scale = np.maximum(np.abs(theta), np.abs(before))
    change = np.abs(theta - before)
    return float(np.max(np.where(scale > 0, change / np.where(scale > 0, scale, 1.0), 0.0), initial=0.0))


@dataclass(frozen=True)
class BasinOptions:
    """How a re-plan may change basin: the typed policy of a strategy that re-plans ([online.strategy] table).

    `basin = "global"` (the default): at every re-plan a cheap global phase runs from where the vehicles are,
    over the rest of the horizon, at the new estimate, with the information so far as prior; when the plan
    the re-plan would start from (the last one made) has a criterion, over its rest of the horizon at the new
    estimate at high fidelity, higher than the global phase's best by more than `basin_threshold` (in units of
    the criterion: for Psi_D = -log det M, 0.01 is det M 1% larger), the polish starts from that best, else
    warm as before. Where the problem has no cheap model (`oed.design.search_models`), the re-plan is warm (logged).
    `basin = "warm"`: always warm (the paper's scheme).

    A re-plan runs the global phase only when the estimate has moved by more than `basin_trigger` since the
    last one ran (the first plan's, or a re-plan's): max over the components of |theta_i - theta'_i| /
    max(|theta_i|, |theta'_i|); 0: at every re-plan. An estimate that hardly moved leaves the landscape, and so
    the best basin, where the last global phase found it; the warm re-plan then costs a tenth.

    The global phase is kept small online, so that a re-plan stays fast: `basin_starts` seeded starts (the
    offline default is 200) on `basin_segments` intervals of constant control; its other settings are the
    case's ``[online.search]`` (by default 15 SLSQP iterations each, the best 2 groups converged, no basin
    hopping: `oed.closedloop.experiment.REPLAN_SEARCH`); the seed is `basin_seed` plus the re-plan's index,
    so a run is reproducible and a resumed run the same.
    """

    basin: str = "global"
    basin_threshold: float = 0.01
    basin_starts: int = 12
    basin_segments: int = 10
    basin_seed: int = 0
    basin_trigger: float = 0.01

    def __post_init__(self):
        choice(self.basin, f"{WHERE}.basin", BASIN_RULES,
               note="global: a global phase at every re-plan may change basin; warm: always warm")
        number(self.basin_threshold, f"{WHERE}.basin_threshold", low=0,
               note="in units of the criterion: 0.01 in Psi_D is 1% in det M")
        number(self.basin_trigger, f"{WHERE}.basin_trigger", low=0,
               note="the estimate's relative change since the last global phase; 0: one at every re-plan")
        for name, low, high in (("basin_starts", 1, 10_000), ("basin_segments", 1, 1000), ("basin_seed", 0, 2**31)):
            integer(getattr(self, name), f"{WHERE}.{name}", low, high)

    @property
    def changes_basin(self) -> bool:
        """Whether a re-plan may change basin (False: always warm)."""
        return self.basin != "warm"

    def search_options(self, base: "search.SearchOptions", index: int) -> "search.SearchOptions":
        """The global phase of re-plan `index`: the case's settings `base` with this policy's starts, grid and
        seed (`basin_seed` + index)."""
        return dataclasses.replace(base, starts=self.basin_starts, seed=self.basin_seed + index,
                                   segments=self.basin_segments)


@dataclass(frozen=True)
class BasinRule:
    """The basin rule at work on a design problem: its policy and the case's re-plan global phase (`search`)."""

    policy: BasinOptions
    search: "search.SearchOptions"
    problem: "DesignProblem"

    def step(self, index: int, theta: np.ndarray, window: Window, start, prior: np.ndarray, warm: "Plan",
             last_global: np.ndarray | None) -> tuple[BasinRecord, "Plan | Guess"]:
        """(the rule's record, the start of the polish: `warm`, or the best of a fresh cheap global phase when
        `warm` is behind it by more than the threshold). `last_global`: the estimate the last global phase
        ran at (None: none ran)."""
        policy, problem = self.policy, self.problem
        clock = time.perf_counter()
        criterion = problem.criterion.name
        warm_psi = problem.recheck(warm.trajectories, theta, window, prior).criteria.get(criterion)

        def kept(note: str) -> tuple[BasinRecord, Plan]:
            return BasinRecord(policy.basin, policy.basin_threshold, warm_psi, None, None, False,
                               seconds=time.perf_counter() - clock, note=note), warm

        if last_global is not None:
            moved = relative_change(theta, last_global)
            if moved <= policy.basin_trigger:
                return kept(f"the estimate moved by {moved:.2g} since the last global phase (basin_trigger = "
                            f"{policy.basin_trigger:g}): the warm re-plan")
        try:
            here = self.problem_from(start)
        except InputError as exc:  # e.g. the vehicles closer than a minimum distance allows, to rounding
            return kept(f"the vehicles' positions make no design problem: {exc}")
        try:
            phase = search.global_phase(here, policy.search_options(self.search, index), theta=theta,
                                        window=window, prior=prior)
        except (SolverError, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:  # the warm re-plan, noted
            return kept(f"the global phase failed ({type(exc).__name__}: {exc})")
        if phase is None or not phase.landscape.optima:
            return kept("no cheap model of this problem" if phase is None else "the global phase found no optimum")
        best = phase.landscape.optima[0]
        if phase.exact:  # the cheap model is the high-fidelity one (sensor designs)
            global_psi = best.psi
        else:
            global_psi = problem.recheck(Trajectories(best.times, best.knots), theta, window,
                                         prior).criteria.get(criterion)
        if global_psi is None:
            return kept("the global phase's best is singular at high fidelity")
        gap = math.inf if warm_psi is None else warm_psi - global_psi  # a singular warm plan is behind any
        changed = gap > policy.basin_threshold
        record = BasinRecord(policy.basin, policy.basin_threshold, warm_psi, global_psi,
                             gap if math.isfinite(gap) else None, changed, phase.landscape.starts,
                             len(phase.landscape.optima), time.perf_counter() - clock)
        return record, (phase.guesses[0] if changed else warm)

    def problem_from(self, start) -> "DesignProblem":
        """The design problem with every designed vehicle starting at its state `start` (a re-plan's start)."""
        return problem_from(self.problem, start)


def problem_from(problem: "DesignProblem", start) -> "DesignProblem":
    """`problem` with every designed vehicle starting at its state `start` (a re-plan's start)."""
    vehicles, designed = [], iter(start)
    for v in problem.vehicles:
        if v.designed:
            state = np.asarray(next(designed), dtype=float)
            position = state[list(v.dynamics.position_indices)]
            v = dataclasses.replace(v, path=Path.static(position))
        vehicles.append(v)
    return problem.with_vehicles(vehicles, share_solutions=True)  # the estimator's solve serves it
