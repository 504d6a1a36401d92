"""Robust designs: a distribution over theta, its samples, and a risk measure over the per-sample criteria.

Every design elsewhere is optimal at one guess theta^0 (eq. 9). A robust design minimizes a risk measure
R of the criterion over what is believed about theta, sampled at K points theta_k with weights w_k:

    R( s_1, ..., s_K ),   s_k = max over lost sets L of Psi(M(design, theta_k) without L) [- Psi*(theta_k)]

- `Distribution`: uniform(low, high), normal(mean, std or cov), lognormal (log theta normal: mean, std or
  cov of log theta) or given samples(points, weights); quadrature points by scrambled Sobol
  (scipy.stats.qmc) mapped through the inverse CDF, seeded.
- `Aggregate`: "expected" (sum w_k s_k, the ED-optimal design), "worst" (max_k s_k) or "cvar" (the mean of the
  worst `alpha` share of the weight). The risk measure is formed here from per-sample criterion values, so every
  criterion plugin is robust without knowing it (ROL's split of risk measure and objective).
- `relative`: s_k is the loss Psi(design, theta_k) - Psi*(theta_k) against the design optimal at theta_k
  (maximin-efficiency designs); `lose = k`: s_k is the worst over every way of losing k designed vehicles.

Gradients. "expected" is smooth. "worst", "cvar" and the max over lost sets are not: their exact values come
with a subgradient (`combine`: the coefficients dR/dPsi_{k,l} of the active samples, exact wherever the active
set is unique), and the planners (SLSQP on path knots) minimize them in their exact epigraph form
(`epigraph_minimize`): worst by min t subject to t >= s_{k,l}(z) for every sample and lost set, cvar by
Rockafellar-Uryasev's min t + (1/alpha) sum_k w_k u_k subject to u_k >= s_{k,l}(z) - t, u_k >= 0, and expected
with lost sets by min sum_k w_k t_k subject to t_k >= s_{k,l}(z): smooth constraints whose Jacobians are the
per-sample gradients. Every reported value is the exact aggregate.

(Over 400 lines: the distribution, the risk measure and its epigraph form are one definition of what a robust
design minimizes, read best together; the planners only call it.)
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from itertools import combinations

import numpy as np
from scipy.stats import norm, qmc

from oed.core.validate import choice, integer, matrix, no_unknown_keys, number, points, vector
from oed.errors import InputError

WHERE = "design.robust"
DISTRIBUTIONS = ("uniform", "normal", "lognormal", "samples")
AGGREGATES = ("expected", "worst", "cvar")
KEYS = {"distribution", "low", "high", "mean", "std", "cov", "points", "weights", "samples", "seed", "aggregate",
        "alpha", "relative", "lose", "reference_starts"}
DEFAULT_SAMPLES = 16
MAX_SAMPLES = 4096


@dataclass(frozen=True)
class Samples:
    """Quadrature of a distribution: points theta_k (K, m) and weights w_k (K,) that sum to 1."""

    thetas: np.ndarray
    weights: np.ndarray

    def __len__(self) -> int:
        return len(self.weights)

    def to_dict(self) -> dict:
        return {"thetas": self.thetas.tolist(), "weights": self.weights.tolist()}


@dataclass(frozen=True)
class Distribution:
    """What is believed about theta: `kind` in DISTRIBUTIONS and its parameters (arrays, validated)."""

    kind: str
    low: np.ndarray | None = None
    high: np.ndarray | None = None
    mean: np.ndarray | None = None
    cov: np.ndarray | None = None
    points: np.ndarray | None = None
    weights: np.ndarray | None = None

    def draw(self, count: int, seed: int) -> Samples:
        """`count` scrambled-Sobol points mapped through the inverse CDF (equal weights), or the given points."""
        if self.kind == "samples":
            return Samples(self.points, self.weights)
        m = (self.low if self.kind == "uniform" else self.mean).size
        with warnings.catch_warnings():  # a count that is not a power of 2 only loses Sobol's balance property
            warnings.simplefilter("ignore", UserWarning)
            u = qmc.Sobol(d=m, scramble=True, seed=seed).random(count)
        if self.kind == "uniform":
            thetas = self.low + u * (self.high - self.low)
        else:
            z = norm.ppf(np.clip(u, 1e-12, 1 - 1e-12))
            values, vectors = np.linalg.eigh(self.cov)  # cov = L L^T with L = V sqrt(Lambda): PSD (singular) too
            thetas = self.mean + z @ (vectors * np.sqrt(np.clip(values, 0.0, None))).T
            if self.kind == "lognormal":
                thetas = np.exp(thetas)
        return Samples(thetas, np.full(count, 1.0 / count))

    def to_dict(self) -> dict:
        out = {"distribution": self.kind}
        for name in ("low", "high", "mean", "cov", "points", "weights"):
            value = getattr(self, name)
            if value is not None:
                out[name] = value.tolist()
        return out


@dataclass(frozen=True)
class Aggregate:
    """The risk measure over per-sample scores: expected, worst or cvar(alpha)."""

    kind: str = "expected"
    alpha: float = 0.25

    def describe(self) -> str:
        return f"cvar_{self.alpha:g}" if self.kind == "cvar" else self.kind

    def value(self, scores: np.ndarray, weights: np.ndarray) -> float:
        return self.weights_of(scores, weights)[0]

    def weights_of(self, scores: np.ndarray, weights: np.ndarray) -> tuple[float, np.ndarray]:
        """(R, dR/ds_k): the exact value and a subgradient (ties shared evenly)."""
        s, w = np.asarray(scores, dtype=float), np.asarray(weights, dtype=float)
        if not np.all(np.isfinite(s)):
            return math.inf, np.zeros_like(s)
        if self.kind == "expected":
            return float(w @ s), w.copy()
        if self.kind == "worst":
            return maximum(s, w > 0)
        return cvar(s, w, self.alpha)


def maximum(s: np.ndarray, support: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """max s over `support` and a subgradient (ties shared evenly)."""
    support = np.ones(s.size, dtype=bool) if support is None else support
    out = np.zeros(s.size)
    top = s[support].max()
    ties = support & (s == top)
    out[ties] = 1.0 / ties.sum()
    return float(top), out


def cvar(s: np.ndarray, w: np.ndarray, alpha: float) -> tuple[float, np.ndarray]:
    """The mean of the worst `alpha` share of the weight and its subgradient."""
    order = np.argsort(-s, kind="stable")
    before = np.concatenate([[0.0], np.cumsum(w[order])[:-1]])
    share = np.clip(np.minimum(w[order], alpha - before), 0.0, None) / alpha
    out = np.zeros(s.size)
    out[order] = share
    return float(out @ s), out


def value_at_risk(s: np.ndarray, w: np.ndarray, alpha: float) -> float:
    """The score at which the worst `alpha` share of the weight begins: Rockafellar-Uryasev's minimizing t, so
    t + (1/alpha) sum_k w_k max(s_k - t, 0) is the exact CVaR there."""
    order = np.argsort(-s, kind="stable")
    reached = np.flatnonzero(np.cumsum(w[order]) >= alpha * (1 - 1e-12))
    return float(s[order][reached[0] if reached.size else -1])


def combine(psi: np.ndarray, weights: np.ndarray, aggregate: Aggregate,
            reference: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
    """The exact robust objective of per-sample, per-lost-set criterion values `psi` (K, L): (R, a subgradient
    dR/dpsi (K, L), the per-sample scores s_k). s_k = max over l of psi[k, l] (minus reference[k] when relative)."""
    psi = np.atleast_2d(np.asarray(psi, dtype=float))
    if not np.all(np.isfinite(psi)):
        return math.inf, np.zeros_like(psi), np.full(psi.shape[0], math.inf)
    scores, inner = np.empty(psi.shape[0]), np.zeros_like(psi)
    for k, row in enumerate(psi):
        scores[k], inner[k] = maximum(row) if row.size > 1 else (float(row[0]), np.ones(1))
    if reference is not None:
        scores = scores - reference
    value, outer = aggregate.weights_of(scores, weights)
    return value, outer[:, None] * inner, scores


def needs_epigraph(aggregate: Aggregate, lost_count: int) -> bool:
    """Whether the aggregate over `lost_count` lost sets per sample is non-smooth (the planners' epigraph form)."""
    return aggregate.kind != "expected" or lost_count > 1


#: the trust box of `epigraph_minimize`: its first half-width as a share of each variable's bounded range, the
#: most boxes of one minimization, and the most halvings of the box
TRUST_SHARE, TRUST_BOXES, TRUST_HALVINGS = 0.1, 30, 4


def epigraph_minimize(per_sample, z0: np.ndarray, weights: np.ndarray, aggregate: Aggregate,
                      reference: np.ndarray | None = None, bounds=None, constraints=(), options: dict | None = None):
    """SLSQP on the exact epigraph form of the aggregate (module docstring) over the variables z and the
    epigraph's, in a trust box. `per_sample(z)` gives psi (K, L) and its Jacobian (K, L, n) in z (called once per
    point, kept); `bounds` and `constraints` (scipy's dicts) are z's, extended here by zero columns.

    Why a trust box: SLSQP judges a step of the epigraph form by a merit function of t and the rows' violation,
    whose penalty starts small, so its first step (t falls as fast as the QP allows) may jump over the kink into
    another basin and converge there, worse than the start; a local optimizer must stay in its basin (the global
    phase's landscape counts on it). So each run is held to z +- r (r = TRUST_SHARE of each bounded range): a
    step that improves the exact aggregate is taken, and the box moves there (and the run goes on) while the step
    ends on the box's edge; a step to the edge that does not improve halves r (at most TRUST_HALVINGS times), and
    one inside the box that does not ends it (z is the optimum). `options["maxiter"]` bounds all runs' iterations.
    The epigraph variables start where the form equals the exact aggregate (t the max, or CVaR's value at risk,
    u_k = max(s_k - t, 0)). Returns the last accepted run's result with x cut back to z (`epigraph`: the
    epigraph's), `nit` the iterations of every run."""
    options = dict(options or {})
    budget = int(options.get("maxiter", 100))
    z = np.asarray(z0, dtype=float).copy()
    low, high = _bound_arrays(bounds, z.size)
    ranged = np.isfinite(low) & np.isfinite(high)
    radius = TRUST_SHARE * np.where(ranged, high - low, np.inf)
    radius[ranged & (radius <= 0)] = np.inf
    value = _aggregate_at(per_sample, z, weights, aggregate, reference)
    used, best, runs, halved = 0, None, 0, 0
    while runs == 0 or (used < budget and runs < TRUST_BOXES and ranged.any()):
        box = list(zip(np.maximum(low, z - radius), np.minimum(high, z + radius)))
        box = [(None if not math.isfinite(a) else a, None if not math.isfinite(b) else b) for a, b in box]
        result = _epigraph_slsqp(per_sample, z, weights, aggregate, reference, box, constraints,
                                 {**options, "maxiter": budget - used})
        used, runs = used + int(result.nit), runs + 1
        trial = _aggregate_at(per_sample, result.x, weights, aggregate, reference)
        if best is None:
            best = result
        edge = bool(np.any(ranged & (np.abs(result.x - z) >= 0.99 * radius)))
        if not trial < value:  # a jump to the box's edge that did not pay: a smaller box; else z is the optimum
            if not edge or halved == TRUST_HALVINGS:
                break
            radius, halved = np.where(ranged, radius / 2, radius), halved + 1
            continue
        z, value, best = result.x, trial, result
        if not edge:
            break
    best.nit, best.x = used, z
    return best


def _bound_arrays(bounds, n: int) -> tuple[np.ndarray, np.ndarray]:
    if bounds is None:
        return np.full(n, -np.inf), np.full(n, np.inf)
    pairs = [(-np.inf if a is None else a, np.inf if b is None else b) for a, b in bounds]
    return np.array([a for a, _ in pairs], dtype=float), np.array([b for _, b in pairs], dtype=float)


def _aggregate_at(per_sample, z, weights, aggregate, reference) -> float:
    value = combine(np.asarray(per_sample(np.ascontiguousarray(z))[0], dtype=float), weights, aggregate, reference)[0]
    return value if math.isfinite(value) else math.inf


def _epigraph_slsqp(per_sample, z0: np.ndarray, weights: np.ndarray, aggregate: Aggregate, reference, bounds,
                    constraints, options: dict):
    """One SLSQP run of the epigraph form from z0 within `bounds` (see `epigraph_minimize`)."""
    from scipy.optimize import minimize  # deferred: scipy.optimize takes about a second to import

    w = np.asarray(weights, dtype=float)
    shift = np.zeros(w.size) if reference is None else np.asarray(reference, dtype=float)
    live = np.flatnonzero(w > 0)
    n = z0.size

    seen: dict = {}  # the last points evaluated: SLSQP asks for the rows' values and Jacobian at the same z

    def scores(z):  # s_{k,l} of the live samples and their Jacobians; a non-finite Psi far above any other
        key = z.tobytes()
        if key not in seen:
            if len(seen) >= 3:
                del seen[next(iter(seen))]
            psi, jac = per_sample(np.ascontiguousarray(z))
            psi, jac = np.asarray(psi, dtype=float)[live], np.asarray(jac, dtype=float)[live]
            finite = np.isfinite(psi)
            seen[key] = (np.where(finite, psi, 1e30) - shift[live, None], np.where(finite[..., None], jac, 0.0))
        return seen[key]

    s0, _ = scores(z0)
    cost, rows = _epigraph_layout(aggregate, w[live], s0.shape)
    start = _epigraph_start(aggregate, w[live], s0)
    extra = cost.size

    def epigraph_values(x):  # row (k, l): [t or t_k] (+ u_k) - s_{k,l}(z) >= 0
        return rows @ x[n:] - scores(x[:n])[0].ravel()

    def epigraph_jacobian(x):
        jac = scores(x[:n])[1]
        return np.hstack([-jac.reshape(-1, n), rows])

    def widened(c):  # a constraint on z alone (without "jac": scipy's finite differences, over z and the rest)
        def jacobian(x):
            jac = np.atleast_2d(c["jac"](x[:n]))
            return np.hstack([jac, np.zeros((jac.shape[0], extra))])
        return {"type": c["type"], "fun": lambda x: c["fun"](x[:n]), **({"jac": jacobian} if "jac" in c else {})}

    own = [(None, None)] * extra if aggregate.kind != "cvar" else [(None, None)] + [(0.0, None)] * (extra - 1)
    all_bounds = (list(bounds) if bounds is not None else [(None, None)] * n) + own
    result = minimize(lambda x: float(cost @ x[n:]), np.concatenate([z0, start]),
                      jac=lambda x: np.concatenate([np.zeros(n), cost]), method="SLSQP", bounds=all_bounds,
                      constraints=[widened(c) for c in constraints]
                      + [{"type": "ineq", "fun": epigraph_values, "jac": epigraph_jacobian}],
                      options=options or {})
    result.epigraph, result.x = result.x[n:], result.x[:n]
    return result


def _epigraph_layout(aggregate: Aggregate, w: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The epigraph variables' cost vector and the rows (K L, extra) of each constraint's epigraph part:
    worst [t]; expected [t_1..t_K]; cvar [t, u_1..u_K] with cost 1 and w_k / alpha."""
    count, lost = shape
    sample = np.repeat(np.arange(count), lost)  # the sample of each row (k, l)
    if aggregate.kind == "worst":
        return np.ones(1), np.ones((count * lost, 1))
    own = np.eye(count)[sample]
    if aggregate.kind == "expected":
        return w.copy(), own
    return np.concatenate([[1.0], w / aggregate.alpha]), np.hstack([np.ones((count * lost, 1)), own])


def _epigraph_start(aggregate: Aggregate, w: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The epigraph variables at which the form equals the exact aggregate of the scores s (K, L)."""
    worst_lost = s.max(axis=1)
    if aggregate.kind == "worst":
        return np.array([worst_lost.max()])
    if aggregate.kind == "expected":
        return worst_lost
    t = value_at_risk(worst_lost, w / w.sum(), aggregate.alpha)
    return np.concatenate([[t], np.maximum(worst_lost - t, 0.0)])


def lost_sets(count: int, lose: int) -> list[tuple[int, ...]]:
    """Every way of losing `lose` of `count` designed vehicles (indices); [()] for lose = 0."""
    return [tuple(c) for c in combinations(range(count), lose)]


@dataclass(frozen=True)
class RobustSpec:
    """`[design.robust]`, validated: the distribution, how many samples and their seed, the aggregate, relative
    scores, vehicles that may be lost, and the global phase's starts per sample for Psi*(theta_k)."""

    distribution: Distribution
    samples: int
    seed: int
    aggregate: Aggregate
    relative: bool = False
    lose: int = 0
    reference_starts: int | None = None  # None: the design's own [design.search] starts
    drawn: Samples = field(default=None, compare=False)  # the planning samples, checked

    def draw(self, seed: int | None = None, count: int | None = None) -> Samples:
        """The planning samples (default), or fresh ones of another seed (`oed evaluate --robust-seed`)."""
        if seed is None and count is None and self.drawn is not None:
            return self.drawn
        return self.distribution.draw(self.samples if count is None else count, self.seed if seed is None else seed)

    def describe(self) -> str:
        extra = (", relative to Psi*(theta_k)" if self.relative else "") + (f", lose {self.lose}" if self.lose else "")
        return f"robust: {self.aggregate.describe()} over {self.samples} {self.distribution.kind} samples{extra}"

    def to_dict(self) -> dict:
        return {**self.distribution.to_dict(), "samples": self.samples, "seed": self.seed,
                "aggregate": self.aggregate.kind, "alpha": self.aggregate.alpha, "relative": self.relative,
                "lose": self.lose}


def robust_spec(table: dict | None, model, designed: int, where: str = WHERE) -> RobustSpec | None:
    """`[design.robust]` validated against the model (each sample theta checked as model.theta is) and the number
    of designed vehicles (`lose` below it); None without the table. Each failure names its field in one line."""
    if not table:
        return None
    if not isinstance(table, dict):
        raise InputError(where, f"must be a table, got {type(table).__name__}")
    if "smoothing" in table:
        raise InputError(f"{where}.smoothing", "is no longer used: worst, cvar and the max over lost sets are "
                         "planned in their exact epigraph form, which needs no smoothing; remove it")
    no_unknown_keys(table, KEYS, where)
    m = len(model.parameters)
    distribution = _distribution(table, m, where)
    count = table.get("samples", len(distribution.points) if distribution.points is not None else DEFAULT_SAMPLES)
    integer(count, f"{where}.samples", 1, MAX_SAMPLES)
    if distribution.points is not None and count != len(distribution.points):
        raise InputError(f"{where}.samples", f"is {count}, but {len(distribution.points)} points are given")
    seed = table.get("seed", 0)
    integer(seed, f"{where}.seed", low=0)
    kind = choice(table.get("aggregate", "expected"), f"{where}.aggregate", AGGREGATES)
    alpha = number(table.get("alpha", 0.25), f"{where}.alpha", low=0.0, low_open=True, high=1.0)
    relative = table.get("relative", False)
    if not isinstance(relative, bool):
        raise InputError(f"{where}.relative", f"must be true or false, got {relative!r}")
    lose = table.get("lose", 0)
    integer(lose, f"{where}.lose", 0, designed - 1, note=f"at least one of the {designed} designed vehicles "
            f"must remain")
    starts = table.get("reference_starts")
    if starts is not None:
        integer(starts, f"{where}.reference_starts", low=1)
    spec = RobustSpec(distribution, count, seed, Aggregate(kind, alpha), relative, lose, starts)
    drawn = spec.draw()
    check_samples(drawn, model, where)
    return RobustSpec(distribution, count, seed, spec.aggregate, relative, lose, starts, drawn)


def check_samples(samples: Samples, model, where: str = WHERE) -> None:
    """Every sample theta checked as model.theta is (its range, then the model's admissibility: kappa > 0)."""
    for k, theta in enumerate(samples.thetas):
        name = f"{where} sample {k} (theta = {np.round(theta, 6).tolist()})"
        model.check_theta(theta, name)
        model.check_admissible(theta, name)


def _distribution(table: dict, m: int, where: str) -> Distribution:
    kind = table.get("distribution")
    if kind not in DISTRIBUTIONS:
        raise InputError(f"{where}.distribution", f"required: one of {', '.join(DISTRIBUTIONS)}, got {kind!r}")
    allowed = {"uniform": {"low", "high"}, "normal": {"mean", "std", "cov"}, "lognormal": {"mean", "std", "cov"},
               "samples": {"points", "weights"}}[kind]
    for key in ("low", "high", "mean", "std", "cov", "points", "weights"):
        if key in table and key not in allowed:
            raise InputError(f"{where}.{key}", f"is not a parameter of distribution = \"{kind}\" (it takes "
                             f"{', '.join(sorted(allowed))})")
    if kind == "uniform":
        low, high = (vector(table.get(k), f"{where}.{k}", m) for k in ("low", "high"))
        bad = np.flatnonzero(~(low <= high))
        if bad.size:
            raise InputError(f"{where}.low", f"must be <= high in every entry: low[{bad[0]}] = {low[bad[0]]} > "
                             f"high[{bad[0]}] = {high[bad[0]]}")
        return Distribution(kind, low=low, high=high)
    if kind == "samples":
        pts = points(table.get("points"), f"{where}.points", m)
        if len(pts) == 0:
            raise InputError(f"{where}.points", "must hold at least 1 sample theta, got 0")
        weights = np.full(len(pts), 1.0)
        if "weights" in table:
            weights = vector(table["weights"], f"{where}.weights", len(pts))
            if np.any(weights < 0) or weights.sum() <= 0:
                raise InputError(f"{where}.weights", f"must be >= 0 with a positive sum, got {weights.tolist()}")
        return Distribution(kind, points=pts, weights=weights / weights.sum())
    mean = vector(table.get("mean"), f"{where}.mean", m)
    if ("std" in table) == ("cov" in table):
        raise InputError(f"{where}.std", f"give one of std (m = {m} values) or cov ({m}x{m}) for a {kind} distribution")
    if "std" in table:
        std = vector(table["std"], f"{where}.std", m)
        if np.any(std < 0):
            raise InputError(f"{where}.std", f"must be >= 0 in every entry, got {std.tolist()}")
        cov = np.diag(std ** 2)
    else:
        cov = matrix(table["cov"], f"{where}.cov", (m, m))
        scale = max(1.0, float(np.abs(cov).max()))
        if not np.allclose(cov, cov.T, atol=1e-12 * scale):
            raise InputError(f"{where}.cov", "must be symmetric")
        low = float(np.linalg.eigvalsh((cov + cov.T) / 2)[0])
        if low < -1e-12 * scale:
            raise InputError(f"{where}.cov", f"must be positive semidefinite: its smallest eigenvalue is {low:.4g}")
        cov = (cov + cov.T) / 2
    return Distribution(kind, mean=mean, cov=cov)
