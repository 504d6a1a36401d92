"""The global phase of a design: many seeded starts on a cheap model, local optima clustered, the landscape.

Every planner is local; the design problems here have many local optima. Ahead of the planner's full-fidelity
polish (`oed.design.optimize`), `global_phase` searches on a model cheap enough for hundreds of local
optimizations and exact enough to rank designs (`oed.design.search_models`):

- actuator designs with given sensors: the model's `SourceResponse` (`PDEModel.source_response`: g at the
  sensors as a function of the sources' positions, e.g. response kernels from one adjoint sweep);
- sensor designs: the PDE solution itself, solved once (the designed sensors do not change the field), its
  spline evaluated at the sensors with its exact spatial derivatives (`oed.core.gradients.criterion_gradient`).

Both give Psi and its exact gradient over the path knots. The variables are the knots of every designed
vehicle at K + 1 equally spaced times of the window (the path linear between knots, the control constant on each
interval), under the exact linear constraints of a velocity-controlled vehicle: per-axis speed bounds on knot
differences and the region's box on every knot (which keeps the whole path inside). In a region that is not
a box (a polygon domain, obstacles) every start and optimum is made admissible by halting where a segment would
leave it (`Domain.hold_inside`); the walls themselves, minimum distances and keep-out discs are left to the polish.

Starts (`SearchOptions.starts`, seeded): random feasible walks (piecewise-constant controls), lines, circles and
spirals about the sensors or the domain's centre, the best static positions on a grid, and for two or more
actuators the stacked start (all on one path). The screening runs on a coarser control grid
(`SearchOptions.screen_segments`, 10): every start gets a few SLSQP iterations (`first_iterations`, 3) on a
coarser one still (`first_segments`, 5), the best `followed` (20) of them `iterations` (15) more on the screening
grid; an SLSQP iteration's cost is its QP subproblem and an evaluation or two of the cheap model, so both the
coarser grids and the stopped starts save. The screened optima are grouped,
the best groups converged on the screening grid (SLSQP to its tolerance) and the best distinct optimum hopped
from there (perturbed, re-optimized, kept when better); the best distinct few are converged on the K segments;
then the optima are clustered by criterion and path distance (`Landscape`: the followed starts' basins). The best distinct few become the planner's starts (`Guess`, `exact`), on a control grid whose
refinement (K -> 2K, re-optimized) is checked and stated (`Landscape.refinement`). The knots and their
constraints are `oed.design.knots`; the records of what was found and the one clustering, `oed.design.landscape`.

(Over 400 lines: the starts, the screening, the convergence and the refinement are the stages of one search that
share its options and its cheap model; the cheap models are `oed.design.search_models`.)
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from oed._moved import moved_name
from oed.core.validate import integer, number
from oed.core.geometry import Window
from oed.core.problem import DesignProblem
from oed.core.robust import epigraph_minimize
from oed.design.knots import Knots, check_segments, knots_memory  # noqa: F401 (importable from here too)
from oed.design.landscape import (Found, Landscape, Optimum, Refinement, cluster,  # noqa: F401 (importable from here)
                                  path_distance)
from oed.design.planner import Guess
from oed.design.search_models import CheapModel, cheap_model

log = logging.getLogger("oed")

WHERE = "search"
KINDS = ("walk", "line", "circle", "spiral", "static")
CONVERGE_ITERATIONS = 500  # optima reached from other optima, not counted as starts of a basin
CONVERGE_FTOL = 1e-8  # SLSQP's goal on Psi when converging an optimum: far below psi_tolerance, the polish does the rest
#: the most seeded starts: each is a few SLSQP iterations on the cheap model (about 10-100 ms), so 10^4 starts
#: are already hours of screening, and every start's knots are held until it is screened
MAX_STARTS = 10_000


@dataclass(frozen=True)
class SearchOptions:
    """Settings of the global phase; every count seeded and reproducible."""

    starts: int = 200  # seeded starts, each locally optimized on the cheap model
    seed: int = 0
    segments: int = 20  # K: intervals of constant control per vehicle
    screen_segments: int = 10  # the screening's coarser control grid (its SLSQP subproblems ~4x smaller than on K)
    first_segments: int = 5  # the first round's grid, coarser still (its QP subproblems ~1/4 of those on 10) ...
    first_iterations: int = 3  # ... and its SLSQP iterations of every start ...
    followed: int = 20  # ... after which the best this many go on, on the screening grid, ...
    iterations: int = 15  # ... for this many more SLSQP iterations (Psi within ~1e-2 of their local optimum)
    converge: int = 4  # groups of screened optima converged (SLSQP to its tolerance), then distinct optima on K
    hop_from: int = 1  # distinct optima basin hopping starts from
    hops: int = 3  # perturbations tried from each
    polish: int = 3  # distinct optima handed to the planner, at most ...
    polish_within: float = 0.05  # ... and only those whose cheap Psi is within this of the best one (absolute):
    # far above the cheap model's error (1e-5) and the control grid's (`Landscape.refinement`, ~1e-3), so an
    # optimum left out cannot overtake the best in the polish
    psi_tolerance: float = 1e-3  # two optima with Psi this close (absolute) ...
    path_tolerance: float = 0.05  # ... and paths this close (max over knots) are one optimum
    refine_tolerance: float = 1e-3  # the control grid is refined while K -> 2K changes Psi by more

    def __post_init__(self):
        for name, low in (("starts", 1), ("segments", 1), ("screen_segments", 1), ("first_segments", 1),
                          ("first_iterations", 1),
                          ("followed", 1), ("iterations", 1), ("converge", 1), ("hop_from", 0), ("hops", 0),
                          ("polish", 1)):
            if name != "starts":
                integer(getattr(self, name), f"{WHERE}.{name}", low=low)
        integer(self.starts, f"{WHERE}.starts", low=1, high=MAX_STARTS,
                note="each start is a few SLSQP iterations on the cheap model")
        integer(self.seed, f"{WHERE}.seed", low=0)
        for name, meaning in (("psi_tolerance", "two optima this close in Psi are one"),
                              ("path_tolerance", "two optima this close in their paths are one"),
                              ("refine_tolerance", "the grid is refined while Psi changes by more")):
            number(getattr(self, name), f"{WHERE}.{name}", 0, low_open=True, high=1, high_open=True, note=meaning)
        number(self.polish_within, f"{WHERE}.polish_within", low=0, note="a large one: all of `polish`")


# -- starts --------------------------------------------------------------------------

def seed_knots(problem: DesignProblem, space: Knots, options: SearchOptions, model: CheapModel) -> list[tuple[str, np.ndarray]]:
    """`options.starts` feasible starts (kind, knots), reproducible from `options.seed`."""
    rng = np.random.default_rng(options.seed)
    lower, upper = space.lower.reshape(space.shape), space.upper.reshape(space.shape)
    lo, hi = lower[:, 1], upper[:, 1]  # the region of each vehicle
    centre = (lo + hi) / 2
    tau = (space.times - space.times[0]) / max(space.times[-1] - space.times[0], 1e-12)
    vmax = np.array([np.min(np.abs(np.r_[v.dynamics.control_bounds.lower, v.dynamics.control_bounds.upper]))
                     for v in space.vehicles])
    horizon = space.times[-1] - space.times[0]
    anchors = [centre[0]] + [v.start() for v in problem.of_role("sensor") if not v.designed]
    statics = best_static(space, model, rng)
    stackable = [j for j, v in enumerate(space.vehicles) if v.role == "actuator"]
    out = []
    for s in range(options.starts):
        kind = KINDS[s % len(KINDS)]
        knots = np.empty(space.shape)
        for j in range(space.n):
            start = rng.uniform(lo[j], hi[j])
            if kind == "walk":
                steps = rng.uniform(space.speed_low[j], space.speed_high[j]) * rng.uniform(0.3, 1.0)
                knots[j] = start + np.vstack([np.zeros(space.d), np.cumsum(steps, axis=0)])
            elif kind == "line":
                direction = rng.normal(size=space.d)
                speed = rng.uniform(0.2, 1.0) * vmax[j]
                knots[j] = start + np.outer(tau * horizon * speed, direction / np.linalg.norm(direction))
            elif kind in ("circle", "spiral"):
                anchor = np.asarray(anchors[rng.integers(len(anchors))], dtype=float)
                r0 = rng.uniform(0.05, 0.4)
                r1 = r0 if kind == "circle" else rng.uniform(0.02, 0.45)
                radius = r0 + (r1 - r0) * tau
                turns = rng.uniform(0.1, 1.0) * vmax[j] * horizon / (2 * math.pi * max(r0, r1))
                angle = rng.uniform(0, 2 * math.pi) + rng.choice([-1, 1]) * 2 * math.pi * turns * tau
                knots[j] = anchor + np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])[:, :space.d]
            else:  # static: at rest near one of the best static positions
                knots[j] = statics[rng.integers(len(statics))] + rng.normal(scale=0.02, size=space.d)
        if len(stackable) > 1 and s % 4 == 3:  # the stacked start: every actuator on the first one's path
            kind = f"{kind}, stacked"
            for j in stackable[1:]:
                knots[j] = knots[stackable[0]]
        out.append((kind, space.feasible(knots)))
    return out


def best_static(space: Knots, model: CheapModel, rng, grid: int = 9, keep: int = 5) -> np.ndarray:
    """The `keep` best positions of one vehicle at rest on a grid over its region (the others at the centre)."""
    lower, upper = space.lower.reshape(space.shape)[0, 1], space.upper.reshape(space.shape)[0, 1]
    axes = [np.linspace(lower[c], upper[c], grid + 2)[1:-1] for c in range(space.d)]
    candidates = np.array(np.meshgrid(*axes, indexing="ij")).reshape(space.d, -1).T
    centre = (space.lower.reshape(space.shape)[:, 1] + space.upper.reshape(space.shape)[:, 1]) / 2
    scores = []
    for p in candidates:
        knots = np.repeat(centre[:, None, :], space.segments + 1, axis=1)
        knots[0] = p
        scores.append(model.value_and_gradient(space.times, space.feasible(knots))[0])
    return candidates[np.argsort(scores)[:keep]]


# -- local optimization ------------------------------------------------------------------

def local_optimum(model: CheapModel, space: Knots, knots: np.ndarray, iterations: int,
                  ftol: float = CONVERGE_FTOL, report: dict | None = None) -> tuple[float, np.ndarray, bool]:
    """SLSQP on the knots from `knots`, exact speed rows and box bounds: (Psi, knots, whether SLSQP converged);
    `report`, if given, receives SLSQP's iterations and message.

    SLSQP asks for the value and the gradient at the same point: both come from one evaluation of the cheap
    model, and the start's and the end's evaluations are reused rather than repeated."""
    from scipy.optimize import minimize  # deferred: scipy.optimize takes about a second to import

    if _WATCH is not None:
        _WATCH.check()
    seen: dict = {}  # the last points evaluated: bytes of the free knots -> (value, gradient in them)
    free = space.free

    def evaluate(z):
        key = z.tobytes()
        if key not in seen:
            if len(seen) >= 3:
                del seen[next(iter(seen))]
            # clipped into the box: an SLSQP step may leave a bound it was not given (the model has no field
            # outside the region); every step that keeps the speed rows keeps them, so this is the identity
            knots = np.clip(space.full(z), space.lower.reshape(space.shape), space.upper.reshape(space.shape))
            value, grad = model.value_and_gradient(space.times, knots)
            seen[key] = (value if math.isfinite(value) else 1e30, grad.ravel()[free])
        return seen[key]

    jacobian, offset = space.jacobian, space.offset
    constraints = [{"type": "ineq", "fun": lambda z: jacobian @ z + offset, "jac": lambda z: jacobian}]
    start = space.feasible(knots)
    z0 = np.ascontiguousarray(start.ravel()[free])
    start_value = evaluate(z0)[0]
    options = {"maxiter": iterations, "ftol": ftol}
    if getattr(model, "epigraph", False):  # a non-smooth robust aggregate: its exact epigraph form
        result = _epigraph_optimum(model, space, z0, constraints, options)
    else:
        result = minimize(lambda z: evaluate(z)[0], z0, jac=lambda z: evaluate(z)[1], method="SLSQP",
                          bounds=space.bounds, constraints=constraints, options=options)
    if report is not None:
        report.update(iterations=int(result.nit), message=str(result.message), converged=bool(result.success))
    z = space.feasible(np.clip(space.full(result.x).ravel(), space.lower, space.upper))
    value = evaluate(np.ascontiguousarray(z.ravel()[free]))[0]
    if not value <= start_value:  # SLSQP may stop on a worse point; keep the start then
        z, value = start, start_value
    if _WATCH is not None:
        _WATCH.saw(value, space.times, z)
    return float(value), z, bool(result.success)


def _epigraph_optimum(model, space: Knots, z0: np.ndarray, constraints: list, options: dict):
    """SLSQP on the epigraph form of the robust model's aggregate (`oed.core.robust.epigraph_minimize`) over the
    free knots: every sample's and lost set's Psi a constraint row, its gradient the row's Jacobian."""
    free, shape = space.free, space.shape
    lower, upper = space.lower.reshape(shape), space.upper.reshape(shape)

    def per_sample(z):  # clipped into the box as `local_optimum` evaluates
        psi, grads = model.per_sample(space.times, np.clip(space.full(z), lower, upper))
        return psi, grads.reshape(psi.shape + (-1,))[..., free]

    return epigraph_minimize(per_sample, z0, model.weights, model.aggregate, model.reference, space.bounds,
                             constraints, options)


