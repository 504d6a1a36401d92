"""Robust designs through the planning stack ([design.robust], `oed.core.robust`): the nominal design first,
Psi*(theta_k) where scores are relative, the global phase on the robust aggregate, the polish, the score.

`optimize(problem, planner)` is `oed.design.multistart.optimize` for a problem with `problem.robust`, else that
function itself:

1. the nominal design: the problem at theta^0 alone, optimized as any design is (it is scored on the same
   samples as the robust design, and it is one of the robust design's starts);
2. `relative = true`: the global phase at every planning sample theta_k (the nominal problem there), whose best
   optimum is Psi*(theta_k) (an upper bound on the true Psi*: a loss may be slightly negative where the robust
   search finds better than the per-sample search did; reported as found);
3. the global phase on the robust cheap model (`oed.design.search_models.RobustCheapModel`: one cheap model per
   sample and lost set, the aggregate in its exact epigraph form where it is not smooth), and SLSQP on its knots
   from the nominal design;
4. the polish: where the knots express the problem, for sensor designs (the cheap model is the high-fidelity
   one) and for `lose` (no planner plans lost vehicles; a lost actuator is re-solved at the choice, step 5) the
   global phase's own optima; otherwise the planner from each candidate, which must declare
   `Planner.plans_robust` (reduced_space does: the epigraph form's rows from per-sample adjoints);
   a planner that declares it and solves its own problem from no start (static_convex: a convex problem over
   the samples) skips steps 3-4 and plans once;
5. every candidate, the nominal design among them, scored at high fidelity by the exact aggregate (`score`);
   the best kept. So the robust design's in-sample value is never above the nominal design's.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from oed.core.validate import integer
from oed.core.fim import fisher_information
from oed.core.problem import DesignProblem, Trajectories, criteria_values
from oed.core.robust import MAX_SAMPLES, Aggregate, Samples, check_samples, combine, lost_sets
from oed.design.multistart import AsFound, DesignResult, StartReport, as_found, knots_cannot_express
from oed.design.multistart import optimize as optimize_nominal
from oed.design.planner import AS_FOUND, Plan, Planner
from oed.design.result import Polish
from oed.design.search import Knots, SearchOptions, global_phase, knots_guess, local_optimum
from oed.design.search_models import cheap_model
from oed.errors import InputError

log = logging.getLogger("oed")


@dataclass(frozen=True)
class RobustScore:
    """A design scored over samples: psi (K, L) per sample and lost set, scores s_k, the exact aggregate R."""

    aggregate: str
    value: float
    per_sample: np.ndarray
    psi: np.ndarray
    samples: Samples

    def to_dict(self) -> dict:
        return {"aggregate": self.aggregate, "value": finite_or_none(self.value),
                "per_sample": finite_list(self.per_sample),
                "psi": [finite_list(row) for row in self.psi], "samples": self.samples.to_dict()}


def sample_values(problem: DesignProblem, trajectories: Trajectories, samples: Samples | None = None) -> np.ndarray:
    """Psi (K, L) of the trajectories at high fidelity at each sample theta_k (default: the planning samples),
    without each lost set of designed vehicles (L = 1 without `lose`): a lost sensor's FIM term drops out of M,
    a lost actuator's source is off (the PDE solved again with the others: one solve per sample and set of
    actuator paths, cached by the sample's problem)."""
    spec = problem.robust
    subs = (problem.sample_problems() if samples is None else
            [problem.nominal().at(theta) for theta in samples.thetas])
    designed = [v.name for v in problem.designed]
    lost = lost_sets(len(designed), spec.lose)
    criterion = {problem.criterion.name: problem.criterion}
    out = np.empty((len(subs), len(lost)))
    for k, sub in enumerate(subs):
        sensors, actuators = sub.fleet_along(trajectories)
        actuator_names = [v.name for v in sub.vehicles if v.role == "actuator"]  # fleet_along's order
        terms = {}  # each sensor's FIM term, per set of actuators left on (by name)
        for j, gone in enumerate(lost):
            names = {designed[i] for i in gone}
            key = tuple(name for name in actuator_names if name not in names)
            on = tuple(a for a, name in zip(actuators, actuator_names) if name not in names)
            if key not in terms:
                solution = sub.solve(None, on)
                terms[key] = [fisher_information(solution, [s], sub.window) for s in sensors]
            fim = sum(t for t, s in zip(terms[key], sensors) if s.name not in names)
            if problem.prior_fim is not None:
                fim = fim + problem.prior_fim
            value = criteria_values(fim, criterion)[problem.criterion.name]
            out[k, j] = math.inf if value is None else value
    return out


