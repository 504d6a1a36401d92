"""The abstract PDE model: parameters, a solve, and a solution field.

Data flow: a `PDEModel` is solved for a parameter vector theta (and optional
moving actuators) into a `Solution`, which evaluates the state y and its
parameter sensitivities g = dy/dtheta at arbitrary points (x, t), with spatial
gradients. Everything downstream (FIM, criteria, optimizers) only uses this.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from oed.errors import InputError

if TYPE_CHECKING:
    from oed.fleet import Actuator


@dataclass(frozen=True)
class Parameter:
    """One unknown parameter: name, nominal (prior) value and admissible interval."""

    name: str
    nominal: float
    lower: float = -math.inf
    upper: float = math.inf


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

    def contains(self, points: np.ndarray, tol: float = 1e-12) -> np.ndarray:
        p = np.atleast_2d(points)
        return np.all((p >= np.array(self.lower) - tol) & (p <= np.array(self.upper) + tol), axis=1)


@dataclass
class FieldValues:
    """State and sensitivities at P points.

    y: (P,), g: (P, m); with gradients, dy: (P, d) and dg: (P, m, d) hold d/dx.
    """

    y: np.ndarray
    g: np.ndarray
    dy: np.ndarray | None = None
    dg: np.ndarray | None = None


@dataclass(frozen=True)
class Discretization:
    """What a solution approximates and how: shown to users next to every result."""

    method: str
    grid: dict
    order_space: int
    order_time: int
    notes: str = ""

    def describe(self) -> str:
        grid = ", ".join(f"{k}={v}" for k, v in self.grid.items())
        return f"{self.method} ({grid}); order {self.order_space} in space, {self.order_time} in time. {self.notes}".strip()


class Solution(ABC):
    """State and sensitivities of one solve, evaluable anywhere in the domain."""

    #: time nodes of the solve; FIM quadrature uses them
    times: np.ndarray
    discretization: Discretization
    theta: np.ndarray
    parameter_names: tuple[str, ...]

    @abstractmethod
    def evaluate(self, x: np.ndarray, t: np.ndarray, gradient: bool = False) -> FieldValues:
        """y and g at points x (P, d) and times t (P,), vectorized; gradients if asked."""


class PDEModel(ABC):
    """A PDE whose parameters theta are to be estimated.

    Subclasses set `name`, `parameters` and `domain` and implement `solve`.
    """

    name: str
    parameters: tuple[Parameter, ...]
    domain: Box

    @property
    def nominal_theta(self) -> np.ndarray:
        return np.array([p.nominal for p in self.parameters], dtype=float)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    def check_theta(self, theta: Sequence[float], field_name: str = "theta") -> np.ndarray:
        """Return theta as an array, or raise InputError naming the bad entry."""
        theta = np.asarray(theta, dtype=float)
        m = len(self.parameters)
        if theta.shape != (m,):
            raise InputError(field_name, f"needs {m} values ({', '.join(self.parameter_names)}), got {theta.size}")
        for i, (value, p) in enumerate(zip(theta, self.parameters)):
            if not np.isfinite(value) or not (p.lower <= value <= p.upper):
                raise InputError(f"{field_name}[{i}]", f"{p.name} must lie in [{p.lower}, {p.upper}], got {value}")
        return theta

    @abstractmethod
    def solve(self, theta: Sequence[float] | None, horizon: float, actuators: Sequence["Actuator"] = ()) -> Solution:
        """Solve state and sensitivities on [0, horizon] for theta (nominal if None)."""