def _optimize_starts(model: CheapModel, space: Knots, starts: list, iterations: int) -> list[Found]:
    return [Found(*local_optimum(model, space, knots, iterations)[:2], kind) for kind, knots in starts]


def screen(model: CheapModel, first_space: Knots, space: Knots, starts: list, options: SearchOptions,
           client) -> tuple[list, list]:
    """Every start's first SLSQP iterations on `first_space`, then the best `followed` of them on for
    `iterations` more on `space`: (followed results, the others' results), each a `Found`. A start's
    iterations cost one or two evaluations of the cheap model and one SLSQP subproblem each; most starts show
    within their first few which basins they can reach, so the budget goes to those that look best."""
    if options.followed >= len(starts):  # every start followed: no reason to stop them after their first
        return _fan_out(model, space, [(kind, first_space.on(space, k)) for kind, k in starts], options.iterations,
                        client), []
    first = _fan_out(model, first_space, starts, options.first_iterations, client)
    order = sorted(range(len(first)), key=lambda i: first[i].psi)  # stable: ties keep the seeded order
    chosen = sorted(order[:options.followed])
    followed = _fan_out(model, space, [(first[i].kind, first_space.on(space, first[i].knots)) for i in chosen],
                        options.iterations, client)
    return followed, [first[i] for i in sorted(order[options.followed:])]