def score(problem: DesignProblem, trajectories: Trajectories, samples: Samples | None = None,
          reference: np.ndarray | None = None) -> RobustScore:
    """The exact aggregate of [design.robust] of trajectories over `samples` (default: the planning ones, and
    Psi*(theta_k) found for them where scores are relative)."""
    spec = problem.robust
    drawn = spec.draw() if samples is None else samples
    if reference is None and samples is None:
        reference = problem.robust_reference
    if spec.relative and reference is None:
        raise InputError("design.robust.relative", "relative scores need Psi*(theta_k) at each sample")
    psi = sample_values(problem, trajectories, samples)
    value, _, scores = combine(psi, drawn.weights, spec.aggregate, reference if spec.relative else None)
    return RobustScore(spec.aggregate.describe(), value, scores, psi, drawn)


def fresh_samples(problem: DesignProblem, seed: int, count: int | None = None) -> Samples:
    """Samples of the case's distribution not used to plan (another seed), each checked as model.theta is."""
    if count is not None:
        count = integer(count, "evaluate.samples", 1, MAX_SAMPLES)
    seed = integer(seed, "evaluate.robust_seed", 0)
    drawn = problem.robust.draw(seed=seed, count=count)
    check_samples(drawn, problem.model, "evaluate.robust")
    return drawn


def fresh_references(problem: DesignProblem, samples: Samples, search: SearchOptions, client=None) -> np.ndarray:
    """Psi*(theta) at samples not used to plan: the global phase's best at each (for losses on held-out samples);
    `client`: one Dask task per sample (`best_at_samples`)."""
    nominal = problem.nominal()
    return best_at_samples([replace(nominal, theta=theta, cache=None) for theta in samples.thetas], search, client)


def best_psi(problem: DesignProblem, search: SearchOptions) -> float:
    """The global phase's best Psi on `problem` (its refined optimum included): Psi* at one sample."""
    phase = global_phase(problem, search)
    return min(phase.landscape.optima[0].psi, phase.refined_report.psi)


def best_at_samples(problems, search: SearchOptions, client=None) -> np.ndarray:
    """`best_psi` of each problem (one per sample theta_k), here one after the other or, with a Dask `client`,
    one task per sample, all submitted at once (the same numbers: each task is the same seeded global phase).
    A sample's global phase is its field solve (or response kernels) and a few hundred SLSQP runs on it, so a
    task per sample keeps the field on the worker that made it; its starts are not fanned out again."""
    if client is None:
        return np.array([best_psi(sub, search) for sub in problems])
    futures = [client.submit(best_psi, sub, search, pure=False) for sub in problems]
    return np.array([f.result() for f in futures])  # in sample order
def held_out(problem: DesignProblem, trajectories: Trajectories, samples: Samples,
             reference: np.ndarray | None = None, alpha: float = 0.25) -> dict:
    """A design over samples not used to plan: Psi per sample (the worst lost set where [design.robust] loses
    vehicles), its mean, worst and CVaR_alpha, and with `reference` (Psi*(theta_k)) the same of the losses."""
    psi = sample_values(problem, trajectories, samples).max(axis=1)
    out = {"samples": len(samples), "psi": finite_list(psi), **_statistics(psi, samples.weights, alpha, "")}
    if reference is not None:
        loss = psi - reference
        out.update(loss=finite_list(loss), **_statistics(loss, samples.weights, alpha, "loss_"))
    return out


def _statistics(values: np.ndarray, weights: np.ndarray, alpha: float, prefix: str) -> dict:
    return {f"{prefix}mean": finite_or_none(Aggregate("expected").value(values, weights)),
            f"{prefix}worst": finite_or_none(Aggregate("worst").value(values, weights)),
            f"{prefix}cvar_{alpha:g}": finite_or_none(Aggregate("cvar", alpha).value(values, weights))}


def check_planner(problem: DesignProblem, planner: Planner, search: SearchOptions | None) -> None:
    """InputError naming the planner when the robust problem needs a polish it cannot do; before any work."""
    solves_own = planner.plans_robust and not planner.descends_from_starts  # one plan of its own robust problem
    if search is None and (not solves_own or problem.robust.relative):
        raise InputError("design.search.enabled", "robust designs ([design.robust]) need the global phase"
                         + (" (for Psi*(theta_k) of relative scores)" if solves_own else ""))
    if problem.robust.lose and knots_cannot_express(problem) is not None:
        raise InputError("design.robust.lose", f"lose needs the global phase's own polish (velocity-controlled "
                         f"vehicles in box regions): here {knots_cannot_express(problem)}")
    if problem.robust.lose:
        _check_lost_sets(problem)
    if planner.plans_robust:
        return
    if not planner.descends_from_starts:
        raise InputError("design.planner", f"planner {type(planner).__name__} cannot plan robust designs "
                         "([design.robust]): it solves its own problem at theta^0 without the global phase")
    if own_polish(problem):
        return
    raise InputError("design.planner", f"planner {type(planner).__name__} cannot plan robust designs "
                     "([design.robust]): its transcription holds one theta; use name = \"reduced_space\" (the "
                     "exact gradient of the aggregate), or a sensor design the global phase polishes itself")


