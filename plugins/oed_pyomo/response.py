"""A balanced reduced model of what given sensors read: few states, exact where it matters.

With the sensors on given paths, the NLP needs only the sensitivities they read.
The modal system of `oed.core.reduced`, z = (y_hat, g_hat_1..g_hat_m) in R^{(m+1) r},

    z' = Acal z + Bcal f(t),   Acal = [[Lambda, 0], [C_i, Lambda]],   Bcal = [I; 0],   f = V^T F (the forcing),

is read by sensor j as g_i(x_j(t), t) = psi(x_j(t)) . g_hat_i(t). The directions
psi(x_j(t)) take along a given path span a subspace with orthonormal basis
Phi_j (d_j columns; one for a static sensor), so the outputs
Ccal z = (Phi_j^T g_hat_i)_{j, i} are time invariant and a reading is
g_i(x_j(t), t) = c_j(t) . (Phi_j^T g_hat_i) with c_j(t) = Phi_j^T psi(x_j(t)).

Balanced truncation of (Acal, Bcal W_f, W_o Ccal) keeps the q states with the
largest Hankel singular values (square-root method, Gramians by
Bartels-Stewart): W_f weights the inputs by the covariance of the sources the
design can place (s(a) for a over the actuators' region, and the known
forcing), W_o weights each sensor's outputs to unit size under that input, so a
sensor with a weak signal is kept as accurately as a strong one. The reduced
model

    w' = A_q w + B_q f(t),    reading g_i(x_j(t), t) = c_j(t) . (C_q w)_{j, i}

has q states (tens, not (m+1) r), and the NLP carries only the q functions
B_q s(a) of an actuator's position. Its error against the modal model is
bounded by twice the sum of the dropped Hankel singular values (in the
weighted norms) and is measured, with the modal truncation, against the full
PDE on every plan.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import eigh, solve_continuous_lyapunov, svd

from oed.core.reduced import ModalModel


def _square_root(matrix: np.ndarray) -> np.ndarray:
    """L with L L^T = matrix for a symmetric positive semidefinite matrix (negative roundoff clipped)."""
    w, u = eigh((matrix + matrix.T) / 2)
    return u * np.sqrt(np.clip(w, 0.0, None))


class BalancedResponse:
    """The balanced reduced model of given sensors' readings (module docstring)."""

    def __init__(self, modal: ModalModel, mode_values: list[np.ndarray], source_samples: np.ndarray,
                 tolerance: float = 1e-3, max_order: int = 60, path_tolerance: float = 1e-6):
        lam, couplings = modal.eigenvalues, modal.couplings
        m, r = couplings.shape[0], lam.size
        n = (m + 1) * r
        a = np.zeros((n, n))
        a[:r, :r] = np.diag(lam)
        for i in range(m):
            block = slice((i + 1) * r, (i + 2) * r)
            a[block, block] = np.diag(lam)
            a[block, :r] = couplings[i]
        # inputs weighted by the covariance of the sources a design can place
        samples = np.atleast_2d(source_samples)
        weight_in = _square_root(samples.T @ samples / samples.shape[0])
        b_in = np.zeros((n, r))
        b_in[:r] = weight_in
        controllability = solve_continuous_lyapunov(a, -b_in @ b_in.T)
        # outputs: each sensor's directions psi(x_j(t)), each block scaled to unit size under that input
        self.bases, self.coordinates = [], []
        blocks, weighted = [], []
        for psi in mode_values:
            _, sv, vt = np.linalg.svd(psi, full_matrices=False)
            d = max(int(np.sum(sv > path_tolerance * sv[0])), 1)
            basis = vt[:d].T  # (r, d)
            self.bases.append(basis)
            self.coordinates.append(psi @ basis)  # c_j(t_k), (K, d)
            importance = sv[:d] / sv[0]
            for i in range(m):
                c = np.zeros((d, n))
                c[:, (i + 1) * r:(i + 2) * r] = basis.T
                blocks.append(c)
                size = np.sqrt(max(np.trace(c @ controllability @ c.T), 1e-300))
                weighted.append(importance[:, None] * c / size)
        c_out, c_weighted = np.vstack(blocks), np.vstack(weighted)
        observability = solve_continuous_lyapunov(a.T, -c_weighted.T @ c_weighted)
        lp, lq = _square_root(controllability), _square_root(observability)
        u, hankel, vt = svd(lq.T @ lp)
        keep = hankel > 0
        ratio = hankel / hankel[0]
        q = int(min(max(np.sum(ratio > tolerance), 1), max_order, np.sum(keep)))
        scale = 1.0 / np.sqrt(hankel[:q])
        right = lp @ vt[:q].T * scale  # T: w -> z
        left = (u[:, :q] * scale).T @ lq.T  # T^-1
        self.a = left @ a @ right  # (q, q)
        self.b = left[:, :r]  # (q, r): acts on f = V^T F
        self.c = c_out @ right  # (sum_j d_j m, q)
        self.hankel = hankel
        self.order = q
        self.m = m
        offsets = np.cumsum([0] + [b.shape[1] * m for b in self.bases])
        # per sensor, time, parameter: the row vector of the reading in w
        self.readout = []
        for j, coords in enumerate(self.coordinates):
            d = coords.shape[1]
            rows = self.c[offsets[j]:offsets[j + 1]].reshape(m, d, q)
            self.readout.append(np.einsum("kd,idq->kiq", coords, rows))  # (K, m, q)

    @property
    def error_bound(self) -> float:
        """2 sum of the dropped Hankel singular values over the largest (weighted norms)."""
        return float(2 * self.hankel[self.order:].sum() / self.hankel[0])

    def simulate(self, times: np.ndarray, forcing: np.ndarray, refine: int = 8) -> np.ndarray:
        """w at `times` (K, q) for forcing samples f (K, r) taken piecewise linear, by Crank-Nicolson on a grid
        `refine` times finer than the given times."""
        fine = np.concatenate([np.linspace(t0, t1, refine + 1)[:-1] for t0, t1 in zip(times[:-1], times[1:])]
                              + [times[-1:]])
        f = np.column_stack([np.interp(fine, times, forcing[:, k]) for k in range(forcing.shape[1])]) @ self.b.T
        w = np.zeros((fine.size, self.order))
        eye = np.eye(self.order)
        for k in range(fine.size - 1):
            h = fine[k + 1] - fine[k]
            w[k + 1] = np.linalg.solve(eye - h / 2 * self.a, (eye + h / 2 * self.a) @ w[k] + h / 2 * (f[k] + f[k + 1]))
        return w[::refine]

    def readings(self, w: np.ndarray) -> np.ndarray:
        """g at the sensors (N, K, m) from reduced states w (K, q) at the readout's times."""
        return np.array([np.einsum("kiq,kq->ki", rows, w) for rows in self.readout])
