"""Sampled measurements of a fleet and the Fisher information of discrete samples.

`Measurements` holds P samples z_p = y(x_p, t_p) + noise_p (eq. 4 sampled at
discrete times): their times, the index of the sensor that took each, its
position, the value and the noise's standard deviation. The simulator returns
them, the estimator fits them, and they concatenate along an experiment.

`sample_information` is the FIM of such samples,

    M_samples = sum_p g(x_p, t_p) g(x_p, t_p)^T / sigma_p^2,

exactly (no quadrature: one term per sample; g from the `Solution`, i.e. with
its discretization error). It relates to the continuous FIM of eq. 8
(`oed.fim.fisher_information`, which scales each sensor by 1/sigma^2) through
the sampling interval dt: samples every dt of noise variance sigma^2 carry the
information of white noise of intensity sigma^2 dt (eq. 5), and

    dt * M_samples = M_eq8 + (dt / 2) * rate(t_end) - (dt / 2) * rate(t_start) + O(dt^2),

the right Riemann sum of eq. 8's integrand `oed.fim.information_rate` on the
sampling clock (samples at t_start + dt, ..., t_end). So dt * M_samples / M_eq8
tends to 1 at first order in dt, and at second order once the end terms are
added (tests/test_online_simulator.py measures both). A planner that adds the
information of past samples to eq. 8's FIM of the remaining window must use one
unit: dt * M_samples in eq. 8's, or M_samples with the window's FIM divided by dt.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from oed.errors import InputError
from oed.model import Solution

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
        if not np.all(np.isfinite(sigma) & (sigma > 0)):
            bad = sigma[~(np.isfinite(sigma) & (sigma > 0))][0]
            raise InputError("measurements.sigma", f"must be numbers > 0, got {bad}")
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


def sample_information(solution: Solution, measurements: Measurements) -> np.ndarray:
    """M = sum_p g(x_p, t_p) g(x_p, t_p)^T / sigma_p^2 at the solution's theta: the FIM of the samples.

    Only positions, times and sigma are used, not the values. Relation to eq. 8:
    see the module docstring (dt * M ~ M_eq8 at first order in the sampling
    interval dt).
    """
    m = len(solution.parameter_names)
    if len(measurements) == 0:
        return np.zeros((m, m))
    g = solution.evaluate(measurements.positions, measurements.times).g / measurements.sigma[:, None]
    return g.T @ g
