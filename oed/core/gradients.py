"""Exact gradients of a design criterion with respect to sensor and actuator paths.

With M the FIM of eq. 8 by the trapezoidal rule of `oed.core.fim` (time nodes t_q,
weights w_q of the solution or of a window), the criterion Psi(M + prior) and
G = dPsi/dM (symmetric),

    dPsi = trace(G dM) = sum_j sum_q (2 w_q / sigma_j^2) (G g_jq) . dg_jq,   g_jq = g(x_j(t_q), t_q),

so every sample of every sensor carries the cotangent g_bar = 2 w_q G g / sigma_j^2 of
its sensitivities. Through the sensor's own position, dg = (dg/dx) dx with
dx = W dpoints (`Path.interpolation_weights`); through the inputs, the solution
pulls the same cotangents back to the actuators' paths (`Solution.pullback`).
Both are the exact derivatives of the computed Psi (for E-optimality, where the
smallest eigenvalue is simple), not of a continuous model of it. Only the
`Solution` interface is used, so any model that implements `evaluate(...,
gradient=True)` and `pullback` gets them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from oed.core.criteria import Criterion
from oed.core.fim import fisher_information, quadrature_nodes, trapezoid_weights
from oed.core.fleet import Sensor
from oed.core.geometry import Window
from oed.core.model import Solution
from oed.errors import InputError

__all__ = ["CriterionGradient", "criterion_gradient"]


@dataclass
class CriterionGradient:
    """Psi(M + prior) and its derivatives with respect to the paths' points."""

    value: float
    fim: np.ndarray  # M + prior: the matrix Psi and its gradient are taken at
    sensors: list[np.ndarray] = field(default_factory=list)  # dPsi / d sensor.path.points, one per sensor
    actuators: list[np.ndarray] = field(default_factory=list)  # dPsi / d actuator.path.points, per solution.actuators


def criterion_gradient(
    solution: Solution,
    sensors: Sequence[Sensor],
    criterion: Criterion,
    prior_fim: np.ndarray | None = None,
    window: Window | None = None,
) -> CriterionGradient:
    """Psi of the sensors' FIM (+ prior) over the solution's horizon or `window`, and its path gradients.

    Sensor gradients come from the spatial derivatives of `solution.evaluate`; actuator
    gradients from `solution.pullback` (computed only if the solution has actuators).
    """
    sensors = list(sensors)
    m = len(solution.parameter_names)
    fim = fisher_information(solution, sensors, window)
    if prior_fim is not None:
        prior_fim = np.asarray(prior_fim, dtype=float)
        if prior_fim.shape != (m, m) or not np.all(np.isfinite(prior_fim)):
            raise InputError("prior_fim", f"must be a finite {m}x{m} matrix, got shape {prior_fim.shape}")
        fim = fim + prior_fim
    value = float(criterion.value(fim))
    if not np.isfinite(value):
        raise InputError("sensors", f"{criterion.name} = {value}: the FIM is singular for these sensors, "
                         "so Psi has no gradient")
    g_psi = criterion.gradient(fim)
    g_psi = (g_psi + g_psi.T) / 2  # symmetric by contract; symmetrize roundoff

    t = quadrature_nodes(solution, window)
    weights = trapezoid_weights(t)
    sensor_gradients, points, cotangents = [], [], []
    for sensor in sensors:
        x = sensor.path.position(t)
        values = solution.evaluate(x, t, gradient=True)
        g_bar = (2 * weights / sensor.sigma**2)[:, None] * (values.g @ g_psi)
        d_position = np.einsum("qa,qak->qk", g_bar, values.dg)
        sensor_gradients.append(sensor.path.interpolation_weights(t).T @ d_position)
        points.append(x)
        cotangents.append(g_bar)
    actuator_gradients = []
    if solution.actuators:
        if sensors:
            actuator_gradients = solution.pullback(np.concatenate(points), np.tile(t, len(sensors)),
                                                   np.concatenate(cotangents))
        else:
            actuator_gradients = [np.zeros_like(a.path.points) for a in solution.actuators]
    return CriterionGradient(value, fim, sensor_gradients, actuator_gradients)