def _check_lost_sets(problem: DesignProblem) -> None:
    """InputError (design.robust.lose) when a lost set leaves no sensor, or no actuator and no field without
    them (y = 0 there: M = 0 for every design, nothing to rank); the second costs one PDE solve at theta^0."""
    designed, lose = problem.designed, problem.robust.lose
    for role in ("sensor", "actuator"):
        given = problem.of_role(role, designed=False)
        count = sum(v.role == role for v in designed)
        if given or not count or lose < count:
            continue
        if role == "actuator":
            sensors = [v.sensor() for v in problem.of_role("sensor")]
            solution = problem.solve(None, ())
            if any(np.any(solution.evaluate(s.path.position(solution.times), solution.times).g) for s in sensors):
                continue
        raise InputError("design.robust.lose", f"is {lose}: losing all {count} designed {role}s leaves "
                         + ("no sensor" if role == "sensor" else "no excitation (the field without actuators is "
                            "zero)") + f"; lose must be below {count} here")


def own_polish(problem: DesignProblem) -> bool:
    """Whether the global phase's optima need no planner: knots expressing the problem, and sensor designs (the
    cheap model is the high-fidelity one) or [design.robust] lose (no planner plans lost vehicles)."""
    lose = problem.robust is not None and problem.robust.lose > 0
    return (lose or not problem.moves_the_source) and knots_cannot_express(problem) is None


def references(problem: DesignProblem, search: SearchOptions, client=None) -> np.ndarray:
    """Psi*(theta_k): the global phase's best optimum of the nominal problem at each planning sample (with a
    Dask `client` one task per sample, `best_at_samples`)."""
    starts = problem.robust.reference_starts or search.starts
    options = SearchOptions(**{**search.__dict__, "starts": starts, "followed": min(search.followed, starts)})
    subs = problem.sample_problems()
    out = best_at_samples(subs, options, client)
    for k, (sub, value) in enumerate(zip(subs, out)):
        log.info(f"Psi*(theta_{k}) = {value:.5g} (global phase at theta = {np.round(sub.theta, 4).tolist()})")
    return out


def optimize(problem: DesignProblem, planner: Planner, *, search: SearchOptions | None = None, client=None,
             **options) -> DesignResult:
    """The robust design of `problem` (module docstring), or `oed.design.multistart.optimize` without
    [design.robust]. `options` go to the nominal run (on_start, should_stop, progress, only_start, ...)."""
    if problem.robust is None:
        return optimize_nominal(problem, planner, search=search, client=client, **options)
    check_planner(problem, planner, search)
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    nominal = optimize_nominal(problem.nominal(), planner, search=search, client=client, **options)
    timings["nominal"] = time.perf_counter() - clock
    nominal_phase = nominal.timings.get("global_phase", math.nan)
    if problem.robust.relative:
        clock = time.perf_counter()
        problem.robust_reference = references(problem, search, client)
        timings["references"] = time.perf_counter() - clock
    landscape, polish = None, Polish("planner", "the planner's own convex problem over the samples")
    clock = time.perf_counter()
    if planner.descends_from_starts:
        phase = global_phase(problem, search, client=client)
        timings["robust_global_phase"] = time.perf_counter() - clock
        landscape, polish = phase.landscape, _polish_info(problem, phase)
        candidates = _candidates(problem, phase, nominal.plan, search)
        clock = time.perf_counter()
        plans, reports = _polish(problem, planner, candidates, options.get("should_stop"))
    else:  # it solves its own robust problem from no start (static_convex): one plan, no global phase
        planner.setup(problem)
        plans = [planner.make_step(problem.theta, problem.window, None, problem.prior_fim)]
        reports = [StartReport.of(0, plans[0], "the planner's robust problem")]
    timings["polish"] = time.perf_counter() - clock
    clock = time.perf_counter()
    nominal_score = score(problem, nominal.plan.trajectories)
    scored = [(score(problem, p.trajectories), p) for p in plans]
    timings["scoring"] = time.perf_counter() - clock
    best_score, best = min(scored + [(nominal_score, nominal.plan)], key=lambda sp: sp[0].value)
    for (s, p), report in zip(scored, reports):
        log.info(f"  {report.origin}: {problem.robust.aggregate.describe()} {s.value:.5g}")
    robust = _summary(problem, best_score, nominal_score, timings, nominal_phase, best is nominal.plan)
    robust["nominal_trajectories"] = {"times": nominal.plan.times.tolist(), "positions": nominal.plan.positions.tolist()}
    log.info(describe(robust))
    result = DesignResult(best, reports, {**nominal.timings, **timings}, {}, nominal.interrupted, nominal.given,
                          landscape, nominal.error, polish=polish)
    result.robust = robust
    return result