# -- the phase -------------------------------------------------------------------------

@dataclass(frozen=True)
class RefinedReport:
    """SLSQP's run that converged the best optimum on the refined control grid (2K segments)."""

    segments: int
    psi: float
    iterations: int
    message: str
    converged: bool


@dataclass
class GlobalPhase:
    """The landscape and the starts it hands to the planner."""

    landscape: Landscape
    guesses: list  # `oed.design.planner.Guess`, best first
    exact: bool = False  # the cheap model is the high-fidelity one (sensor designs): its optima are the problem's
    refined: object = None  # `oed.design.planner.Guess`: the best optimum converged on the refined grid (2K segments)
    refined_report: RefinedReport | None = None  # its SLSQP iterations, message, whether it converged


class PhaseStopped(Exception):
    """A stop request (the first Ctrl-C) met in the global phase: raised before its next local optimization, with
    the best path found so far (`best`: (Psi, times, knots), None if none finished) and how many finished."""

    def __init__(self, best, finished: int):
        super().__init__("the global phase was stopped")
        self.best, self.finished = best, finished


class _Watch:
    """The running phase's stop request, asked before each local optimization, and its best path so far."""

    def __init__(self, should_stop):
        self.should_stop, self.best, self.finished = should_stop, None, 0

    def check(self) -> None:
        if self.should_stop is not None and self.should_stop():
            raise PhaseStopped(self.best, self.finished)

    def saw(self, value: float, times: np.ndarray, knots: np.ndarray) -> None:
        self.finished += 1
        if math.isfinite(value) and (self.best is None or value < self.best[0]):
            self.best = (float(value), np.array(times), np.array(knots))


