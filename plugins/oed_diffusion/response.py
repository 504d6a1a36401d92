"""Response kernels: the sensitivities g at static sensors as a function of moving Gaussian sources' paths.

The field is linear in its forcing, and the Crank-Nicolson scheme of `oed_diffusion.model` is time invariant
in the pair sums s^k = F^k + F^{k+1} (y^0 = g^0 = 0): the value of g_i at a sensor at step q is

    g_i(x_s, t_q) = g0 + sum_{k=0}^{q-1} < T_{s,i}(q - 1 - k), s^k >,

with one kernel T_{s,i}(l) (a field on the interior nodes) per sensor, parameter and lag l. One adjoint sweep
of the scheme from the sensor's observation at the last step gives every lag at once (`kernels`: the
transposed Crank-Nicolson system with the forward LU, batched over sensors and parameters). A Gaussian
source amplitude * exp(-width |x - a|^2) is separable, so the kernel's response to a source at a,
R(l, a) = <T(l), G_a>, is E T(l) E^T at the grid nodes a (E the 1-D Gaussians), and between nodes a
tensor cubic B-spline in a (oed.core.spline, not-a-knot): with the source at a(t_k) sampled at the solve's times as
`Diffusion2D.solve` does,

    g_i(x_s, t_q) = g0 + amplitude sum_{k<q} [R(q-1-k, a(t_k)) + R(q-1-k, a(t_k+1))].

Error against the full solve: only the spline in the source position (h^4 R''''; R is a Gaussian of width
50 smoothed by the diffusion) on a grid of at least POSITION_NODES nodes per axis (the model's own when finer),
and the coefficients' single precision (1e-7 relative). At the default grid on Table 1's setup 3
(`python benchmarks/bench_search.py`): g within 5e-6 of max |g|, Psi_D within 1e-5, its gradient within 2e-4
of the largest entry; tests/test_search.py checks the same against the full solve on a coarse grid.
Cost: about one forward solve for the sweep, then an evaluation is a gather of
(nt^2 / 2) x 16 spline coefficients per sensor and parameter and one sparse sum (milliseconds).
Sensors must be static: a moving sensor's kernel changes with every observation time.
"""

from __future__ import annotations

import copy
from typing import Sequence

import numpy as np
import scipy.sparse as sp

from oed.core import spline
from oed.core.fim import quadrature_nodes
from oed.core.fleet import Sensor
from oed.core.geometry import Path, Window
from oed.core.model import SourceResponse


POSITION_NODES = 61  # the source-position grid of the kernels' spline: h = 1/60 (or the model's)
GROUP = 24  # source samples gathered together (each group up to the last lag its first sample reaches)


