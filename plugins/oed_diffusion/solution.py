"""The diffusion model's solution: its fields on the grid, evaluated by cubic B-splines in space and linearly in
time, and the discrete adjoint of that evaluation and of the Crank-Nicolson steps (`DiffusionSolution.pullback`;
the scheme is described in `oed_diffusion.model`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oed.core import spline
from oed.core.model import FieldValues, Readout, Solution
from oed.errors import InputError
from oed_diffusion.bounds import field_bounds as spline_field_bounds


@dataclass(frozen=True)
class _Location:
    """Where evaluation points fall: time interval and weight, spline cells and bases, boundary mask."""

    k: np.ndarray  # time interval [t_k, t_k+1]
    w: np.ndarray  # weight of t_k+1
    i1: np.ndarray
    i2: np.ndarray
    b1: np.ndarray  # (P, 4) B-spline weights along x1
    b2: np.ndarray
    db1: np.ndarray  # d/du
    db2: np.ndarray
    on_boundary: np.ndarray  # (P,) bool: y = g = 0 there exactly


class DiffusionSolution(Solution):
    """Fields on the grid at every time step, evaluated by cubic splines in space.

    `node_fields` is (nt+1, m+1, n+2, n+2): [y, g_1..g_m] at all nodes, boundary included.
    Solutions from `Diffusion2D.solve` carry its `Stepping`, which `pullback` needs.
    """

    def __init__(self, times, node_fields, theta, parameter_names, discretization, actuators=(), stepping=None):
        self.times = times
        self.actuators = tuple(actuators)
        self.node_fields = node_fields
        self.theta = theta
        self.parameter_names = tuple(parameter_names)
        self.discretization = discretization
        self.n_intervals = node_fields.shape[-1] - 1
        self._stepping = stepping
        self._fit = spline.coefficient_matrix(node_fields.shape[-1])  # (n+4, n+2): node values -> coefficients
        # coefficients laid out (time, c1, c2, field) so one gather takes a 4x4 block of all fields;
        # c = B V B^T per time and field, as two batched matrix products (solve's fields are already in
        # this layout, so the moveaxis below copies nothing)
        values = np.ascontiguousarray(np.moveaxis(node_fields, 1, 3))
        nt1, n2, _, f = values.shape
        c = np.matmul(self._fit, values.reshape(nt1, n2, n2 * f)).reshape(nt1 * (n2 + 2), n2, f)
        self._coef = np.matmul(self._fit, c).reshape(nt1, n2 + 2, n2 + 2, f)

    @staticmethod
    def _check_points(x: np.ndarray) -> None:
        """Points (..., 2) inside the unit square, to roundoff; the first outside named."""
        outside = np.any((x < -1e-9) | (x > 1 + 1e-9), axis=-1)
        if np.any(outside):
            raise InputError("x", f"point {x[outside][0].tolist()} lies outside the domain [0, 1]^2")

    def _time_location(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The step k and weight w of times t inside the solve's span (linear in time between its steps)."""
        tf, nt = self.times[-1], self.times.size - 1
        if np.any((t < -1e-12) | (t > tf * (1 + 1e-12))):
            raise InputError("t", f"times must lie in [0, {tf}]")
        return spline.locate(t / tf * nt, nt)

    def _locate(self, x, t) -> _Location:
        x = np.atleast_2d(np.asarray(x, dtype=float))
        t = np.broadcast_to(np.asarray(t, dtype=float), (x.shape[0],))
        self._check_points(x)
        k, w = self._time_location(t)
        n = self.n_intervals
        i1, u1 = spline.locate(x[:, 0] * n, n)
        i2, u2 = spline.locate(x[:, 1] * n, n)
        b1, db1 = spline.basis(u1)
        b2, db2 = spline.basis(u2)
        return _Location(k, w, i1, i2, b1, b2, db1, db2, np.any((x <= 0.0) | (x >= 1.0), axis=1))

    def readout(self, times) -> "DiffusionReadout":
        return DiffusionReadout(self, times)

    def field_bounds(self, times, points1, points2):
        """g, dg/dx on a tensor grid and the spline's second-derivative bounds (`oed_diffusion.bounds`)."""
        return spline_field_bounds(self, times, points1, points2)

    def evaluate(self, x, t, gradient=False) -> FieldValues:
        at = self._locate(x, t)
        n, w = self.n_intervals, at.w
        # the 4 x 4 coefficient block of every point at t_k and t_k+1, gathered by flat index (one take each)
        _, c1, c2, fields = self._coef.shape
        flat = self._coef.reshape(-1, fields)
        block_offsets = (np.arange(4)[:, None] * c2 + np.arange(4)).ravel()  # (16,)
        first = ((at.k * c1 + at.i1) * c2 + at.i2)[:, None] + block_offsets  # (P, 16)
        block = (1 - w)[:, None, None] * flat[first]
        block += w[:, None, None] * flat[first + c1 * c2]
        # the values summed as they always were (fits such as the estimator's follow their roundoff)
        values = np.einsum("pa,pb,pabf->pf", at.b1, at.b2, block.reshape(w.size, 4, 4, fields))
        # Dirichlet data: y = g = 0 on the boundary exactly, not up to the spline's roundoff
        # (which would make a boundary sensor's FIM 1e-33 instead of singular)
        values[at.on_boundary] = 0.0
        out = FieldValues(y=values[:, 0], g=values[:, 1:])
        if gradient:  # the tensor-product bases of d/dx1 and d/dx2 as rows: one batched product gives both
            rows = np.stack([at.db1[:, :, None] * at.b2[:, None, :], at.b1[:, :, None] * at.db2[:, None, :]], axis=1)
            both = n * np.matmul(rows.reshape(w.size, 2, 16), block)  # (P, 2, F)
            out.dy = both[:, :, 0]
            out.dg = both[:, :, 1:].transpose(0, 2, 1)
        return out

    def pullback(self, x, t, g_bar, y_bar=None) -> list[np.ndarray]:
        """Gradients of J = sum_p g_bar[p] . g(x_p, t_p) + y_bar[p] y(x_p, t_p) w.r.t. each actuator's points.

        The discrete adjoint of exactly what `evaluate` and `Diffusion2D.solve` compute, in
        reverse order: (1) the evaluation transposed (time weights, spline bases, the
        coefficient fit B V B^T, the Dirichlet zeros) gives cotangents c^k of the fields at
        the interior nodes; (2) one backward sweep of the adjoint Crank-Nicolson system with
        the forward LU (M = I - dt/2 A, E = I + dt/2 A, mu^{nt+1} = lambda^{nt+1} = 0):

            M^T mu^k     = c_g^k + E^T mu^{k+1}
            M^T lambda^k = c_y^k + E^T lambda^{k+1} + dt/2 sum_i A_i^T (mu_i^k + mu_i^{k+1}),

        lagged like the forward sweep; (3) dJ/dF^k = dt/2 (lambda^k + lambda^{k+1}) is taken
        through each Gaussian source to its position at t_k and through the path's
        interpolation weights to its points. Cost: about one forward solve.
        """
        at = self._locate(x, t)
        p, m = at.k.size, len(self.parameter_names)
        cotangent = self.pullback_cotangent(g_bar, y_bar, p, m)
        cotangent[at.on_boundary] = 0.0  # the values there are constants (the Dirichlet zeros)
        if not self.actuators:
            return []
        if self._stepping is None:
            raise NotImplementedError("this solution does not carry the forward factorization: solve it with "
                                      "Diffusion2D.solve to pull gradients back")
        if self._stepping.startup or self._stepping.every > 1:
            raise NotImplementedError("the discrete adjoint is that of Crank-Nicolson steps, all kept: actuator "
                                      "gradients need model.startup_steps = 0 and model.store_every = 1")
        f_bar = self._adjoint_sweep(self._node_cotangents(at, cotangent))
        n = self.n_intervals - 1
        f_bar = f_bar.reshape(-1, n, n)
        return [actuator.forcing_pullback_grid(self.times, self._stepping.nodes, f_bar) for actuator in self.actuators]

    def _node_cotangents(self, at: _Location, cotangent: np.ndarray) -> np.ndarray:
        """Transpose of evaluate's values: cotangents (nt+1, m+1, N) of the fields at the interior nodes.

        A point's value is sum_ab b1_a b2_b C[k, i1+a, i2+b] with C = B V B^T (time-weighted), so
        its cotangent reaches the nodal values V as the rank-one (B_rows^T b1)(B_rows^T b2)^T.
        """
        n = self.n_intervals - 1
        interior_fit = self._fit[:, 1:-1]  # boundary values are the Dirichlet data, not unknowns
        r = np.arange(4)
        u1 = np.einsum("pa,pac->pc", at.b1, interior_fit[at.i1[:, None] + r])  # (P, n)
        u2 = np.einsum("pa,pac->pc", at.b2, interior_fit[at.i2[:, None] + r])
        nodes = np.concatenate([at.k, at.k + 1])  # each point reaches two time nodes
        weights = np.concatenate([1 - at.w, at.w])
        point = np.concatenate([np.arange(at.k.size)] * 2)
        keep = weights != 0
        nodes, weights, point = nodes[keep], weights[keep], point[keep]
        order = np.argsort(nodes, kind="stable")
        nodes, weights, point = nodes[order], weights[order], point[order]
        out = np.zeros((self.times.size, cotangent.shape[1], n, n))
        starts = np.flatnonzero(np.r_[True, nodes[1:] != nodes[:-1]])
        for start, stop in zip(starts, np.r_[starts[1:], nodes.size]):
            q = point[start:stop]
            scaled = (weights[start:stop, None] * cotangent[q]).T[:, :, None] * u1[q][None]  # (F, Q, n)
            out[nodes[start]] = np.matmul(scaled.transpose(0, 2, 1), u2[q])
        return out.reshape(self.times.size, cotangent.shape[1], n * n)

    def _adjoint_sweep(self, c: np.ndarray) -> np.ndarray:
        """dJ/dF^k (nt+1, N) from field cotangents c (nt+1, m+1, N), by the transposed scheme."""
        st = self._stepping
        half, nt = st.dt / 2, self.times.size - 1
        c_y, c_g = c[:, 0], c[:, 1:]
        f_bar = np.zeros(c_y.shape)
        # right-hand sides [lambda | mu_1..mu_m] column-major, as SuperLU takes them; mu^T (m, N) views
        rhs = np.empty(c.shape[1:][::-1], order="F")
        # E^T v + r = 2 v + r - M^T v: each step is u^k = M^-T (2 u^{k+1} + r) - u^{k+1}
        lam_next = np.zeros(c.shape[2])  # lambda^{k+2}
        mu_after = np.zeros(c_g.shape[1:])  # mu^{k+2}
        mu_next = st.solve_transposed(c_g[nt].T).T  # mu^{nt}
        for k in range(nt - 1, 0, -1):  # solve [lambda^{k+1}, mu^k] at once
            np.multiply(lam_next, 2, out=rhs[:, 0])
            rhs[:, 0] += c_y[k + 1] + half * st.apply_operators_transposed(mu_next + mu_after)
            np.multiply(mu_next.T, 2, out=rhs[:, 1:])
            rhs[:, 1:] += c_g[k].T
            x = st.solve_transposed(rhs)
            lam = x[:, 0] - lam_next  # lambda^{k+1}
            f_bar[k + 1] = half * (lam + lam_next)
            lam_next, mu_after, mu_next = lam, mu_next, x[:, 1:].T - mu_next
        lam = st.solve_transposed(c_y[1] + 2 * lam_next
                                  + half * st.apply_operators_transposed(mu_next + mu_after)) - lam_next  # lambda^1
        f_bar[1] = half * (lam + lam_next)
        f_bar[0] = half * lam
        return f_bar


