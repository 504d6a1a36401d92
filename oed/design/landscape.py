"""The landscape of a global phase (`oed.design.search`): its distinct local optima, best first, and how they
are told apart (`group_optima`: one rule for the cheap model's optima and for the planner's plans).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import permutations

import numpy as np

DERIVED = ("hop",)


NOT_CONVERGED = "(not converged)"  # how files written before `Optimum.converged` was stored marked it


@dataclass(frozen=True)
class Found:
    """Where one local optimization on the cheap model ended: Psi, the knots (N, K+1, d), the kind of start,
    whether SLSQP converged there, and the seeded starts it counts (None: 1 for a seeded kind, 0 for one derived
    from other optima, `DERIVED`)."""

    psi: float
    knots: np.ndarray
    kind: str
    converged: bool = False
    starts: int | None = None

    @property
    def weight(self) -> int:
        return int(not self.kind.startswith(DERIVED)) if self.starts is None else self.starts


@dataclass(frozen=True)
class Optimum:
    """One distinct local optimum of the cheap model: Psi, how many starts ended there, a representative path."""

    psi: float
    count: int  # seeded starts whose local optimization ended here
    times: np.ndarray  # (K+1,)
    knots: np.ndarray  # (N, K+1, d), the designed vehicles in `DesignProblem.designed` order
    kinds: tuple[str, ...] = ()  # the kinds of start that reached it (the first: of the representative)
    converged: bool = False  # the representative is a local optimum of the cheap model (SLSQP converged on it)

    def to_dict(self) -> dict:
        return {"psi": self.psi, "count": self.count, "times": self.times.tolist(), "knots": self.knots.tolist(),
                "kinds": sorted(set(self.kinds)), "converged": self.converged}

    @classmethod
    def from_dict(cls, data: dict) -> "Optimum":
        kinds = tuple(data.get("kinds", ()))
        converged = data["converged"] if "converged" in data else bool(kinds) and not kinds[0].endswith(NOT_CONVERGED)
        return cls(float(data["psi"]), int(data["count"]), np.array(data["times"], dtype=float),
                   np.array(data["knots"], dtype=float), kinds, bool(converged))


@dataclass(frozen=True)
class Refinement:
    """The control grid checked: the best optimum's Psi on K segments and converged again on 2K."""

    segments: int  # K
    psi: float
    psi_refined: float
    change: float
    within_tolerance: bool  # the change is within `SearchOptions.refine_tolerance`

    def to_dict(self) -> dict:
        return {"segments": self.segments, "psi": self.psi, "psi_refined": self.psi_refined, "change": self.change,
                "within_tolerance": self.within_tolerance}

    @classmethod
    def from_dict(cls, data: dict) -> "Refinement":
        return cls(int(data["segments"]), float(data["psi"]), float(data["psi_refined"]), float(data["change"]),
                   bool(data["within_tolerance"]))


