"""What a FEM solve shares across parameter vectors: the mesh's basis, the operators, the forcing's quadrature.

`Assembly` holds the operators K_i = (phi_i grad u, grad v), C_1, C_2 (advection, conservative form) and
M = (u, v) on the model's mesh (P1 or P2 Lagrange, scikit-fem), the Dirichlet and free degrees of freedom,
and the quadrature (degree 6) that turns the forcing into the load F = B^T W f(x_q). `locate` finds the
triangle of a point (a bucket grid: `_TriangleBuckets`) and the local basis values and gradients there.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from skfem import Basis, ElementTriP1, ElementTriP2

from oed.errors import InputError

QUADRATURE_ORDER = 6


class Assembly:
    """What does not depend on the parameters: the mesh, its basis, the operators, the quadrature of f."""

    def __init__(self, model):
        mesh = model.mesh.mesh
        element = ElementTriP2() if model.element == "P2" else ElementTriP1()
        basis = Basis(mesh, element, intorder=QUADRATURE_ORDER)
        self.mesh = mesh
        self.polygon = model.mesh.polygon
        self.element = model.element
        self.n_dofs = basis.N
        self.element_dofs = basis.element_dofs  # (k, T)
        xq = basis.mapping.F(basis.X)  # (2, T, nq)
        weights = basis.dx  # (T, nq)
        values = np.array([np.asarray(b[0]) for b in basis.basis])  # (k, T, nq): u_i at the quadrature points
        gradients = np.array([b[0].grad for b in basis.basis])  # (k, 2, T, nq)
        phi = {"1": np.ones_like(weights), "x1": xq[0], "x2": xq[1]}
        operators = [self._matrix(np.einsum("idtq,jdtq,tq->ijt", gradients, gradients, weights * phi[term]))
                     for term in model.kappa_terms]
        # advection in conservative form, (b . grad y, v) = -(y, b . grad v) for constant b up to the boundary
        # term, which vanishes on Dirichlet pieces: on Neumann pieces the total flux (kappa grad y - b y) . n is 0
        for d in range(2):
            operators.append(self._matrix(-np.einsum("jtq,itq,tq->ijt", values, gradients[:, d], weights)))
        self.mass = self._matrix(np.einsum("itq,jtq,tq->ijt", values, values, weights))
        operators.append(self.mass)
        self.operators = [op.tocsr() for op in operators]
        nk = len(model.kappa_terms)
        self.parameter_operator = {f"theta{i + 1}": i for i in range(nk)} | {"b1": nk, "b2": nk + 1, "r": nk + 2}
        dirichlet = [f for name, f in model.mesh.boundaries.items() if name not in model.neumann]
        facets = np.unique(np.concatenate(dirichlet)) if dirichlet else np.array([], dtype=int)
        fixed = basis.get_dofs(facets).all() if facets.size else np.array([], dtype=int)
        self.free = np.setdiff1d(np.arange(basis.N), fixed)
        # the operators on the free degrees of freedom, restricted once rather than at every solve
        self.free_operators = [op[self.free][:, self.free].tocsr() for op in self.operators]
        self.free_mass = self.mass[self.free][:, self.free].tocsr()
        # quadrature: points x_q, weights w_q and B[q, dof] = phi_dof(x_q), so F = B^T W f(x_q)
        cells, nq = weights.shape
        self.xq = xq.reshape(2, -1)
        rows = np.arange(cells * nq).reshape(cells, nq)
        r, c, v = [], [], []
        for local in range(len(basis.basis)):
            r.append(rows.ravel())
            c.append(np.repeat(basis.element_dofs[local], nq))
            v.append(values[local].ravel())
        b = sp.csr_matrix((np.concatenate(v), (np.concatenate(r), np.concatenate(c))), shape=(cells * nq, basis.N))
        weighted = sp.diags(weights.ravel()) @ b
        self.load_free = weighted[:, self.free].T.tocsr()  # (N_f, Q)
        # per triangle: vertex 0 and the inverse Jacobian of x = p0 + J (l1, l2), for barycentric coordinates
        p = mesh.p[:, mesh.t]  # (2, 3, T)
        jac = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], axis=1)  # (2, 2, T): columns p1 - p0, p2 - p0
        self.origin = p[:, 0].T  # (T, 2)
        self.inverse = np.linalg.inv(np.moveaxis(jac, 2, 0))  # (T, 2, 2)
        self._buckets = _TriangleBuckets(mesh.p, mesh.t)

    def _matrix(self, local: np.ndarray) -> sp.csr_matrix:
        """The global matrix of local ones, local[i, j, t] = a(u_j, v_i) on triangle t (row: the test function's
        degree of freedom), as scikit-fem's BilinearForm assembles it (the same quadrature; the loops of its
        Python kernels over basis pairs vectorized: 6 operators of a 288-triangle mesh in 2 ms instead of 30)."""
        if getattr(self, "_pattern", None) is None:  # the sparsity pattern, shared by every operator
            dofs, n = self.element_dofs.astype(np.int64), self.n_dofs  # keys up to N^2: beyond int32 at N > 46340
            keys = (np.broadcast_to(dofs[:, None, :], local.shape) * n
                    + np.broadcast_to(dofs[None, :, :], local.shape)).ravel()
            unique, where = np.unique(keys, return_inverse=True)
            indptr = np.searchsorted(unique // n, np.arange(n + 1))
            self._pattern = (indptr, unique % n, where)
        indptr, indices, where = self._pattern
        data = np.bincount(where, weights=local.ravel(), minlength=indices.size)
        return sp.csr_matrix((data, indices, indptr), shape=(self.n_dofs, self.n_dofs))

    def locate(self, x: np.ndarray):
        """(element, local basis values (P, k), their gradients (P, k, 2)) at points x (P, 2)."""
        cells = self._buckets.find(x, self.origin, self.inverse)
        if np.any(cells < 0):
            bad = x[np.argmax(cells < 0)]
            raise InputError("x", f"point {bad.tolist()} lies outside the mesh")
        lam12 = np.einsum("pij,pj->pi", self.inverse[cells], x - self.origin[cells])  # (P, 2)
        l1, l2 = lam12[:, 0], lam12[:, 1]
        l0 = 1 - l1 - l2
        grads = np.stack([-self.inverse[cells].sum(axis=1), self.inverse[cells][:, 0], self.inverse[cells][:, 1]],
                         axis=1)  # (P, 3, 2): grad l0, l1, l2
        lam = np.stack([l0, l1, l2], axis=1)
        if self.element == "P1":
            return cells, lam, grads
        # P2, scikit-fem's local order: vertices 0, 1, 2, then edges (0,1), (1,2), (0,2)
        values = np.empty((x.shape[0], 6))
        dvalues = np.empty((x.shape[0], 6, 2))
        for i in range(3):
            values[:, i] = lam[:, i] * (2 * lam[:, i] - 1)
            dvalues[:, i] = (4 * lam[:, i] - 1)[:, None] * grads[:, i]
        for e, (i, j) in enumerate(((0, 1), (1, 2), (0, 2))):
            values[:, 3 + e] = 4 * lam[:, i] * lam[:, j]
            dvalues[:, 3 + e] = 4 * (lam[:, i, None] * grads[:, j] + lam[:, j, None] * grads[:, i])
        return cells, values, dvalues


class _TriangleBuckets:
    """Point location: a uniform grid of buckets over the bounding box, each listing the triangles whose
    bounding box meets it; a point is in the candidate whose barycentric coordinates are all >= -1e-10."""

    def __init__(self, p: np.ndarray, t: np.ndarray):
        corners = p[:, t]  # (2, 3, T)
        self.lower, upper = p.min(axis=1), p.max(axis=1)
        cells = t.shape[1]
        self.shape = np.maximum(1, np.round(np.sqrt(cells / 2) * (upper - self.lower)
                                            / max(upper - self.lower))).astype(int)
        self.size = (upper - self.lower) / self.shape
        lo = np.clip(((corners.min(axis=1).T - self.lower) / self.size - 1e-9).astype(int), 0, self.shape - 1)
        hi = np.clip(((corners.max(axis=1).T - self.lower) / self.size + 1e-9).astype(int), 0, self.shape - 1)
        # every (triangle, bucket) pair of the triangles' bounding boxes, then per bucket its triangles in order
        counts = hi - lo + 1  # (T, 2)
        per = counts[:, 0] * counts[:, 1]
        cell = np.repeat(np.arange(cells), per)
        k = np.arange(per.sum()) - np.repeat(np.cumsum(per) - per, per)  # the pair's index within its triangle
        i = lo[cell, 0] + k // counts[cell, 1]
        j = lo[cell, 1] + k % counts[cell, 1]
        bucket = i * self.shape[1] + j
        order = np.lexsort((cell, bucket))
        bucket, cell = bucket[order], cell[order]
        buckets = int(np.prod(self.shape))
        sizes = np.bincount(bucket, minlength=buckets)
        slot = np.arange(bucket.size) - np.repeat(np.cumsum(sizes) - sizes, sizes)
        self.candidates = np.full((buckets, max(int(sizes.max()), 1)), -1)
        self.candidates[bucket, slot] = cell

    def find(self, x: np.ndarray, origin: np.ndarray, inverse: np.ndarray) -> np.ndarray:
        """The triangle of each point (P,), -1 outside the mesh."""
        ij = np.floor((x - self.lower) / self.size).astype(int)
        outside_box = np.any((ij < 0) | (ij >= self.shape), axis=1) & np.any(
            (x < self.lower - 1e-12) | (x > self.lower + self.size * self.shape + 1e-12), axis=1)
        ij = np.clip(ij, 0, self.shape - 1)
        candidates = self.candidates[ij[:, 0] * self.shape[1] + ij[:, 1]]  # (P, C)
        safe = np.maximum(candidates, 0)
        lam = np.einsum("pcij,pcj->pci", inverse[safe], x[:, None, :] - origin[safe])
        inside = (candidates >= 0) & (lam[..., 0] >= -1e-10) & (lam[..., 1] >= -1e-10) & (lam.sum(axis=2) <= 1 + 1e-10)
        found = np.where(inside.any(axis=1), candidates[np.arange(x.shape[0]), np.argmax(inside, axis=1)], -1)
        found[outside_box] = -1
        return found