_WATCH: _Watch | None = None  # the watch of the phase running in this process (set by `global_phase`)


def global_phase(problem: DesignProblem, options: SearchOptions, theta=None, window: Window | None = None,
                 prior=None, client=None, should_stop=None) -> GlobalPhase | None:
    """Seeded starts on the cheap model, locally optimized, hopped from, clustered; None (logged) when the
    problem has no cheap model. `client`: a `distributed.Client` to fan the starts out on (same result).
    `should_stop()` is asked before every local optimization: once true, `PhaseStopped` is raised with the best
    path so far (the optimization under way finishes first)."""
    global _WATCH
    previous, _WATCH = _WATCH, _Watch(should_stop)
    try:
        return _global_phase(problem, options, theta, window, prior, client)
    finally:
        _WATCH = previous


def _global_phase(problem: DesignProblem, options: SearchOptions, theta, window, prior, client) -> GlobalPhase | None:
    clock = time.perf_counter()
    theta = problem.theta if theta is None else np.asarray(theta, dtype=float)
    window = window or problem.window
    prior = problem.prior_fim if prior is None else prior
    model, description = cheap_model(problem, theta, window, prior)
    if model is None:
        log.info(f"global phase skipped: {description}")
        return None
    check_segments(problem, options.segments)
    coarse = Knots(problem, window, min(options.screen_segments, options.segments))
    first_grid = Knots(problem, window, min(options.first_segments, coarse.segments))
    space = Knots(problem, window, options.segments)
    screening = model.for_screening()
    starts = seed_knots(problem, first_grid, options, screening)
    log.info(f"global phase: {len(starts)} starts on the cheap model ({description}), screened on "
             f"{first_grid.segments} then {coarse.segments} segments")
    followed, screened_out = screen(screening, first_grid, coarse, starts, options, client)
    roles = tuple(v.role for v in problem.designed)
    merged = _distinct_optima(model, screening, coarse, space, followed, roles, options)
    best = merged[0]
    fine, fine_best, report = _refine(problem, window, model, space, best, options)
    refinement = Refinement(options.segments, best.psi, report.psi, abs(best.psi - report.psi),
                            abs(best.psi - report.psi) <= options.refine_tolerance)
    landscape = Landscape(len(starts), tuple(merged), description, problem.criterion.name,
                          time.perf_counter() - clock, refinement, asdict(options), len(followed),
                          min((r.psi for r in screened_out), default=math.inf))
    log.info(landscape.describe())
    return GlobalPhase(landscape, _polished_guesses(merged, options), model.exact, knots_guess(fine.times, fine_best),
                       report)


