"""Space and time: domains, piecewise-linear paths and time windows.

The model, the fleet and the optimizers all speak in these types, so this
module depends on nothing else of `oed` but its errors. A `Domain` is where a
model lives and vehicles may go: an axis-aligned `Box` (the unit square of the
paper) or a `PolygonDomain` with holes (a floor plan; shapely does the geometry).

A `Path` is piecewise linear in time through (time, point) samples: one sample
is a static location, a few are waypoints, many are a sampled trajectory (an
optimizer's output). Outside its time span a path holds its end points: a
vehicle waits at its first point until the path begins and stays at its last
point after it ends (docs/case-files.md).
"""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from oed.errors import InputError


class Domain(ABC):
    """A closed spatial domain: what a model is defined on and vehicles must stay in.

    `lower`/`upper` are its bounding box (what surrogates and plots span).
    """

    lower: tuple[float, ...]
    upper: tuple[float, ...]

    @property
    def dim(self) -> int:
        return len(self.lower)

    @property
    def bounds(self) -> "Box":
        return Box(self.lower, self.upper)

    @abstractmethod
    def contains(self, points: np.ndarray, tol: float = 1e-12) -> np.ndarray:
        """(P,) bool: whether each point lies in the closed domain (within tol)."""

    @abstractmethod
    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(P,) distance to the boundary, > 0 inside and < 0 outside."""

    def contains_path(self, points: np.ndarray, tol: float = 1e-12) -> np.ndarray:
        """(K,) bool for a piecewise-linear path through `points`: point k and the segment to it inside.

        Default: the points alone, which suffices for a convex domain.
        """
        return self.contains(points, tol)

    def contains_box(self, box: "Box") -> bool:
        """Whether the whole box (its area, not only its boundary) lies in the domain.

        Default: its corners inside, which suffices for a convex domain.
        """
        return bool(np.all(self.contains(np.array(list(itertools.product(*zip(box.lower, box.upper)))))))

    def is_convex_box(self) -> bool:
        """Whether bounds on a path's knots keep the whole path inside (an axis-aligned box)."""
        return False

    def within(self, other: "Domain") -> bool:
        """Whether this domain lies in `other` (default: its bounding box does)."""
        return self.bounds.inside(other)

    def signed_distance_gradient(self, points: np.ndarray) -> np.ndarray:
        """(P, d) gradient of `signed_distance` (unit vectors away from the nearest boundary point, into the
        domain inside it); central differences of step 1e-7 unless a domain knows it exactly."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        out = np.empty_like(p)
        for c in range(p.shape[1]):
            e = np.zeros(p.shape[1])
            e[c] = 1e-7
            out[:, c] = (self.signed_distance(p + e) - self.signed_distance(p - e)) / 2e-7
        return out

    def hold_inside(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """The piecewise-linear path through `points` made admissible by halting: every knot whose segment
        from the previous (kept) knot would leave the domain (or come closer than `margin` to its boundary)
        is replaced by that previous knot. The first point must lie inside; a halt never breaks a speed
        bound that admits rest. Used to turn any guess into an admissible start."""
        p = np.array(np.atleast_2d(points), dtype=float)
        if not self.contains(p[:1], 0.0)[0]:
            raise InputError("path.points", f"the first point {p[0].tolist()} lies outside {self}")
        for k in range(1, p.shape[0]):
            segment = p[k - 1:k + 1]
            ok = bool(np.all(self.contains_path(segment, 0.0)))
            if ok and margin > 0:
                ok = bool(np.all(self.signed_distance(np.linspace(segment[0], segment[1], 9)) >= margin))
            if not ok:
                p[k] = p[k - 1]
        return p

    def nearest_inside(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Each point if it lies inside (at least `margin` from the boundary), else the nearest such point."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        lo, hi = np.array(self.lower) + margin, np.array(self.upper) - margin
        return np.clip(p, lo, hi)

    def sample(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """`count` points uniformly distributed in the domain (rejection from the bounding box)."""
        lo, hi = np.array(self.lower), np.array(self.upper)
        out = np.empty((0, self.dim))
        while out.shape[0] < count:
            trial = lo + (hi - lo) * rng.random((2 * count + 16, self.dim))
            out = np.concatenate([out, trial[self.contains(trial, 0.0)]])
        return out[:count]

    @abstractmethod
    def draw(self, ax, **style) -> None:
        """Draw the boundary on matplotlib axes (holes and walls in the style's colour)."""


@dataclass(frozen=True)
class Box(Domain):
    """An axis-aligned box, the spatial domain or an admissible region."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]

    def __post_init__(self):
        object.__setattr__(self, "lower", tuple(float(v) for v in self.lower))
        object.__setattr__(self, "upper", tuple(float(v) for v in self.upper))

    def __str__(self) -> str:
        return f"{list(self.lower)}..{list(self.upper)}"

    @property
    def width(self) -> np.ndarray:
        return np.array(self.upper) - np.array(self.lower)

    def contains(self, points: np.ndarray, tol: float = 1e-12) -> np.ndarray:
        p = np.atleast_2d(points)
        return np.all((p >= np.array(self.lower) - tol) & (p <= np.array(self.upper) + tol), axis=1)

    def is_convex_box(self) -> bool:
        return True

    def inside(self, other: Domain) -> bool:
        """Whether this box lies within `other` and is not empty."""
        if not np.all(np.array(self.lower) < np.array(self.upper)):
            return False
        if isinstance(other, Box):
            return bool(np.all(np.array(self.lower) >= np.array(other.lower))
                        and np.all(np.array(self.upper) <= np.array(other.upper)))
        return other.contains_box(self)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(points)
        lo, hi = np.array(self.lower), np.array(self.upper)
        inner = np.minimum(p - lo, hi - p)  # > 0 inside along each axis
        outside = np.linalg.norm(np.maximum(-inner, 0.0), axis=1)
        return np.where(outside > 0, -outside, inner.min(axis=1))

    def draw(self, ax, **style) -> None:
        from matplotlib.patches import Rectangle  # deferred: matplotlib, for drawing only

        ax.add_patch(Rectangle(self.lower, *self.width, fill=False, **{"edgecolor": "black", **style}))


class PolygonDomain(Domain):
    """A polygon with holes (shapely): a floor plan, a lake; the holes are obstacles.

    `outer` and each hole are vertex lists [[x, y], ...] (not closed).
    """

    def __init__(self, outer: Sequence[Sequence[float]], holes: Sequence[Sequence[Sequence[float]]] = ()):
        from shapely.geometry import Polygon  # deferred: shapely, for polygon domains only

        self.outer = np.asarray(outer, dtype=float)
        self.holes = tuple(np.asarray(h, dtype=float) for h in holes)
        self.polygon = Polygon(self.outer, [h for h in self.holes])
        if not self.polygon.is_valid or self.polygon.area <= 0:
            raise InputError("domain.polygon", "the outer boundary and holes must form a valid polygon with area > 0")
        x0, y0, x1, y1 = self.polygon.bounds
        self.lower, self.upper = (x0, y0), (x1, y1)

    @classmethod
    def from_shapely(cls, polygon) -> "PolygonDomain":
        return cls(np.asarray(polygon.exterior.coords)[:-1], [np.asarray(r.coords)[:-1] for r in polygon.interiors])

    def __str__(self) -> str:
        return f"polygon {self.outer.tolist()} with {len(self.holes)} holes"

    def __reduce__(self):
        return (PolygonDomain, (self.outer, self.holes))

    def contains(self, points: np.ndarray, tol: float = 1e-12) -> np.ndarray:
        return self.signed_distance(points) >= -tol

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        import shapely  # deferred: shapely, for polygon domains only

        p = np.atleast_2d(points)
        distance = shapely.distance(self.polygon.boundary, shapely.points(p))
        inside = shapely.contains_xy(self.polygon, p[:, 0], p[:, 1])
        return np.where(inside, distance, -distance)

    def within(self, other: Domain) -> bool:
        import shapely  # deferred: shapely, for polygon domains only

        if isinstance(other, PolygonDomain):
            return bool(shapely.covered_by(self.polygon, other.polygon.buffer(1e-12)))
        return self.bounds.inside(other)

    def signed_distance_gradient(self, points: np.ndarray) -> np.ndarray:
        """Exact: (p - q) / |p - q| for the nearest boundary point q, negated outside (shapely's shortest line)."""
        import shapely  # deferred: shapely, for polygon domains only

        p = np.atleast_2d(np.asarray(points, dtype=float))
        lines = shapely.shortest_line(self.polygon.boundary, shapely.points(p))
        q = shapely.get_coordinates(lines).reshape(-1, 2, 2)[:, 0]
        away = p - q
        norm = np.linalg.norm(away, axis=1)
        inside = shapely.contains_xy(self.polygon, p[:, 0], p[:, 1])
        sign = np.where(inside, 1.0, -1.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            out = sign[:, None] * away / norm[:, None]
        if np.any(norm == 0):  # on the boundary: one-sided differences (the distance is not differentiable there)
            out[norm == 0] = Domain.signed_distance_gradient(self, p[norm == 0])
        return out

    def nearest_inside(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        import shapely  # deferred: shapely, for polygon domains only
        from shapely.ops import nearest_points

        p = np.atleast_2d(np.asarray(points, dtype=float)).copy()
        keep = self.signed_distance(p) >= margin
        if np.all(keep):
            return p
        core = self.polygon.buffer(-margin) if margin > 0 else self.polygon
        if core.is_empty:
            raise InputError("domain.polygon", f"no point lies {margin:g} inside {self}")
        for i in np.flatnonzero(~keep):
            p[i] = np.asarray(nearest_points(core, shapely.Point(p[i]))[0].coords[0])
        return p

    def contains_box(self, box: Box) -> bool:
        import shapely  # deferred: shapely, for polygon domains only

        return bool(shapely.covered_by(shapely.box(*box.lower, *box.upper), self.polygon.buffer(1e-12)))

    def contains_path(self, points: np.ndarray, tol: float = 1e-12) -> np.ndarray:
        import shapely  # deferred: shapely, for polygon domains only

        p = np.atleast_2d(points)
        ok = self.contains(p, tol)
        if p.shape[0] > 1:
            region = self.polygon.buffer(max(tol, 1e-12))
            segments = shapely.linestrings(np.stack([p[:-1], p[1:]], axis=1))
            ok[1:] &= shapely.covered_by(segments, region)
        return ok

    def draw(self, ax, **style) -> None:
        from matplotlib.patches import Polygon as Patch  # deferred: matplotlib, for drawing only

        style = {"edgecolor": "black", "lw": 1.5, **style}
        ax.add_patch(Patch(self.outer, closed=True, fill=False, **style))
        for hole in self.holes:
            ax.add_patch(Patch(hole, closed=True, facecolor="0.75", **style))


@dataclass(frozen=True)
class Window:
    """A time interval [t0, tf] with t0 < tf: a horizon, or the rest of one after a re-plan."""

    t0: float
    tf: float

    def __post_init__(self):
        t0, tf = float(self.t0), float(self.tf)
        if not (np.isfinite(t0) and np.isfinite(tf) and t0 < tf):
            raise InputError("window", f"needs finite t0 < tf, got [{self.t0}, {self.tf}]")
        object.__setattr__(self, "t0", t0)
        object.__setattr__(self, "tf", tf)

    def __str__(self) -> str:
        return f"[{self.t0:g}, {self.tf:g}]"

    @property
    def duration(self) -> float:
        return self.tf - self.t0

    def contains(self, t, tol: float = 1e-12) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return (t >= self.t0 - tol) & (t <= self.tf + tol)

    def nodes(self, times: np.ndarray) -> np.ndarray:
        """The nodes of `times` strictly inside the window, with t0 and tf added: a quadrature grid."""
        times = np.asarray(times, dtype=float)
        inner = times[(times > self.t0) & (times < self.tf)]
        return np.concatenate([[self.t0], inner, [self.tf]])


@dataclass(frozen=True)
class Path:
    times: np.ndarray  # (K,), strictly increasing
    points: np.ndarray  # (K, d)

    def __post_init__(self):
        times = np.atleast_1d(np.asarray(self.times, dtype=float))
        points = np.atleast_2d(np.asarray(self.points, dtype=float))
        if points.shape[0] != times.shape[0]:
            raise InputError("path", f"{times.size} times but {points.shape[0]} points")
        if times.size > 1 and np.any(np.diff(times) <= 0):
            raise InputError("path.times", "must be strictly increasing")
        if not (np.all(np.isfinite(points)) and np.all(np.isfinite(times))):
            raise InputError("path.points", "must be finite numbers")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "points", points)

    @classmethod
    def static(cls, point: Sequence[float]) -> "Path":
        return cls(np.array([0.0]), np.array([point], dtype=float))

    @classmethod
    def waypoints(cls, points: Sequence[Sequence[float]], t0: float, tf: float) -> "Path":
        """Waypoints passed at equally spaced times from t0 to tf."""
        points = np.asarray(points, dtype=float)
        return cls(np.linspace(t0, tf, len(points)), points)

    @property
    def is_static(self) -> bool:
        return self.times.size == 1 or bool(np.all(self.points == self.points[0]))

    @property
    def dim(self) -> int:
        return self.points.shape[1]

    def position(self, t: np.ndarray) -> np.ndarray:
        """Positions (len(t), d) at times t."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if self.times.size == 1:
            return np.repeat(self.points, t.size, axis=0)
        return np.column_stack([np.interp(t, self.times, self.points[:, k]) for k in range(self.points.shape[1])])

    def interpolation_weights(self, t: np.ndarray) -> np.ndarray:
        """W (len(t), K) with position(t) = W @ points: the hat functions of the knots at t.

        The derivative of positions with respect to the knots, used to pull
        gradients back from sampled positions to the path's points.
        """
        t = np.atleast_1d(np.asarray(t, dtype=float))
        k = self.times.size
        weights = np.zeros((t.size, k))
        if k == 1:
            weights[:, 0] = 1.0
            return weights
        tc = np.clip(t, self.times[0], self.times[-1])
        i = np.clip(np.searchsorted(self.times, tc, side="right") - 1, 0, k - 2)
        w = (tc - self.times[i]) / (self.times[i + 1] - self.times[i])
        rows = np.arange(t.size)
        weights[rows, i] = 1.0 - w
        weights[rows, i + 1] += w
        return weights

    def check_inside(self, region: Domain, field_name: str, what: str = "the domain") -> None:
        # In a convex box the samples inside means the whole path is; other domains check the segments too
        outside = ~region.contains_path(self.points)
        if np.any(outside):
            k = int(np.argmax(outside))
            where = "point" if k == 0 or not region.contains(self.points[k:k + 1])[0] else "segment to point"
            raise InputError(field_name, f"{where} {self.points[k].tolist()} lies outside {what} {region}")
