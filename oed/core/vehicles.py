"""The vehicle-dynamics interface (eqs. 11 and 50): ds/dt = f(s, u), bounded u.

A vehicle has named states and controls with bounds; `position` picks the
sensor's (or actuator's) spatial location out of its state. `rhs` is written
against a math namespace (numpy or pyomo.environ) so one definition serves the
simulator and the NLP transcription.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np


@dataclass(frozen=True)
class Bounds:
    lower: tuple[float, ...]
    upper: tuple[float, ...]


class VehicleDynamics(ABC):
    name: str
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    #: indices of the spatial coordinates within the state
    position_indices: tuple[int, ...]

    #: fixed initial values of non-position states, e.g. starting at rest
    initial_conditions: dict[int, float] = {}

    @property
    @abstractmethod
    def control_bounds(self) -> Bounds: ...

    @property
    def state_bounds(self) -> Bounds:
        """Bounds on states beyond the admissible region (default: none)."""
        n = len(self.state_names)
        return Bounds((-np.inf,) * n, (np.inf,) * n)

    @abstractmethod
    def rhs(self, state: Sequence[Any], control: Sequence[Any], math: Any = np) -> list[Any]:
        """ds/dt as a list, one entry per state; `math` provides sin, cos."""

    @property
    def speed_bound(self) -> float | None:
        """An upper bound on the Euclidean speed |d position / dt| over every admissible state and control, or None
        if the dynamics cannot say. A planner that constrains positions at discrete times only uses it to bound how
        far a vehicle can move between two of them (the Pyomo.dae planners' region margin)."""
        return None

    def first_guess_control(self) -> np.ndarray:
        """Constant control of the first start (default zero: at rest).

        A vehicle whose dynamics are degenerate at zero control (a unicycle at
        v = 0 cannot tell its heading) returns a moving one instead.
        """
        return np.zeros(len(self.control_names))

    def initial_state(self, position: Sequence[float]) -> np.ndarray:
        """A state at rest at `position` (other states zero)."""
        s = np.zeros(len(self.state_names))
        s[list(self.position_indices)] = position
        return s

    def simulate(self, s0: Sequence[float], times: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """States at `times` under piecewise-constant controls (one row per interval), RK4 substeps."""
        s = np.asarray(s0, dtype=float)
        out = [s.copy()]
        for k in range(len(times) - 1):
            h = (times[k + 1] - times[k]) / 4
            u = controls[k]
            for _ in range(4):
                f = lambda z: np.asarray(self.rhs(z, u), dtype=float)  # noqa: E731
                k1 = f(s); k2 = f(s + h / 2 * k1); k3 = f(s + h / 2 * k2); k4 = f(s + h * k3)  # noqa: E702
                s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            out.append(s.copy())
        return np.array(out)
