"""The reduced-space NLP by Ipopt (CasADi): Psi as a `casadi.Callback` with its exact gradient, L-BFGS Hessian.

The constraints are written symbolically (CasADi SX) from the same `FeasibleSet`:
speed rows linear in the knots, separation rows quadratic, bounds on the knots;
their Jacobians and Hessians are exact. Only Psi goes through the callback: one
PDE solve per new point, the adjoint only when Ipopt asks for the gradient, both
cached by `planner.Objective`. The Lagrangian Hessian is Ipopt's limited-memory
approximation (hessian_approximation = limited-memory), since Psi's Hessian
would cost a PDE solve per direction.
"""

from __future__ import annotations

import numpy as np


def _callbacks(objective, n: int):
    import casadi as ca  # deferred (all CasADi imports here): only a solve needs it

    class Gradient(ca.Callback):
        def __init__(self, name, opts=None):
            ca.Callback.__init__(self)
            self.construct(name, opts or {})

        def get_n_in(self):
            return 2  # x and the nominal output

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return ca.Sparsity.dense(n, 1) if i == 0 else ca.Sparsity.dense(1, 1)

        def get_sparsity_out(self, i):
            return ca.Sparsity.dense(1, n)

        def eval(self, arg):
            return [objective.gradient(np.asarray(arg[0]).ravel())[None, :]]

    class Psi(ca.Callback):
        def __init__(self, name, opts=None):
            ca.Callback.__init__(self)
            self.construct(name, opts or {})

        def get_n_in(self):
            return 1

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return ca.Sparsity.dense(n, 1)

        def get_sparsity_out(self, i):
            return ca.Sparsity.dense(1, 1)

        def eval(self, arg):
            return [objective.value(np.asarray(arg[0]).ravel())]

        def has_jacobian(self):
            return True

        def get_jacobian(self, name, inames, onames, opts):
            self._gradient = Gradient(name, opts)
            return self._gradient

    return Psi("psi")


def solve_with_ipopt(objective, feasible, z0: np.ndarray, options):
    import casadi as ca  # deferred: only a solve needs CasADi

    n = feasible.size
    psi = _callbacks(objective, n)
    x = ca.MX.sym("z", n)
    rows, lbg, ubg = [], [], []
    if feasible.speed_rows.size:
        rows.append(ca.mtimes(ca.DM(feasible.speed_rows), x))
        lbg.append(feasible.speed_low)
        ubg.append(feasible.speed_high)
    if feasible.separations:
        rows.append(_separation_rows(feasible, x))
        count = feasible.separation_values(z0).size
        lbg.append(np.zeros(count))
        ubg.append(np.full(count, np.inf))
    g = ca.vertcat(*rows) if rows else ca.MX(0, 1)
    solver = ca.nlpsol("reduced_space", "ipopt", {"x": x, "f": psi(x), "g": g}, {
        "print_time": False, "error_on_fail": False,
        "ipopt": {"print_level": 0, "sb": "yes", "hessian_approximation": "limited-memory",
                  "max_iter": options.max_iter, "tol": options.tol, "acceptable_tol": 1e3 * options.tol,
                  # the constraints are the design's: kept, not relaxed by Ipopt's default 1e-8 and 1e-4
                  "bound_relax_factor": 0.0, "constr_viol_tol": 1e-10}})
    result = solver(x0=z0, lbx=feasible.lower, ubx=feasible.upper,
                    lbg=np.concatenate(lbg) if lbg else [], ubg=np.concatenate(ubg) if ubg else [])
    stats = solver.stats()
    z = np.clip(np.asarray(result["x"]).ravel(), feasible.lower, feasible.upper)
    free = feasible.free()
    z[~free] = feasible.lower[~free]
    status = stats.get("return_status", "Unknown")
    return z, status, status == "Solve_Succeeded", int(stats.get("iter_count", -1))


def _separation_rows(feasible, x):
    """q_i - L_i^2/4 - R^2 at both ends of every sample interval, as `FeasibleSet.separation_values` computes."""
    import casadi as ca  # deferred: only a solve needs CasADi

    w = ca.DM(feasible.sample_weights)
    d, k = feasible.dim, feasible.n_knots
    out = []
    for s in feasible.separations:
        za = ca.reshape(x[feasible.index(s.first)], d, k).T  # (K, d)
        xa = ca.mtimes(w, za)
        if s.second is not None:
            xb = ca.mtimes(w, ca.reshape(x[feasible.index(s.second)], d, k).T)
        else:
            xb = ca.DM(s.other_at_samples)
        rel = xa - xb
        q = ca.sum2(rel**2)
        step = rel[1:, :] - rel[:-1, :]
        l2 = ca.sum2(step**2)
        out.append(ca.vertcat(q[:-1] - l2 / 4, q[1:] - l2 / 4) - s.radius**2)
    return ca.vertcat(*out)