class DiffusionReadout(Readout):
    """g and its gradient at points that move, at fixed times: `DiffusionSolution.evaluate` with the work that
    depends only on the times done once. The sensitivities' spline coefficients are blended in time for each
    of the Q times (the solution's linear interpolation between its steps) into one slab, viewed as every
    4 x 4 block of coefficients a point can need; a call gathers each point's block (one fancy index) and
    contracts it with the bases [b, b'] along x2, then along x1 (two batched products). Equal to `evaluate` up to
    roundoff (its sums are ordered differently); the Dirichlet zeros on the boundary as there."""

    def __init__(self, solution: DiffusionSolution, times):
        super().__init__(solution, times)
        k, w = solution._time_location(self.times)
        coef = solution._coef[..., 1:]  # (nt+1, c1, c2, m): g only
        slab = (1 - w)[:, None, None, None] * coef[k]
        slab += w[:, None, None, None] * coef[k + 1]
        # (Q, c1 - 3, c2 - 3, m, 4, 4): the block whose corner is each coefficient, a view (nothing copied)
        self._blocks = np.lib.stride_tricks.sliding_window_view(slab, (4, 4), axis=(1, 2))
        self._time_index = np.arange(self.times.size)
        self._n = solution.n_intervals

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.solution._check_points(x)
        n = self._n
        scaled = x * n
        cell = np.clip(np.floor(scaled).astype(np.intp), 0, n - 1)
        block = self._blocks[self._time_index, cell[..., 0], cell[..., 1]]  # (S, Q, m, 4, 4)
        b, db = spline.basis(scaled - cell)  # (S, Q, 2, 4)
        along_x2 = np.stack([b[..., 1, :], n * db[..., 1, :]], axis=-1)[:, :, None]  # (S, Q, 1, 4, 2)
        along_x1 = np.stack([b[..., 0, :], n * db[..., 0, :]], axis=-2)[:, :, None]  # (S, Q, 1, 2, 4)
        both = np.matmul(along_x1, np.matmul(block, along_x2))  # (S, Q, m, 2, 2): [[g, dg/dx2], [dg/dx1, .]]
        g = both[..., 0, 0]
        g[np.any((x <= 0.0) | (x >= 1.0), axis=-1)] = 0.0
        return g, np.stack([both[..., 1, 0], both[..., 0, 1]], axis=-1)