def _distinct_optima(model: CheapModel, screening: CheapModel, coarse: Knots, space: Knots, followed: list[Found],
                     roles: tuple[str, ...], options: SearchOptions) -> list[Optimum]:
    """The followed optima grouped loosely, the best groups converged and hopped from on the screening grid
    (its SLSQP subproblems are the cheap ones), grouped again; the best distinct few converged on the K
    segments, best first. A basin's count is the number of followed starts whose screening ended in a group
    that converged to it."""
    def lifted(knots):  # a screened path on the K segments
        return coarse.on(space, knots)

    groups = cluster(followed, coarse.times, roles, 10 * options.psi_tolerance, 2 * options.path_tolerance)
    coarse_converged = []
    for g in groups[:options.converge]:
        value, knots, success = local_optimum(screening, coarse, g.knots, CONVERGE_ITERATIONS)
        coarse_converged.append(Found(value, knots, g.kinds[0], success, g.count))
    rest = [Found(g.psi, lifted(g.knots), g.kinds[0], False, g.count) for g in groups[options.converge:]]
    hopped = _hops(screening, coarse, cluster(coarse_converged, coarse.times, roles, options.psi_tolerance,
                                               options.path_tolerance), options)
    coarse_optima = cluster(coarse_converged + hopped, coarse.times, roles, options.psi_tolerance,
                            options.path_tolerance)
    converged = []
    for o in coarse_optima[:options.converge]:
        value, knots, success = local_optimum(model, space, lifted(o.knots), CONVERGE_ITERATIONS)
        converged.append(Found(value, knots, o.kinds[0], success, o.count))
    rest += [Found(o.psi, lifted(o.knots), f"{o.kinds[0]}, on {coarse.segments} segments", False, o.count)
             for o in coarse_optima[options.converge:]]
    merged = cluster(converged, space.times, roles, options.psi_tolerance, options.path_tolerance)
    merged += cluster(rest, space.times, roles, options.psi_tolerance, options.path_tolerance)
    merged.sort(key=lambda o: o.psi)
    return merged


