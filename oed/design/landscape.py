"""The landscape of a global phase (`oed.design.search`): its distinct local optima, best first, and how they
are told apart (`group_optima`: one rule for the cheap model's optima and for the planner's plans).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import permutations

import numpy as np

DERIVED = ("hop",)


@dataclass(frozen=True)
class Optimum:
    """One distinct local optimum of the cheap model: Psi, how many starts ended there, a representative path."""

    psi: float
    count: int  # seeded starts whose local optimization ended here
    times: np.ndarray  # (K+1,)
    knots: np.ndarray  # (N, K+1, d), the designed vehicles in `DesignProblem.designed` order
    kinds: tuple[str, ...] = ()  # the kinds of start that reached it (the first: of the representative)

    @property
    def converged(self) -> bool:
        """The representative is a local optimum of the cheap model (SLSQP converged on it)."""
        return bool(self.kinds) and not self.kinds[0].endswith("(not converged)")

    def to_dict(self) -> dict:
        return {"psi": self.psi, "count": self.count, "times": self.times.tolist(), "knots": self.knots.tolist(),
                "kinds": sorted(set(self.kinds))}

    @classmethod
    def from_dict(cls, data: dict) -> "Optimum":
        return cls(float(data["psi"]), int(data["count"]), np.array(data["times"], dtype=float),
                   np.array(data["knots"], dtype=float), tuple(data.get("kinds", ())))


@dataclass(frozen=True)
class Landscape:
    """What the global phase found: starts, distinct optima best first, the best basin's share, the cheap model."""

    starts: int
    optima: tuple[Optimum, ...]
    model: str  # the cheap model and its stated error
    criterion: str
    seconds: float
    refinement: dict = field(default_factory=dict)  # Psi at K and 2K segments, and the K used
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
        grid = (f"; K = {ref['segments']}: refining to {2 * ref['segments']} changes Psi by {ref['change']:.1e}"
                if ref else "")
        followed = (f" (the best {self.followed} followed, the others stopped at Psi_{self.criterion} >= "
                    f"{self.stopped_psi:.4f})" if self.followed and self.followed < self.starts else "")
        return (f"global phase: {self.starts} starts{followed}, {len(self.optima)} distinct optima, best basin "
                f"{100 * self.best_share:.0f}% of those followed; cheap Psi_{self.criterion} {values}{grid} "
                f"({self.seconds:.1f} s)")

    def to_dict(self) -> dict:
        return {"starts": self.starts, "followed": self.followed,
                "stopped_psi": self.stopped_psi if math.isfinite(self.stopped_psi) else None,
                "best_share": self.best_share, "model": self.model,
                "criterion": self.criterion, "seconds": round(self.seconds, 3), "refinement": self.refinement,
                "options": self.options, "optima": [o.to_dict() for o in self.optima]}

    @classmethod
    def from_dict(cls, data: dict) -> "Landscape":
        return cls(int(data["starts"]), tuple(Optimum.from_dict(o) for o in data["optima"]), data["model"],
                   data["criterion"], float(data["seconds"]), dict(data.get("refinement", {})),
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


def cluster(results: list[tuple], times: np.ndarray, roles: tuple[str, ...], psi_tolerance: float,
            path_tolerance: float) -> list[Optimum]:
    """Local optima (Psi, knots, kind[, starts]) grouped, best first (`group_optima`): the same optimum when Psi
    agrees within `psi_tolerance` and the paths within `path_tolerance`; each result counts `starts` seeded
    starts (default 1 for a seeded kind, 0 for one derived from other optima)."""
    results = [r for r in results if math.isfinite(r[0])]
    weights = [r[3] if len(r) > 3 else int(not r[2].startswith(DERIVED)) for r in results]
    groups = group_optima([r[0] for r in results], [r[1] for r in results], roles, psi_tolerance, path_tolerance)
    return [Optimum(results[g[0]][0], sum(weights[i] for i in g), times, results[g[0]][1],
                    tuple(results[i][2] for i in g)) for g in groups]