class GaussianResponse(SourceResponse):
    """g at static sensors (S, Q, m) for Gaussian sources moved along given samples of their paths."""

    def __init__(self, model, theta: np.ndarray, horizon: float, sensors: Sequence[Sensor], window: Window,
                 given_actuators: Sequence, sources: Sequence, precision=np.float32):
        base = model.solve(theta, horizon, tuple(given_actuators))
        self.times = np.asarray(base.times, dtype=float)  # where the sources' positions are sampled
        self.observation_times = quadrature_nodes(base, window)
        points = np.array([s.path.position(self.observation_times[:1])[0] for s in sensors])
        self.sigmas = np.array([s.sigma for s in sensors], dtype=float)
        self.position_nodes = np.linspace(0.0, 1.0, max(POSITION_NODES, model.nx + 2))
        self.n_intervals = self.position_nodes.size - 1
        nt = self.times.size - 1
        # g0: the given inputs' part, and the map from the nodal times to the observation times
        self.g0 = np.array([base.evaluate(np.tile(p, (self.observation_times.size, 1)), self.observation_times).g
                            for p in points])  # (S, Q, m)
        self.observe = Path(self.times, np.zeros((nt + 1, 1))).interpolation_weights(self.observation_times)
        kernels = self._kernels(base, points)  # (nt, S m, N): lag l = 0..nt-1
        self.m = len(theta)
        self.sources = [(float(a.amplitude), float(a.width)) for a in sources]
        self._coefficients = {}
        self._last = {}
        for _, width in self.sources:
            if width not in self._coefficients:
                self._coefficients[width] = self._spline_coefficients(kernels, model.nodes, width, precision)
        # R(l, a(t_j)) reaches step q = j + l + 1 (a(t_j) the earlier end of s^k, k = j) and q = j + l
        # (the later end, k = j - 1): one sparse sum over the (j, l) grid gives every step
        j, l = np.meshgrid(np.arange(nt + 1), np.arange(nt), indexing="ij")
        j, l, p = j.ravel(), l.ravel(), np.arange(j.size)
        first, second = j + l + 1 <= nt, (j >= 1) & (j + l <= nt)
        rows = np.concatenate([(j + l + 1)[first], (j + l)[second]])
        cols = np.concatenate([p[first], p[second]])
        self.to_steps = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(nt + 1, p.size))
        self.from_steps = self.to_steps.T.tocsr()  # the pullback's, built once rather than per call
        self.error = ("response kernels of the same Crank-Nicolson scheme (one adjoint sweep), a cubic spline in the "
                      f"source position on {self.position_nodes.size}^2 nodes: error O(h^4), h = {1 / self.n_intervals:.4g}")

    # -- building ---------------------------------------------------------------

    @staticmethod
    def _kernels(base, points: np.ndarray) -> np.ndarray:
        """T_{s,i}(l) = dt/2 lambda^{nt-l} of the observation g_i(x_s, t_nt): one batched adjoint sweep."""
        st = base._stepping
        n = base.n_intervals - 1
        nt = base.times.size - 1
        half = st.dt / 2
        s_count, m = points.shape[0], len(base.parameter_names)
        at = base._locate(points, np.full(points.shape[0], base.times[-1]))
        # the spline evaluation's weights on the interior nodes, per sensor (as `_node_cotangents`)
        interior_fit = base._fit[:, 1:-1]
        r = np.arange(4)
        u1 = np.einsum("pa,pac->pc", at.b1, interior_fit[at.i1[:, None] + r])
        u2 = np.einsum("pa,pac->pc", at.b2, interior_fit[at.i2[:, None] + r])
        weights = np.einsum("pi,pj->pij", u1, u2).reshape(s_count, n * n)
        weights[at.on_boundary] = 0.0  # y = g = 0 there exactly
        operators = [st.operators[i * n * n:(i + 1) * n * n].T.tocsr() for i in range(m)]  # A_i^T
        out = np.zeros((nt, s_count * m, n * n))

        def coupling(mu):  # dt/2 A_i^T mu per (sensor, parameter), columns s * m + i
            return np.column_stack([half * (operators[i] @ mu[:, s]) for s in range(s_count) for i in range(m)])

        lam_next = np.zeros((n * n, s_count * m))
        mu_after = np.zeros((n * n, s_count))
        mu_next = st.solve_transposed(np.asfortranarray(weights.T))  # mu^{nt}
        for k in range(nt - 1, 0, -1):  # [lambda^{k+1}, mu^k]
            rhs = np.asfortranarray(np.hstack([2 * lam_next + coupling(mu_next + mu_after), 2 * mu_next]))
            x = st.solve_transposed(rhs)
            lam = x[:, :s_count * m] - lam_next
            out[nt - 1 - k] = half * lam.T  # lambda^{k+1}: lag nt - 1 - k
            lam_next, mu_after, mu_next = lam, mu_next, x[:, s_count * m:] - mu_next
        lam = st.solve_transposed(np.asfortranarray(2 * lam_next + coupling(mu_next + mu_after))) - lam_next
        out[nt - 1] = half * lam.T  # lambda^1
        return out

    def _spline_coefficients(self, kernels: np.ndarray, nodes: np.ndarray, width: float, precision) -> np.ndarray:
        """Coefficients (P+2, P+2, nt, S m) of the tensor cubic spline of R(l, a) = <T(l), G_a> in a, on the P
        position nodes: with the Gaussians E of sources at those nodes and the spline fit B, C = (B E) T(l) (B E)^T."""
        n = nodes.size - 2
        a = self.position_nodes
        gauss = np.exp(-width * (a[:, None] - nodes[None, 1:-1]) ** 2)  # (P, n)
        to_coefficients = spline.coefficient_matrix(a.size) @ gauss  # (P+2, n)
        nt, f, _ = kernels.shape
        c = to_coefficients @ kernels.reshape(nt * f, n, n) @ to_coefficients.T  # (nt f, P+2, P+2)
        size = a.size + 2
        # single precision by default: half the memory traffic of an evaluation (the gather), relative error ~1e-7
        return np.ascontiguousarray(c.reshape(nt, f, size, size).transpose(2, 3, 0, 1), dtype=precision)

    def without(self, lost):
        """The same kernels for the sources other than `lost`: g is g0 plus each source's term, so a lost
        source's term is dropped (its spline coefficients stay shared)."""
        other = copy.copy(self)
        other.sources = [s for k, s in enumerate(self.sources) if k not in set(lost)]
        other._last = {}  # keyed by source index, which the remaining sources renumber
        return other

    # -- evaluation ---------------------------------------------------------------

    def _responses(self, coefficients: np.ndarray, positions: np.ndarray, gradient: bool):
        """R(l, a_j) (T, nt, S m) at every sample j and lag l that reaches a step (j + l <= nt; zero beyond),
        and dR/da (2, T, nt, S m) if asked. The 4 x 4 coefficient blocks of a sample hold every lag and
        functional contiguously: one gather per sample, in groups of samples that share a last lag."""
        n = self.n_intervals
        i1, u1 = spline.locate(np.clip(positions[:, 0], 0, 1) * n, n)
        i2, u2 = spline.locate(np.clip(positions[:, 1], 0, 1) * n, n)
        b1, db1 = spline.basis(u1)
        b2, db2 = spline.basis(u2)
        r = np.arange(4)
        samples, lags, f = i1.size, coefficients.shape[2], coefficients.shape[3]
        values = np.zeros((samples, lags, f))
        derivatives = np.zeros((2, samples, lags, f)) if gradient else None
        weights = [(b1[:, :, None] * b2[:, None, :]).reshape(-1, 1, 16)]
        if gradient:
            weights += [(db1[:, :, None] * b2[:, None, :]).reshape(-1, 1, 16) * n,
                        (b1[:, :, None] * db2[:, None, :]).reshape(-1, 1, 16) * n]
        weights = [w.astype(coefficients.dtype) for w in weights]
        for start in range(0, samples, GROUP):
            rows = slice(start, min(start + GROUP, samples))
            last = min(lags, samples - start)  # lags l <= nt - j for the group's first sample j
            block = coefficients[(i1[rows, None] + r)[:, :, None], (i2[rows, None] + r)[:, None, :], :last]
            block = block.reshape(block.shape[0], 16, last * f)
            shape = (block.shape[0], last, f)
            values[rows, :last] = np.matmul(weights[0][rows], block).reshape(shape)
            if gradient:
                derivatives[0, rows, :last] = np.matmul(weights[1][rows], block).reshape(shape)
                derivatives[1, rows, :last] = np.matmul(weights[2][rows], block).reshape(shape)
        return values, derivatives

    def _cached(self, k: int, width: float, a: np.ndarray):
        """`_responses` with gradients of source k at a, kept for the pullback that follows a sample."""
        key = (k, a.tobytes())
        if key not in self._last:
            if len(self._last) >= len(self.sources):
                self._last.clear()
            self._last[key] = self._responses(self._coefficients[width], a, True)
        return self._last[key]

    def sample(self, positions: np.ndarray) -> np.ndarray:
        positions = np.asarray(positions, dtype=float)
        s_count = self.g0.shape[0]
        g = self.g0.copy()
        for k, ((amplitude, width), a) in enumerate(zip(self.sources, positions)):
            values, _ = self._cached(k, width, a)
            steps = self.to_steps @ values.reshape(-1, s_count * self.m)  # (nt+1, S m)
            g += amplitude * (self.observe @ steps).reshape(-1, s_count, self.m).transpose(1, 0, 2)
        return g

    def pullback(self, positions: np.ndarray, g_bar: np.ndarray) -> np.ndarray:
        positions = np.asarray(positions, dtype=float)
        s_count = self.g0.shape[0]
        steps_bar = self.observe.T @ np.asarray(g_bar).transpose(1, 0, 2).reshape(-1, s_count * self.m)
        pair_bar = (self.from_steps @ steps_bar).reshape(positions.shape[1], -1)  # (T, nt S m)
        out = np.zeros_like(positions)
        for k, ((amplitude, width), a) in enumerate(zip(self.sources, positions)):
            _, d = self._cached(k, width, a)
            out[k] = amplitude * np.einsum("jx,cjx->jc", pair_bar, d.reshape(2, a.shape[0], -1))
        return out