def _refine(problem: DesignProblem, window: Window, model: CheapModel, space: Knots, best: Optimum,
            options: SearchOptions) -> tuple[Knots, np.ndarray, RefinedReport]:
    """The best optimum converged again on twice the segments: the refined grid, its knots, SLSQP's report."""
    fine, fine_knots = space.refined(problem, window, best.knots)
    report = {}
    value, knots, _ = local_optimum(model, fine, fine_knots, CONVERGE_ITERATIONS, report=report)
    return fine, knots, RefinedReport(fine.segments, value, report["iterations"], report["message"],
                                      report["converged"])


def _polished_guesses(merged: list[Optimum], options: SearchOptions) -> list:
    """The planner's starts: the best `polish` distinct optima within `polish_within` of the best one."""
    best = merged[0]
    polished = [o for o in merged[:options.polish] if o.psi <= best.psi + options.polish_within]
    if len(polished) < min(options.polish, len(merged)):
        log.info(f"polishing {len(polished)} of the distinct optima: the others' cheap Psi lies more than "
                 f"polish_within = {options.polish_within:g} above the best")
    return [knots_guess(o.times, o.knots, polish_only=True) for o in polished]


def _hops(model: CheapModel, space: Knots, optima: list[Optimum], options: SearchOptions) -> list[Found]:
    """Basin hopping from the best `hop_from` optima: perturb, screen, converge only a trial that screens near
    or below the optimum it came from, go on from it when better. The converged trials (counting no start)."""
    rng = np.random.default_rng(options.seed + 1)
    hopped = []
    for optimum in optima[:options.hop_from]:
        current_value, current = optimum.psi, optimum.knots
        for _ in range(options.hops):
            trial = space.feasible(current + rng.normal(scale=0.08, size=space.shape))
            value, knots, _ = local_optimum(model, space, trial, options.iterations)
            if value > current_value + 10 * options.psi_tolerance:
                continue  # screened well above where it hopped from: another, worse basin
            value, knots, success = local_optimum(model, space, knots, CONVERGE_ITERATIONS)
            hopped.append(Found(value, knots, "hop", success, 0))
            if value < current_value:
                current_value, current = value, knots
    return hopped


def knots_guess(times: np.ndarray, knots: np.ndarray, polish_only: bool = False):
    """The planner's `Guess` of paths through `knots` (N, K+1, d): states at the knots, the constant control of
    each interval (the first repeated at t0); `polish_only`: a global-phase optimum the planner only polishes."""
    states = tuple(np.array(k) for k in knots)
    dt = np.diff(times)
    controls = tuple(np.vstack([np.diff(k, axis=0)[:1] / dt[0], np.diff(k, axis=0) / dt[:, None]]) for k in knots)
    return Guess(times, states, controls, exact=True, polish_only=polish_only)


def _fan_out(model: CheapModel, space: Knots, starts: list, iterations: int, client) -> list:
    """The local optimizations of every start, here or as Dask tasks in chunks (the same numbers either way)."""
    if client is None:
        return _optimize_starts(model, space, starts, iterations)
    chunk = max(1, len(starts) // (4 * max(1, len(client.scheduler_info().get("workers", {})))))
    # hash=False: a key of its own per call; a second scatter of the same model (the followed round) must not reuse
    # the key of the first, which the scheduler may be releasing meanwhile ("lost dependencies")
    model_future, space_future = client.scatter([model, space], broadcast=True, hash=False)
    futures = [client.submit(_optimize_starts, model_future, space_future, starts[i:i + chunk], iterations, pure=False)
               for i in range(0, len(starts), chunk)]
    out = []
    for f in futures:  # in submission order: the same list as without a client
        if _WATCH is not None:
            _WATCH.check()  # (the futures not yet gathered are dropped with the client)
        done = f.result()
        out.extend(done)
        for found in done if _WATCH is not None else ():
            _WATCH.saw(found.psi, space.times, found.knots)
    return out


def __getattr__(name: str):
    """The names that moved on from here (`oed._moved.MOVED_NAMES`), with a warning naming their new place."""
    return moved_name(__name__, name)
