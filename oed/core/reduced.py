"""Modal reduced models of a linear PDE and its sensitivities: what an NLP transcription can carry.

A model whose semi-discrete operator is A(theta) = sum_i theta_i A_i, symmetric,
driven by a fixed forcing F_0(t) and by mobile sources F_k(x; a_k(t)) placed at
the actuators' positions a_k, has the state and sensitivity equations

    y' = A y + F_0(t) + sum_k F_k(a_k(t)),        g_i' = A g_i + A_i y,        y(0) = g(0) = 0.

Projected on r orthonormal eigenvectors V of A(theta) (A V = V diag(lambda)),
y ~ V y_hat and g_i ~ V g_hat_i with

    y_hat' = lambda * y_hat + V^T F_0(t) + sum_k s_k(a_k(t)),     g_hat_i' = lambda * g_hat_i + C_i y_hat,

C_i = V^T A_i V, and the field anywhere is y(x, t) ~ psi(x) . y_hat(t), g_i(x, t) ~
psi(x) . g_hat_i(t), psi the eigenvectors as fields. Everything the dynamics need
is numbers; the dependence on positions is in two smooth maps: the source
projection s(a) = V^T F(a) (where an actuator is) and the mode values psi(x)
(where a sensor is). Truncation drops the modes faster than -lambda_r; the
error that leaves in g is measured against the full solve (`simulate` and a
planner's report), never assumed.

A `PDEModel` offers such a model by `modal_model(theta, modes)` (optional). A
model that also states the exact derivatives of the two maps in the positions,
d psi/dx and d s/da (`offers_position_gradients`), gives the global phase its
cheap model of moving sensors and joint designs (`oed.design.search_models.ModalCheapModel`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Sequence

import numpy as np

from oed.core.capability import not_offered, offered
from oed.core.model import Actuator

__all__ = ["ModalModel"]


class ModalModel(ABC):
    """The modal projection of a model's (y, g) system at one theta (module docstring)."""

    #: lambda (r,), in decreasing order (slowest mode first)
    eigenvalues: np.ndarray
    #: C_i = V^T A_i V, (m, r, r)
    couplings: np.ndarray
    parameter_names: tuple[str, ...]
    theta: np.ndarray
    #: the model implements both `mode_values_and_gradients` and `source_projection_and_gradient`
    offers_position_gradients = offered("mode_values_and_gradients", "source_projection_and_gradient")

    @property
    def modes(self) -> int:
        return int(self.eigenvalues.size)

    @abstractmethod
    def mode_values(self, x: np.ndarray) -> np.ndarray:
        """psi(x): the modes at points x (P, d), shape (P, r)."""

    @abstractmethod
    def source_projection(self, actuator: Actuator, x: np.ndarray) -> np.ndarray:
        """s(a) = V^T F(a) for `actuator`'s source placed at the points x (P, d): shape (P, r)."""

    def mode_values_and_gradients(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """psi(x) (P, r) and its exact derivative d psi/dx (P, r, d) at points x (P, d): the derivative of exactly
        what `mode_values` computes. Optional (`offers_position_gradients`)."""
        raise not_offered(self, "mode_values_and_gradients")

    def source_projection_and_gradient(self, actuator: Actuator, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """s(a) (P, r) and its exact derivative ds/da (P, r, d) for `actuator`'s source placed at the points x
        (P, d): the derivative of exactly what `source_projection` computes. Optional
        (`offers_position_gradients`)."""
        raise not_offered(self, "source_projection_and_gradient")

    def in_single_precision(self) -> "ModalModel":
        """The same model with its costliest products (e.g. the source projection) in single precision: for the
        screening of many starts, where a relative error of ~1e-6 is far below the truncation's. Optional: the
        default is the model itself."""
        return self

    @abstractmethod
    def forcing_projection(self, t: np.ndarray) -> np.ndarray:
        """V^T F_0(t) of the fixed forcing at times t (T,): shape (T, r) (zeros without one)."""

    def simulate(self, actuators: Sequence[Actuator], horizon: float, steps: int) -> tuple[np.ndarray, ...]:
        """(times (steps+1,), y_hat (steps+1, r), g_hat (steps+1, m, r)) by Crank-Nicolson in modal coordinates.

        With the model's own time step this isolates the truncation error from the time stepping.
        """
        times = np.linspace(0.0, horizon, steps + 1)
        dt = horizon / steps
        forcing = self.forcing_projection(times)
        for actuator in actuators:
            forcing = forcing + self.source_projection(actuator, actuator.path.position(times))
        lam = self.eigenvalues
        a, b = 1 - dt / 2 * lam, 1 + dt / 2 * lam
        r, m = lam.size, self.couplings.shape[0]
        y = np.zeros((steps + 1, r))
        g = np.zeros((steps + 1, m, r))
        for k in range(steps):
            y[k + 1] = (b * y[k] + dt / 2 * (forcing[k] + forcing[k + 1])) / a
            g[k + 1] = (b * g[k] + dt / 2 * np.einsum("irs,s->ir", self.couplings, y[k] + y[k + 1])) / a
        return times, y, g
