"""Space and time: boxes, piecewise-linear paths and time windows.

The model, the fleet and the optimizers all speak in these three types, so
this module depends on nothing else of `oed` but its errors.

A `Path` is piecewise linear in time through (time, point) samples: one sample
is a static location, a few are waypoints, many are a sampled trajectory (an
optimizer's output). Outside its time span a path holds its end points: a
vehicle waits at its first point until the path begins and stays at its last
point after it ends (docs/case-files.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from oed.errors import InputError


@dataclass(frozen=True)
class Box:
    """An axis-aligned box, the spatial domain or an admissible region."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]

    def __post_init__(self):
        object.__setattr__(self, "lower", tuple(float(v) for v in self.lower))
        object.__setattr__(self, "upper", tuple(float(v) for v in self.upper))

    def __str__(self) -> str:
        return f"{list(self.lower)}..{list(self.upper)}"

    @property
    def dim(self) -> int:
        return len(self.lower)

    @property
    def width(self) -> np.ndarray:
        return np.array(self.upper) - np.array(self.lower)

    def contains(self, points: np.ndarray, tol: float = 1e-12) -> np.ndarray:
        p = np.atleast_2d(points)
        return np.all((p >= np.array(self.lower) - tol) & (p <= np.array(self.upper) + tol), axis=1)

    def inside(self, other: "Box") -> bool:
        """Whether this box lies within `other` and is not empty."""
        return bool(np.all(np.array(self.lower) >= np.array(other.lower))
                    and np.all(np.array(self.upper) <= np.array(other.upper))
                    and np.all(np.array(self.lower) < np.array(self.upper)))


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

    def check_inside(self, region: Box, field_name: str, what: str = "the domain") -> None:
        # Piecewise linear in a convex box: the samples inside means the whole path is.
        outside = ~region.contains(self.points)
        if np.any(outside):
            k = int(np.argmax(outside))
            raise InputError(field_name, f"point {self.points[k].tolist()} lies outside {what} {region}")
