"""The error of the modal reduced model against the full PDE along a plan's paths (`info["reduced_model"]`)."""

from __future__ import annotations

import numpy as np

from oed.core.problem import Trajectories


def reduced_model_error(planner, check, positions, g_nlp, fim_model) -> dict:
    """The reduced model of `planner` (a `PyomoModalPlanner` after a solve) against the full PDE along the plan's
    paths.

    modal_g_error: the modal model stepped like the full model (its Crank-Nicolson and nt) against the full
    g at the sensors, max error / max |g| per parameter (the truncation alone); nlp_g_error: the NLP's g at
    the collocation points against the full g there (truncation, balancing, collocation, fits);
    fim_error: |M_nlp - M_hifi|_F / |M_hifi|_F.
    """
    problem, solution = planner.problem, check.solution
    sensors, actuators = problem.fleet_along(Trajectories(planner.times, positions))
    t_full, _, g_hat = planner.modal.simulate(actuators, float(solution.times[-1]), solution.times.size - 1)
    m = g_nlp.shape[2]
    modal_err, nlp_err, scale = np.zeros(m), np.zeros(m), np.zeros(m)
    for n, sensor in enumerate(sensors):
        x_full = sensor.path.position(t_full)
        exact = solution.evaluate(x_full, t_full).g
        approx = np.einsum("kr,kir->ki", planner.modal.mode_values(x_full), g_hat)
        scale = np.maximum(scale, np.abs(exact).max(axis=0))
        modal_err = np.maximum(modal_err, np.abs(approx - exact).max(axis=0))
        exact_c = solution.evaluate(sensor.path.position(planner.times), planner.times).g
        nlp_err = np.maximum(nlp_err, np.abs(g_nlp[n] - exact_c).max(axis=0))
    scale = np.where(scale > 0, scale, 1.0)
    out = {"formulation": planner.formulation, "modes": planner.modal.modes,
           "modal_g_error": float((modal_err / scale).max()), "nlp_g_error": float((nlp_err / scale).max()),
           "fim_error": float(np.linalg.norm(fim_model - check.fim) / np.linalg.norm(check.fim)),
           "modal_g_error_per_parameter": (modal_err / scale).round(6).tolist(),
           "nlp_g_error_per_parameter": (nlp_err / scale).round(6).tolist()}
    if planner.response is not None:
        out["balanced_states"] = planner.response.order
        out["balanced_error_bound"] = planner.response.error_bound
    return out
