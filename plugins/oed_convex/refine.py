"""The off-grid refinement: the rounded sensors moved to a local optimum of the criterion by a gradient method."""

from __future__ import annotations

import numpy as np

from oed.core.fim import static_fim_and_gradient
from oed.core.robust import epigraph_minimize
from oed_convex.setting import StaticSetting


def fim_and_gradient(problem: StaticSetting, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`static_fim_and_gradient` of the setting's solution, or for a robust setting the samples' FIMs stacked
    block-diagonally (S m, S m) with their derivatives (N, d, S m, S m)."""
    if not problem.solutions:
        return static_fim_and_gradient(problem.solution, points, problem.sigmas, problem.window)
    parts = [static_fim_and_gradient(s, points, problem.sigmas, problem.window) for s in problem.solutions]
    m, count = parts[0][0].shape[0], len(parts)
    fim = np.zeros((count * m, count * m))
    dfim = np.zeros(parts[0][1].shape[:2] + fim.shape)
    for k, (f, df) in enumerate(parts):
        fim[k * m:(k + 1) * m, k * m:(k + 1) * m] = f
        dfim[:, :, k * m:(k + 1) * m, k * m:(k + 1) * m] = df
    return fim, dfim


def refine_off_grid(problem: StaticSetting, points: np.ndarray, prior: np.ndarray):
    """Move N stationary sensors off the grid to a local optimum of the criterion.

    The criterion of M(x) + prior and its exact gradient (chain rule through
    `oed.core.fim.static_fim_and_gradient`) go to L-BFGS-B within the region, or to
    SLSQP when keep-out discs add |x_j - c|^2 >= r^2; a robust worst or cvar goes to SLSQP
    on its exact epigraph form (`oed.core.robust.epigraph_minimize`). Returns the points
    and a report; the points are kept if the local method makes things worse.
    """
    from scipy.optimize import minimize  # deferred: scipy.optimize takes about a second to import

    criterion = problem.criterion
    n, d = points.shape
    lo, hi = np.array(problem.region.lower), np.array(problem.region.upper)

    z0 = points.ravel().astype(float)
    fim0 = fim_and_gradient(problem, points)[0] + prior
    # a ridge far below the design's information keeps trial points of the line search
    # where M is singular (e.g. on the Dirichlet boundary) finite and informative
    ridge = 1e-9 * float(np.trace(fim0)) / len(fim0) * np.eye(len(fim0))

    walled = not problem.region.is_convex_box()

    def value_and_gradient(z, ridge=ridge):
        x = z.reshape(n, d)
        if walled:  # a line search's trial point may leave the region, where a model may have no field: read
            x = problem.region.nearest_inside(x, margin=1e-9)  # it at the nearest point inside (the rows push back)
        fim, dfim = fim_and_gradient(problem, x)
        fim = fim + prior + ridge
        return float(criterion.value(fim)), np.einsum("ab,jkab->jk", criterion.gradient(fim), dfim).ravel()

    def per_sample(z):  # a non-smooth robust aggregate's epigraph rows: each sample's Psi and its gradient
        x = problem.region.nearest_inside(z.reshape(n, d), margin=1e-9) if walled else z.reshape(n, d)
        fim, dfim = fim_and_gradient(problem, x)
        return criterion.per_sample_and_gradients(fim + prior + ridge, dfim.reshape((n * d,) + fim.shape))

    psi_grid = float(criterion.value(fim0))
    bounds = [(lo[k], hi[k]) for _ in range(n) for k in range(d)]
    keep_out = tuple(getattr(problem, "keep_out", ()))
    region = problem.region
    epigraph = getattr(criterion, "epigraph", False)
    if keep_out or walled or epigraph:
        constraints = [{"type": "ineq", "fun": lambda z, j=j, c=np.asarray(c, float), r=r:
                        float(np.sum((z.reshape(n, d)[j] - c) ** 2) - r**2)}
                       for j in range(n) for c, r in keep_out]
        if walled:  # every sensor inside the region: its signed distance, exact with its gradient
            def inside(z):
                return region.signed_distance(z.reshape(n, d))

            def inside_jacobian(z):
                grad = region.signed_distance_gradient(z.reshape(n, d))
                jac = np.zeros((n, n * d))
                for j in range(n):
                    jac[j, j * d:(j + 1) * d] = grad[j]
                return jac

            constraints.append({"type": "ineq", "fun": inside, "jac": inside_jacobian})
        options = {"maxiter": 200, "ftol": 1e-12}
        if epigraph:
            result = epigraph_minimize(per_sample, z0, criterion.weights, criterion.aggregate, criterion.reference,
                                       bounds, constraints, options)
        else:
            result = minimize(value_and_gradient, z0, jac=True, method="SLSQP", bounds=bounds,
                              constraints=constraints, options=options)
    else:
        result = minimize(value_and_gradient, z0, jac=True, method="L-BFGS-B", bounds=bounds,
                          options={"maxiter": 200, "gtol": 1e-9})
    z = np.clip(result.x, np.tile(lo, n), np.tile(hi, n))
    outside = False
    if walled:  # SLSQP meets its rows to its tolerance: a point that far outside goes to the nearest inside
        outside = not bool(np.all(region.contains(z.reshape(n, d), 1e-6)))
        z = region.nearest_inside(z.reshape(n, d)).ravel()
    psi = value_and_gradient(z, ridge=0.0)[0]
    kept = psi <= psi_grid and not outside  # a point SLSQP left outside the region keeps the grid's design
    report = {
        "method": ("SLSQP on the epigraph form" if epigraph else "SLSQP") if keep_out or walled or epigraph
        else "L-BFGS-B",
        "success": bool(result.success),
        "message": str(result.message),
        "iterations": int(result.nit),
        "psi_grid": psi_grid,
        "psi_refined": psi if kept else psi_grid,
        "max_move": float(np.abs(z - z0).max()) if kept else 0.0,
    }
    if outside:
        report["message"] += " (a refined point lay outside the region: the grid's design kept)"
    return (z.reshape(n, d) if kept else points), report


