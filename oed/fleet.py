"""Sensors and actuators and the paths they follow.

A `Path` is piecewise linear in time through (time, point) samples: one sample
is a static location, a few are waypoints, many are a sampled trajectory (e.g.
an optimizer's output). Outside its time span a path holds its end points.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from oed.errors import InputError
from oed.model import Box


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
        if not np.all(np.isfinite(points)):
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

    def position(self, t: np.ndarray) -> np.ndarray:
        """Positions (len(t), d) at times t."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if self.times.size == 1:
            return np.repeat(self.points, t.size, axis=0)
        return np.column_stack([np.interp(t, self.times, self.points[:, k]) for k in range(self.points.shape[1])])

    def check_inside(self, region: Box, field_name: str) -> None:
        # Piecewise linear in a convex box: the samples inside means the whole path is.
        outside = ~region.contains(self.points)
        if np.any(outside):
            k = int(np.argmax(outside))
            raise InputError(
                field_name,
                f"point {self.points[k].tolist()} lies outside the region {region}",
            )


@dataclass(frozen=True)
class Sensor:
    """A pointwise sensor z = y(x(t), t) + noise of standard deviation sigma (eqs. 4-5)."""

    path: Path
    sigma: float = 1.0
    name: str = ""

    def __post_init__(self):
        if not (np.isfinite(self.sigma) and self.sigma > 0):
            raise InputError(f"{self.name or 'sensor'}.sigma", f"must be a number > 0, got {self.sigma}")


@dataclass(frozen=True)
class Actuator:
    """A mobile actuator following a path; `options` are the model's forcing settings."""

    path: Path
    name: str = ""
    options: dict = field(default_factory=dict)
