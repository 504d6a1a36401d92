"""The modal reduced model of the diffusion model (oed.core.reduced), on the model's own grid.

A(theta) = sum_i theta_i A_i is the model's 5-point operator on the n^2 interior
nodes (symmetric), so its eigenvectors are orthonormal and the projection is
exact linear algebra: the r eigenpairs closest to zero by shift-invert Lanczos
(scipy's eigsh, sigma = 0), C_i = V^T A_i V, and the source projection of a
Gaussian (eq. 54) at a,

    s_r(a) = amplitude * sum_ij V_r(x_i, x_j) exp(-width ((x_i - a_1)^2 + (x_j - a_2)^2)),

which is exactly V^T of the forcing the full model puts on its nodes (the
Gaussian factors, so each point costs O(r n^2) as two small matrix products).
The modes are evaluated between nodes by the same cubic splines as the model's
solutions. Both maps have exact derivatives in the position (`offers_position_gradients`):
d psi/dx is the spline's, and d s_r/da_1 = amplitude sum_ij V_r(x_i, x_j) 2 width (x_i - a_1) e1_i e2_j
(likewise in a_2). The only approximation against the full semi-discrete system is the
truncation to r modes; in time, the full model's Crank-Nicolson and a
planner's collocation are separate errors.
"""

from __future__ import annotations

import copy

import numpy as np
from scipy.sparse.linalg import eigsh

from oed.core.reduced import ModalModel
from oed.core.validate import integer
from oed.errors import InputError

#: the seed of the eigensolver's start vector (`DiffusionModal`): the reduced model is the same in every run
START_SEED = 0


class DiffusionModal(ModalModel):
    def __init__(self, model, theta, modes: int, *, solution_type, source_type):
        """`solution_type` and `source_type`: the model's DiffusionSolution and GaussianSource (the model hands
        them over, so this module needs no import of the model's)."""
        n = model.nx
        integer(modes, "modes", 1, n * n - 1)
        self.theta = np.asarray(theta, dtype=float)
        self.parameter_names = model.parameter_names
        self.model = model
        self._source_type = source_type
        ops = model.operators()
        a = sum(t * op for t, op in zip(self.theta, ops)).tocsc()
        # A fixed start vector (a pseudo-random one, with a component along every mode): without one, scipy draws
        # ARPACK's from the operating system's entropy, so the modes (their signs, their last bits) and with them
        # every plan built on this model changed from run to run, a nonconvex pyomo_modal NLP then ending in
        # another local optimum
        start = np.random.default_rng(START_SEED).uniform(-1.0, 1.0, n * n)
        lam, vectors = eigsh(a, k=modes, sigma=0, which="LM", v0=start)
        order = np.argsort(-lam)
        self.eigenvalues = lam[order]
        self.vectors = vectors[:, order]  # (n^2, r), orthonormal
        self.couplings = np.array([self.vectors.T @ (op @ self.vectors) for op in ops])
        self.nodes = model.nodes[1:-1]
        self.n = n
        # V as (x1 node i, (mode r, x2 node j)): the sum over x1 of a source is one matrix product
        self._by_x1 = np.ascontiguousarray(self.vectors.T.reshape(modes, n, n).transpose(1, 0, 2).reshape(n, -1))
        fields = np.zeros((2, modes + 1, n + 2, n + 2))
        fields[:, 1:, 1:-1, 1:-1] = self.vectors.T.reshape(modes, n, n)
        # the modes as the "sensitivities" of a two-node solution: the model's own spline evaluation
        self._modes = solution_type(np.array([0.0, 1.0]), fields, self.theta, tuple(f"mode{r}" for r in range(modes)),
                                        None)

    def in_single_precision(self):
        """A copy whose source projection's products run in float32 (twice as fast; ~1e-6 relative)."""
        single = copy.copy(self)
        single._by_x1 = self._by_x1.astype(np.float32)
        return single

    def mode_values(self, x):
        x = np.atleast_2d(np.asarray(x, dtype=float))
        return self._modes.evaluate(x, np.zeros(x.shape[0])).g

    def mode_values_and_gradients(self, x):
        x = np.atleast_2d(np.asarray(x, dtype=float))
        values = self._modes.evaluate(x, np.zeros(x.shape[0]), gradient=True)
        return values.g, values.dg

    def source_projection(self, actuator, x):
        return self._project(actuator, x, gradient=False)[0]

    def source_projection_and_gradient(self, actuator, x):
        return self._project(actuator, x, gradient=True)

    def _project(self, actuator, x, gradient: bool):
        """s(a) (P, r) of the Gaussian at the points x (P, 2), and ds/da (P, r, 2) if asked."""
        if not isinstance(actuator, self._source_type):
            raise InputError("actuators", f"the diffusion model's sources are Gaussians (eq. 54), got "
                             f"{type(actuator).__name__}")
        x = np.atleast_2d(np.asarray(x, dtype=float))
        p, n, r = x.shape[0], self.n, self.modes
        d1 = self.nodes[None, :] - x[:, :1]  # (P, n): x_i - a_1
        d2 = self.nodes[None, :] - x[:, 1:]
        dtype = self._by_x1.dtype  # float64, or float32 in a copy for screening (`in_single_precision`)
        e1, e2 = np.exp(-actuator.width * d1 ** 2), np.exp(-actuator.width * d2 ** 2)
        rows = np.vstack([e1, 2 * actuator.width * d1 * e1]) if gradient else e1
        half = (rows.astype(dtype, copy=False) @ self._by_x1).reshape(-1, r, n)  # sum over x1: (P or 2P, r, n)
        e2 = e2.astype(dtype, copy=False)
        values = actuator.amplitude * np.einsum("prj,pj->pr", half[:p], e2).astype(float, copy=False)
        if not gradient:
            return values, None
        da1 = np.einsum("prj,pj->pr", half[p:], e2)
        da2 = np.einsum("prj,pj->pr", half[:p], (2 * actuator.width * d2).astype(dtype, copy=False) * e2)
        return values, actuator.amplitude * np.stack([da1, da2], axis=-1).astype(float, copy=False)

    def forcing_projection(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=float))
        model = self.model
        if model.forcing == "none":
            return np.zeros((t.size, self.modes))
        x1, x2 = np.meshgrid(self.nodes, self.nodes, indexing="ij")
        x1, x2 = x1.ravel(), x2.ravel()
        values = np.array([model._source(tk, (), x1, x2) for tk in t])  # the fixed forcing only
        return values @ self.vectors
