"""Robust plans of the online loop: the first plan over the case's [design.robust], a re-plan over the estimate.

The first plan. When the case has `[design.robust]` and the strategy plans its first plan for theta^0 (the
interlaced and open-loop strategies; the oracle plans for theta_true, which it knows, and plans nominally),
the first plan is the design `oed run` makes of the case: `oed.design.robust.optimize` with the same samples,
aggregate, `relative` and `lose` (`first_plan_is_robust`, `check_first_plan`).

A re-plan (``[online] replan_robust = true``). The estimate theta_hat after the data so far is uncertain: to
first order theta ~ N(theta_hat, inv(M)), M the Fisher information of the data so far at theta_hat (the
re-plan's prior, `oed.closedloop.stages.information_so_far`: the estimator's J^T J). The re-plan then plans
over that normal, as `oed.design.robust` plans over [design.robust]:

1. the samples (`estimate_samples`): scrambled Sobol points mapped through the normal (`oed.core.robust.
   Distribution("normal", theta_hat, inv(M))`, seed [design.robust]'s seed + the re-plan's index), truncated to
   the admissible set by rejection: the first K points of the sequence that the model admits (its range and
   kappa > 0 on the closed domain), the count of those rejected recorded. Weights equal: the sample is of the
   normal conditioned on admissibility;
2. the nominal re-plan, as without the key (the planner's polish at theta_hat, the basin rule's start);
3. the global phase on the robust cheap model of the re-plan's problem (from where the vehicles are, over the
   rest of the horizon): one cheap model per sample, each with the prior M(theta_hat), the information of the
   data so far at theta_hat for every sample (not M(theta_k): the normal is built from that same M, and the data
   are what they are; `docs/online.md`), the aggregate of [design.robust] (its `aggregate`, `alpha`, `lose`, in
   its exact epigraph form where not smooth; absolute Psi: relative scores would need a global phase per sample
   and re-plan), default "expected"; its refined optimum taken as found (sensor designs whose knots express the problem:
   `check_replan`, else refused naming `online.replan_robust`);
4. the choice: both candidates scored by the exact aggregate over the samples (`oed.design.robust.score`); the
   better adopted. So a robust re-plan's in-sample value is never above the nominal re-plan's.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from typing import TYPE_CHECKING

import numpy as np

from oed.cases.online_table import DEFAULT_REPLAN_SAMPLES  # noqa: F401 (its old home)
from oed.core.robust import Aggregate, Distribution, RobustSpec, Samples
from oed.design import robust as robust_design
from oed.design.robust import finite_list, finite_or_none, format_value
from oed.design import search  # as a module: as the basin rule's
from oed.design.multistart import AsFound, as_found, knots_cannot_express
from oed.errors import InputError, SolverError

if TYPE_CHECKING:
    from oed.core.geometry import Window
    from oed.core.problem import DesignProblem
    from oed.design.planner import Plan

__all__ = ["DEFAULT_REPLAN_SAMPLES", "MAX_DRAWS", "RobustReplanning", "check_first_plan", "check_replan",
           "estimate_samples", "first_plan_is_robust"]

log = logging.getLogger("oed")

#: rejection's budget: at most this many times K Sobol points drawn for K admissible ones
MAX_DRAWS = 64


def first_plan_is_robust(problem: "DesignProblem", theta) -> bool:
    """Whether the first plan, made for `theta`, is robust: the case has [design.robust] and theta is theta^0."""
    return problem.robust is not None and np.array_equal(np.asarray(theta, dtype=float),
                                                         np.asarray(problem.theta, dtype=float))


def check_first_plan(problem: "DesignProblem", planner, search_options) -> None:
    """The refusals of `oed.design.robust.optimize` (a planner that cannot polish a robust design, no global
    phase), before any solve."""
    robust_design.check_planner(problem, planner, search_options)


def check_replan(problem: "DesignProblem") -> None:
    """InputError naming online.replan_robust where a robust re-plan cannot take the global phase's optimum as
    found (designed actuators, or knots that do not express the problem), before any solve."""
    if problem.moves_the_source:
        raise InputError("online.replan_robust", "robust re-plans need sensor designs (the global phase's own "
                         "polish); this problem designs actuators")
    why = knots_cannot_express(problem)
    if why is not None:
        raise InputError("online.replan_robust", f"robust re-plans need the global phase's own polish "
                         f"(velocity-controlled sensors in box regions, no minimum distance): here {why}")


def estimate_samples(model, theta_hat, information, count: int, seed: int) -> tuple[Samples, int, np.ndarray]:
    """(K admissible samples of N(theta_hat, inv(information)), how many were rejected, the covariance): the
    first `count` points of the scrambled Sobol sequence mapped through the normal that the model admits (module
    docstring). SolverError when the information is singular or fewer than `count` of `MAX_DRAWS` x count points
    are admissible."""
    information = np.asarray(information, dtype=float)
    theta_hat = np.asarray(theta_hat, dtype=float)
    sign, _ = np.linalg.slogdet(information)
    if sign <= 0 or not np.all(np.isfinite(information)):
        raise SolverError("the information of the data so far is singular: no normal distribution of the estimate")
    cov = np.linalg.inv(information)
    cov = (cov + cov.T) / 2
    normal = Distribution("normal", mean=theta_hat, cov=cov)
    draws = count
    while True:
        points = normal.draw(draws, seed).thetas  # the same seed: the first points of a longer draw are these
        kept = [i for i, theta in enumerate(points) if _admitted(model, theta)]
        if len(kept) >= count:
            rejected = kept[count - 1] + 1 - count  # inadmissible points before the K-th admissible one
            return Samples(points[kept[:count]], np.full(count, 1.0 / count)), rejected, cov
        if draws >= MAX_DRAWS * count:
            raise SolverError(f"only {len(kept)} of {draws} samples of the estimate's normal distribution are "
                              f"admissible (kappa > 0): fewer than the {count} asked for")
        draws *= 2


def _admitted(model, theta) -> bool:
    try:
        model.check_theta(theta, "sample")
        model.check_admissible(theta, "sample")
    except InputError:
        return False
    return True


@dataclasses.dataclass(frozen=True)
class RobustReplanning:
    """The robust re-plan (module docstring): `samples` per re-plan, the aggregate and lost sets of the case's
    [design.robust] (or "expected"), Sobol seeded by `seed` + the re-plan's index."""

    samples: int
    aggregate: Aggregate
    lose: int = 0
    seed: int = 0

    @classmethod
    def of(cls, problem: "DesignProblem", samples: int) -> "RobustReplanning":
        spec = problem.robust
        if spec is None:
            return cls(samples, Aggregate("expected"))
        return cls(samples, spec.aggregate, spec.lose, spec.seed)

    def step(self, here: "DesignProblem", index: int, theta, window: "Window", prior, data_information,
             nominal: "Plan | None", options) -> tuple["Plan | None", dict]:
        """(the plan to adopt: the robust candidate or `nominal`, whichever scores better over the samples; the
        record). `here`: the re-plan's problem from where the vehicles are; `prior`: the plan's prior (the data's
        information, plus what the vehicles gather meanwhile with latency); `data_information`: the data's, whose
        inverse is the normal's covariance."""
        clock = time.perf_counter()
        samples, rejected, cov = estimate_samples(here.model, theta, data_information, self.samples,
                                                  self.seed + index)
        spec = RobustSpec(Distribution("normal", mean=np.asarray(theta, dtype=float), cov=cov), self.samples,
                          self.seed + index, self.aggregate, False, self.lose, None, samples)
        problem = dataclasses.replace(here.at(theta, window), prior_fim=prior, robust=spec)
        note = ""
        try:
            phase = search.global_phase(problem, options)
        except (SolverError, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:  # the nominal re-plan, noted
            phase, note = None, f"the robust global phase failed ({type(exc).__name__}: {exc})"
        candidates: list[tuple[str, Plan]] = []
        if phase is not None and phase.refined is not None:
            found = as_found(problem.nominal(), AsFound(phase.refined, phase.refined_report.converged,
                                                         phase.refined_report.iterations, phase.refined_report.message))
            if found.optimal:
                candidates.append(("robust", found))
        nominal_score = None
        if nominal is not None and nominal.optimal:
            nominal_score = robust_design.score(problem, nominal.trajectories)
        scored = [(robust_design.score(problem, plan.trajectories), name, plan) for name, plan in candidates]
        if nominal_score is not None:
            scored.append((nominal_score, "nominal", nominal))
        record = {"distribution": "normal", "samples": samples.to_dict(), "rejected": rejected,
                  "aggregate": self.aggregate.describe(), "lose": self.lose,
                  "nominal_value": None if nominal_score is None else finite_or_none(nominal_score.value),
                  "nominal_per_sample": None if nominal_score is None else finite_list(nominal_score.per_sample),
                  "note": note}
        if not scored:
            record.update(value=None, per_sample=None, kept_nominal=False,
                          seconds=round(time.perf_counter() - clock, 4))
            return None, record
        best, name, plan = min(scored, key=lambda s: s[0].value)
        record.update(value=finite_or_none(best.value), per_sample=finite_list(best.per_sample),
                      kept_nominal=name == "nominal",
                      seconds=round(time.perf_counter() - clock, 4))
        return plan, record


def describe(record: dict) -> str:
    """One line of a robust re-plan: its aggregate against the nominal re-plan's on the same samples."""
    nominal = record.get("nominal_value")
    return (f"robust {record['aggregate']} of Psi over {len(record['samples']['weights'])} samples of the "
            f"estimate's normal ({record['rejected']} inadmissible rejected): {format_value(record.get('value'))} "
            f"(the nominal re-plan: {format_value(nominal)})"
            f"{'; kept the nominal re-plan' if record.get('kept_nominal') else ''}")

