"""The FEM model's solution: y, g_1..g_m at every degree of freedom and time step, and its discrete adjoint.

Values and spatial gradients between nodes are the finite-element functions themselves, linear in time
between steps; `pullback` is the transposed chain of the evaluation, the Crank-Nicolson steps and the
quadrature of the Gaussian sources (docs/fem.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oed.errors import InputError
from oed.core.model import FieldValues, Solution


class Stepping:
    """What the adjoint sweep reuses of a forward solve: the LU of M + dt/2 S, M - dt/2 S, the S_j, dt."""

    def __init__(self, lu, explicit, stack, dt):
        self.lu = lu
        self.explicit = explicit
        self.stack = stack  # [S_1; ...; S_m] on the free dofs
        self.dt = dt

    def __getstate__(self):
        raise TypeError("a FEM solution's factorization cannot be pickled; solve again where it is needed")


@dataclass(frozen=True)
class _Location:
    k: np.ndarray
    w: np.ndarray
    dofs: np.ndarray  # (P, k)
    values: np.ndarray  # (P, k)
    gradients: np.ndarray  # (P, k, 2)


class FEMSolution(Solution):
    """y, g_1..g_m at every degree of freedom and time step, evaluated as finite-element functions.

    `fields` is (nt+1, m+1, N). Point lookups (triangle and basis values) are cached for the last
    few point sets, as the FIM and the planners evaluate the same points at many times.
    """

    CACHE = 8

    def __init__(self, times, fields, theta, parameter_names, discretization, actuators, assembly, stepping=None):
        self.times = times
        self.fields = fields
        self.theta = theta
        self.parameter_names = tuple(parameter_names)
        self.discretization = discretization
        self.actuators = tuple(actuators)
        self.assembly = assembly
        self._stepping = stepping
        self._cache: dict = {}

    def __getstate__(self):
        return {**self.__dict__, "_stepping": None, "_cache": {}}  # the LU stays behind: pullback needs a new solve

    def domain_fim(self) -> np.ndarray:
        """int_0^T int_Omega g g^T dx dt: the FIM of observing the whole domain (mass matrix in space, the
        trapezoidal rule on the solution's times as eq. 8), the goal of a tolerance met without sensors."""
        g = self.fields[:, 1:, :]  # (K, m, N)
        mass_g = (self.assembly.mass @ g.reshape(-1, g.shape[-1]).T).T.reshape(g.shape)
        rate = np.einsum("kin,kjn->kij", g, mass_g)
        return np.trapezoid(rate, self.times, axis=0)

    def _space(self, x: np.ndarray):
        key = x.tobytes()
        hit = self._cache.get(key)
        if hit is None:
            cells, values, gradients = self.assembly.locate(x)
            hit = (self.assembly.element_dofs[:, cells].T, values, gradients)
            if len(self._cache) >= self.CACHE:
                self._cache.pop(next(iter(self._cache)))
            self._cache[key] = hit
        return hit

    def _locate(self, x, t) -> _Location:
        x = np.atleast_2d(np.asarray(x, dtype=float))
        if x.ndim != 2 or x.shape[1] != 2:
            raise InputError("x", f"must be points (P, 2), got shape {x.shape}")
        t = np.broadcast_to(np.asarray(t, dtype=float), (x.shape[0],))
        tf, nt = self.times[-1], self.times.size - 1
        if np.any((t < -1e-12) | (t > tf * (1 + 1e-12))) or not np.all(np.isfinite(t)):
            raise InputError("t", f"times must lie in [0, {tf}]")
        s = np.clip(t / tf * nt, 0, nt)
        k = np.minimum(np.floor(s).astype(int), nt - 1)
        dofs, values, gradients = self._space(x)
        return _Location(k, s - k, dofs, values, gradients)

    def evaluate(self, x, t, gradient=False) -> FieldValues:
        at = self._locate(x, t)
        w = at.w[:, None, None]
        # (P, m+1, k): the fields at each point's dofs, interpolated in time
        local = (1 - w) * self.fields[at.k[:, None], :, at.dofs].transpose(0, 2, 1) \
            + w * self.fields[(at.k + 1)[:, None], :, at.dofs].transpose(0, 2, 1)
        values = np.einsum("pfk,pk->pf", local, at.values)
        out = FieldValues(y=values[:, 0], g=values[:, 1:])
        if gradient:
            d = np.einsum("pfk,pkd->pfd", local, at.gradients)
            out.dy, out.dg = d[:, 0], d[:, 1:]
        return out

    def pullback(self, x, t, g_bar, y_bar=None) -> list[np.ndarray]:
        """Gradients of J = sum_p g_bar[p] . g(x_p, t_p) + y_bar[p] y(x_p, t_p) w.r.t. each actuator's points.

        The discrete adjoint of `evaluate` and `FEMModel.solve`: (1) the evaluation transposed gives
        cotangents c^k of the fields at the free dofs; (2) a backward sweep with the forward LU
        (A = M + dt/2 S, E = M - dt/2 S, mu^{nt+1} = lambda^{nt+1} = 0):

            A^T mu_j^k   = c_gj^k + E^T mu_j^{k+1}
            A^T lambda^k = c_y^k  + E^T lambda^{k+1} - dt/2 sum_j S_j^T (mu_j^k + mu_j^{k+1});

        (3) dJ/dF^k = dt/2 (lambda^k + lambda^{k+1}) reaches the forcing at the quadrature points
        through F = B^T W f, and each Gaussian source's position through its derivative and the
        path's interpolation weights. Cost: about one forward solve.
        """
        at = self._locate(x, t)
        p, m = at.k.size, len(self.parameter_names)
        cotangent = self.pullback_cotangent(g_bar, y_bar, p, m)
        if not self.actuators:
            return []
        if self._stepping is None:
            raise NotImplementedError("this solution does not carry the forward factorization: solve it with "
                                      "FEMModel.solve to pull gradients back")
        nt = self.times.size - 1
        c = np.zeros((nt + 1, m + 1, self.assembly.n_dofs))
        for weight, k in ((1 - at.w, at.k), (at.w, at.k + 1)):
            contribution = (weight[:, None, None] * cotangent[:, :, None] * at.values[:, None, :])  # (P, m+1, k)
            np.add.at(c, (k[:, None, None], np.arange(m + 1)[None, :, None], at.dofs[:, None, :]), contribution)
        c = c[:, :, self.assembly.free]
        f_bar = self._adjoint_sweep(c)  # (nt+1, N_f): dJ/dF^k
        q_bar = (self.assembly.load_free.T @ f_bar.T).T  # (nt+1, Q): dJ/df(x_q, t_k)
        return [a.forcing_pullback(self.times, self.assembly.xq, q_bar) for a in self.actuators]

    def _adjoint_sweep(self, c: np.ndarray) -> np.ndarray:
        st = self._stepping
        half, nt = st.dt / 2, self.times.size - 1
        m, nf = c.shape[1] - 1, c.shape[2]
        explicit_t = st.explicit.T.tocsr()
        stack_t = st.stack.T.tocsr()
        lam_next = np.zeros(nf)
        mu_next = np.zeros((nf, m))
        f_bar = np.zeros((nt + 1, nf))
        for k in range(nt, 0, -1):
            mu = st.lu.solve(np.asfortranarray(c[k, 1:].T + explicit_t @ mu_next), trans="T")
            lam = st.lu.solve(c[k, 0] + explicit_t @ lam_next - half * (stack_t @ (mu + mu_next).T.ravel()),
                              trans="T")
            f_bar[k] = half * (lam + lam_next)
            lam_next, mu_next = lam, mu
        f_bar[0] = half * lam_next
        return f_bar
