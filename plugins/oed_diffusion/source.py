"""The paper's mobile actuator, a Gaussian source amplitude * exp(-width |x - x_a(t)|^2) (eq. 54).

One description for every model of the paper's physics: the finite-difference model (`oed_diffusion.model`)
and the finite-element one (`oed_fem.model`) both build and accept this class, so an actuator of one drives
the other. The core knows actuators only through `oed.core.model.Actuator`; the Gaussian shape is the paper's
model specific, so it lives here, beside the model that introduced it.

Each model evaluates the source where its discretization needs it: `forcing` at any points (the nodes of a
grid, the quadrature points of a mesh), and the gradient of a weighted sum of those values with respect to the
path's points, at scattered points (`forcing_pullback`) or, factored along the two axes, on a tensor grid
(`forcing_pullback_grid`, O(n^2) per time instead of O(n^2) evaluations of a 2-D Gaussian).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oed.core.geometry import Path
from oed.core.model import Actuator
from oed.core.validate import number
from oed.errors import InputError


@dataclass(frozen=True)
class GaussianSource(Actuator):
    """A mobile source amplitude * exp(-width |x - x_a(t)|^2) (eq. 54)."""

    amplitude: float = 1000.0
    width: float = 50.0

    #: what a case file's actuator may set (its [[actuators]] table beside path and name)
    OPTIONS = ("amplitude", "width")

    @classmethod
    def of_model(cls, model, path: Path, name: str, options: dict, where: str) -> "GaussianSource":
        """A case's actuator for `model` (its `actuator`): `amplitude` and `width` from `options`, else the model's
        `source_defaults`; each a number > 0, and the path inside the model's domain."""
        for key in options:
            if key not in cls.OPTIONS:
                raise InputError(f"{where}.{key}", f"unknown option of a {model.name} actuator; allowed: "
                                 f"{', '.join(cls.OPTIONS)}")
        values = {key: number(options.get(key, default), f"{where}.{key}", 0.0, low_open=True)
                  for key, default in zip(cls.OPTIONS, model.source_defaults)}
        path.check_inside(model.domain, where, "the domain")
        return cls(path, name, **values)

    def __post_init__(self):
        where = self.name or "actuator"
        for key in ("amplitude", "width"):
            value = getattr(self, key)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"{where}.{key}", f"must be a number > 0, got {value}")

    def forcing(self, t: float, points) -> np.ndarray:
        """The source at time t at `points` (x1, x2): two arrays of one shape (or a (2, ...) array)."""
        a = self.path.position(t)[0]
        return self.amplitude * np.exp(-self.width * ((points[0] - a[0]) ** 2 + (points[1] - a[1]) ** 2))

    def forcing_pullback(self, times: np.ndarray, points: np.ndarray, f_bar: np.ndarray) -> np.ndarray:
        """Gradient of sum_kq f_bar[k, q] forcing(times[k], points[:, q]) w.r.t. path.points.

        points (2, Q), f_bar (K, Q); d forcing / d a = forcing * 2 width (x - a).
        """
        a = self.path.position(times)  # (K, 2)
        d1 = points[0][None, :] - a[:, :1]
        d2 = points[1][None, :] - a[:, 1:]
        weighted = f_bar * self.amplitude * np.exp(-self.width * (d1 ** 2 + d2 ** 2)) * 2 * self.width
        d_position = np.column_stack([np.sum(weighted * d1, axis=1), np.sum(weighted * d2, axis=1)])
        return self.path.interpolation_weights(times).T @ d_position

    def forcing_pullback_grid(self, times: np.ndarray, nodes: np.ndarray, f_bar: np.ndarray) -> np.ndarray:
        """Gradient of sum_k sum_ij f_bar[k, i, j] forcing(times[k], (nodes[i], nodes[j])) w.r.t. path.points.

        f_bar (K_t, n, n) is a cotangent of the source on the tensor grid nodes x nodes.
        With e = exp(-width |x - a|^2), d forcing / d a = amplitude e 2 width (x - a); the
        Gaussian factors in x1 and x2 separately, so each time costs O(n^2).
        """
        a = self.path.position(times)  # (K_t, 2)
        e1 = np.exp(-self.width * (nodes[None, :] - a[:, :1]) ** 2)  # (K_t, n) along x1
        e2 = np.exp(-self.width * (nodes[None, :] - a[:, 1:]) ** 2)  # along x2
        h = np.einsum("kij,kj->ki", f_bar, e2)  # sum over x2 of f_bar e2
        h2 = np.einsum("kij,kj->ki", f_bar, e2 * nodes)  # ... times x2
        s0 = np.einsum("ki,ki->k", h, e1)
        s1 = np.einsum("ki,ki->k", h, e1 * nodes)
        s2 = np.einsum("ki,ki->k", h2, e1)
        d_position = 2 * self.width * self.amplitude * np.column_stack([s1 - a[:, 0] * s0, s2 - a[:, 1] * s0])
        return self.path.interpolation_weights(times).T @ d_position