def _candidates(problem: DesignProblem, phase, nominal: Plan, search: SearchOptions) -> list[tuple]:
    """(Guess, origin, converged) of the robust design: the global phase's refined best and distinct optima, and the
    nominal design descended on the robust cheap model (the K-segment grid)."""
    out = [(phase.refined, f"robust global optimum 1 converged on {phase.refined_report.segments} segments",
            phase.refined_report.converged)]
    out += [(g, f"robust global optimum {j + 1}", o.converged)
            for j, (g, o) in enumerate(zip(phase.guesses, phase.landscape.optima))]
    space = Knots(problem, problem.window, search.segments)
    knots = np.array([np.array([np.interp(space.times, nominal.times, nominal.positions[j][:, c])
                                for c in range(space.d)]).T for j in range(space.n)])
    model, _ = cheap_model(problem, problem.theta, problem.window, problem.prior_fim)
    value, found, converged = local_optimum(model, space, knots, 500)
    out.append((knots_guess(space.times, found), f"nominal design descended on the robust model (cheap {value:.5g})",
                converged))
    return out


def _polish(problem: DesignProblem, planner: Planner, candidates, should_stop) -> tuple[list[Plan], list]:
    """The candidates as found (own polish) or polished by the planner (with the robust objective)."""
    plans, reports = [], []
    nominal = problem.nominal()
    if not own_polish(problem):
        planner.setup(problem)
    for k, (guess, origin, converged) in enumerate(candidates):
        if should_stop is not None and should_stop():
            break
        if own_polish(problem):
            plan = as_found(nominal, AsFound(guess, converged))
            if problem.moves_the_source:  # lose: the cheap model is the response kernels or the modal model
                plan.info[AS_FOUND] = ("the robust global phase's optimum (SLSQP on the knots of its cheap model, "
                                       "per lost set of vehicles), re-checked at high fidelity, not re-planned")
        else:
            plan = planner.make_step(problem.theta, problem.window, None, problem.prior_fim, guess)
        plans.append(plan)
        reports.append(StartReport.of(k, plan, origin))
    return plans, reports


def _polish_info(problem: DesignProblem, phase) -> Polish:
    fine = phase.refined_report
    if own_polish(problem):
        return Polish("global phase", method="SLSQP on the path knots of the robust model", segments=fine.segments,
                      iterations=fine.iterations, converged=fine.converged, message=fine.message)
    return Polish("planner", "the planner's robust objective: the aggregate (its epigraph form where not smooth), "
                  "exact per-sample gradients")


def _summary(problem: DesignProblem, robust: RobustScore, nominal: RobustScore, timings: dict, nominal_phase: float,
             kept_nominal: bool) -> dict:
    spec = problem.robust
    out = {"aggregate": robust.aggregate, "value": finite_or_none(robust.value), "samples": robust.samples.to_dict(),
           "per_sample": finite_list(robust.per_sample), "nominal_value": finite_or_none(nominal.value),
           "nominal_per_sample": finite_list(nominal.per_sample), "relative": spec.relative, "lose": spec.lose,
           "psi": [finite_list(r) for r in robust.psi],
           "nominal_psi": [finite_list(r) for r in nominal.psi], "kept_nominal": kept_nominal,
           "lost_sets": [[problem.names[i] for i in gone] for gone in lost_sets(len(problem.names), spec.lose)],
           "distribution": spec.to_dict(), "seconds": {k: round(v, 3) for k, v in timings.items()},
           "nominal_global_phase_seconds": round(nominal_phase, 3)}
    if problem.robust_reference is not None:
        out["reference"] = finite_list(problem.robust_reference)
    return out


def describe(robust: dict) -> str:
    """One line: the robust design's aggregate against the nominal design's on the same samples."""
    what = "loss against Psi*" if robust.get("relative") else "Psi"
    lose = f", losing {robust['lose']}" if robust.get("lose") else ""
    worst = max(robust["per_sample"], default=math.nan, key=lambda v: -math.inf if v is None else v)
    nominal_worst = max(robust["nominal_per_sample"], default=math.nan, key=lambda v: -math.inf if v is None else v)
    return (f"robust {robust['aggregate']} of {what} over {len(robust['per_sample'])} samples{lose}: "
            f"{format_value(robust['value'])} (the nominal design: {format_value(robust['nominal_value'])}); "
            "worst sample "
            f"{format_value(worst)} (nominal {format_value(nominal_worst)})")


def finite_list(values) -> list:
    """Floats for JSON: a non-finite entry is None (design.json, a re-plan's record)."""
    return [finite_or_none(float(v)) for v in np.ravel(values)]


def finite_or_none(value):
    return float(value) if value is not None and math.isfinite(value) else None


def format_value(value) -> str:
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.5g}"
