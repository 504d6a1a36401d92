"""The samples an online experiment takes, and their Fisher information.

`Measurements` are what a `oed.closedloop.simulator.Simulator` returns and an
`oed.closedloop.estimator.Estimator` fits; `sample_information` is their FIM at a
solution, the prior of the next plan (its relation to eq. 8:
`oed_online.measurements`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from oed.core.validate import sigmas as check_sigmas
from oed.core.model import Solution
from oed.errors import InputError

__all__ = ["Measurements", "sample_information"]


@dataclass(frozen=True)
class Measurements:
    """P samples: times (P,), sensor index (P,), positions (P, d), values (P,), sigma (P,).

    `sensor[p]` is the index of the sensor in the fleet the simulator was
    given; `sigma[p]` > 0 is the standard deviation of that sample's noise.
    """

    times: np.ndarray
    sensor: np.ndarray
    positions: np.ndarray
    values: np.ndarray
    sigma: np.ndarray

    def __post_init__(self):
        times = np.atleast_1d(np.asarray(self.times, dtype=float))
        count = times.size
        sensor = np.atleast_1d(np.asarray(self.sensor))
        positions = np.asarray(self.positions, dtype=float)
        if positions.ndim == 1 and count == 0:
            positions = positions.reshape(0, max(positions.size, 1))
        positions = np.atleast_2d(positions)
        values = np.atleast_1d(np.asarray(self.values, dtype=float))
        sigma = np.atleast_1d(np.asarray(self.sigma, dtype=float))
        for name, array in (("sensor", sensor), ("positions", positions), ("values", values), ("sigma", sigma)):
            if array.shape[0] != count:
                raise InputError(f"measurements.{name}", f"needs {count} entries (one per time), got {array.shape[0]}")
        if sensor.size and (not np.issubdtype(sensor.dtype, np.integer) or sensor.min() < 0):
            raise InputError("measurements.sensor", "must be sensor indices, integers >= 0")
        for name, array in (("times", times), ("positions", positions), ("values", values)):
            if not np.all(np.isfinite(array)):
                raise InputError(f"measurements.{name}", "must be finite numbers")
        check_sigmas(sigma, "measurements.sigma")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "sensor", sensor.astype(int))
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "sigma", sigma)

    @classmethod
    def empty(cls, dim: int = 2) -> "Measurements":
        return cls(np.zeros(0), np.zeros(0, dtype=int), np.zeros((0, dim)), np.zeros(0), np.zeros(0))

    @classmethod
    def concatenate(cls, parts: Sequence["Measurements"]) -> "Measurements":
        """All samples of `parts`, in order (an experiment's segments joined)."""
        parts = list(parts)
        if not parts:
            return cls.empty()
        dims = {p.dim for p in parts if len(p)}
        if len(dims) > 1:
            raise InputError("measurements.positions", f"parts have positions of different dimensions {sorted(dims)}")
        dim = dims.pop() if dims else parts[0].dim
        return cls(np.concatenate([p.times for p in parts]),
                   np.concatenate([p.sensor for p in parts]),
                   np.concatenate([p.positions.reshape(-1, dim) for p in parts]),
                   np.concatenate([p.values for p in parts]),
                   np.concatenate([p.sigma for p in parts]))

    def __add__(self, other: "Measurements") -> "Measurements":
        return Measurements.concatenate([self, other])

    def __len__(self) -> int:
        return self.times.size

    @property
    def dim(self) -> int:
        return self.positions.shape[1]

    def of_sensor(self, index: int) -> "Measurements":
        """The samples taken by sensor `index`."""
        keep = self.sensor == index
        return Measurements(self.times[keep], self.sensor[keep], self.positions[keep], self.values[keep],
                            self.sigma[keep])

    def first(self, count: int) -> "Measurements":
        """The first `count` samples (those of the first segments, in the order they were taken)."""
        return Measurements(self.times[:count], self.sensor[:count], self.positions[:count], self.values[:count],
                            self.sigma[:count])

    def after(self, count: int) -> "Measurements":
        """The samples after the first `count` (those not yet given to an estimator, say)."""
        return Measurements(self.times[count:], self.sensor[count:], self.positions[count:], self.values[count:],
                            self.sigma[count:])

    def arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        return {f"{prefix}{name}": getattr(self, name) for name in ("times", "sensor", "positions", "values", "sigma")}

    @classmethod
    def from_arrays(cls, arrays, prefix: str = "") -> "Measurements":
        return cls(*(np.asarray(arrays[f"{prefix}{name}"]) for name in ("times", "sensor", "positions", "values",
                                                                         "sigma")))


def sample_information(solution: Solution, measurements: Measurements) -> np.ndarray:
    """M = sum_p g(x_p, t_p) g(x_p, t_p)^T / sigma_p^2 at the solution's theta: the FIM of the samples.

    Only positions, times and sigma are used, not the values. Relation to eq. 8:
    dt * M ~ M_eq8 at first order in the sampling interval dt (see
    `oed_online.measurements`).
    """
    m = len(solution.parameter_names)
    if len(measurements) == 0:
        return np.zeros((m, m))
    g = solution.evaluate(measurements.positions, measurements.times).g / measurements.sigma[:, None]
    return g.T @ g