@dataclass(frozen=True)
class Landscape:
    """What the global phase found: starts, distinct optima best first, the best basin's share, the cheap model."""

    starts: int
    optima: tuple[Optimum, ...]
    model: str  # the cheap model and its stated error
    criterion: str
    seconds: float
    refinement: Refinement | None = None  # Psi at K and 2K segments, and the K used
    options: dict = field(default_factory=dict)
    followed: int = 0  # starts followed to an optimum (the rest stopped after their first iterations) ...
    stopped_psi: float = math.inf  # ... the best cheap Psi among those stopped, where they stopped

    @property
    def best_share(self) -> float:
        """The share of the followed starts that ended in the best basin."""
        return self.optima[0].count / (self.followed or self.starts) if self.optima else 0.0

    def describe(self) -> str:
        """One line: starts, distinct optima, the best basin's share, the best few values."""
        if not self.optima:
            return f"global phase: {self.starts} starts, no optimum"
        values = ", ".join(f"{o.psi:.4f} (x{o.count})" for o in self.optima[:4])
        ref = self.refinement
        grid = (f"; K = {ref.segments}: refining to {2 * ref.segments} changes Psi by {ref.change:.1e}"
                if ref is not None else "")
        followed = (f" (the best {self.followed} followed, the others stopped at Psi_{self.criterion} >= "
                    f"{self.stopped_psi:.4f})" if self.followed and self.followed < self.starts else "")
        return (f"global phase: {self.starts} starts{followed}, {len(self.optima)} distinct optima, best basin "
                f"{100 * self.best_share:.0f}% of those followed; cheap Psi_{self.criterion} {values}{grid} "
                f"({self.seconds:.1f} s)")

    def to_dict(self) -> dict:
        return {"starts": self.starts, "followed": self.followed,
                "stopped_psi": self.stopped_psi if math.isfinite(self.stopped_psi) else None,
                "best_share": self.best_share, "model": self.model,
                "criterion": self.criterion, "seconds": round(self.seconds, 3),
                "refinement": {} if self.refinement is None else self.refinement.to_dict(),
                "options": self.options, "optima": [o.to_dict() for o in self.optima]}

    @classmethod
    def from_dict(cls, data: dict) -> "Landscape":
        return cls(int(data["starts"]), tuple(Optimum.from_dict(o) for o in data["optima"]), data["model"],
                   data["criterion"], float(data["seconds"]),
                   Refinement.from_dict(data["refinement"]) if data.get("refinement") else None,
                   dict(data.get("options", {})), int(data.get("followed", 0)),
                   math.inf if data.get("stopped_psi") is None else float(data["stopped_psi"]))


def path_distance(a: np.ndarray, b: np.ndarray, roles: tuple[str, ...]) -> float:
    """Max over knots of the distance between two designs, minimized over relabellings within a role."""
    best = 0.0
    for role in set(roles):
        idx = [j for j, r in enumerate(roles) if r == role]
        best = max(best, min(float(np.abs(a[idx] - b[list(p)]).max()) for p in permutations(idx)))
    return best


def group_optima(values: list[float], paths: list[np.ndarray], roles: tuple[str, ...], psi_tolerance: float,
                 path_tolerance: float, relative: bool = False) -> list[list[int]]:
    """Local optima grouped, best first, as lists of their indices (the group's best first): an optimum joins
    the first group whose best one has Psi within `psi_tolerance` of its own (`relative`: times max(1, |Psi|)
    of the group's best) and paths (N, ..., d) within `path_tolerance` at every point, up to a relabelling of
    vehicles of the same role (`path_distance`); otherwise it starts a group. The one rule by which the global
    phase's optima (`cluster`) and the planner's plans (`oed.design.multistart.distinct_optima`) are told apart."""
    groups: list[list[int]] = []
    for i in sorted(range(len(values)), key=values.__getitem__):
        for g in groups:
            lead = values[g[0]]
            scale = max(1.0, abs(lead)) if relative else 1.0
            if abs(lead - values[i]) <= psi_tolerance * scale and \
                    path_distance(paths[g[0]], paths[i], roles) <= path_tolerance:
                g.append(i)
                break
        else:
            groups.append([i])
    return groups


def cluster(results: list[Found], times: np.ndarray, roles: tuple[str, ...], psi_tolerance: float,
            path_tolerance: float) -> list[Optimum]:
    """Local optima grouped, best first (`group_optima`): the same optimum when Psi agrees within `psi_tolerance`
    and the paths within `path_tolerance`; each counts its `Found.weight` seeded starts."""
    results = [r for r in results if math.isfinite(r.psi)]
    groups = group_optima([r.psi for r in results], [r.knots for r in results], roles, psi_tolerance, path_tolerance)
    return [Optimum(results[g[0]].psi, sum(results[i].weight for i in g), times, results[g[0]].knots,
                    tuple(results[i].kind for i in g), results[g[0]].converged) for g in groups]
