"""The FEM model on a polygon that only a mesh generator meshes: a manufactured solution and its observed order.

The domain: a regular hexagon (centre (0.5, 0.5), radius 0.5, turned by 0.1 rad) with a triangular hole; no edge
is parallel to an axis, so Triangle meshes it (plugins/oed_fem/mesh.py, mesher "auto"). The solution
y = t P(x), P the product of the nine edge lines' a_i . x - b_i (zero on the whole boundary: homogeneous
Dirichlet), kappa linear (theta = 0.1, 0.6, 0.8), wind (0.3, -0.2), reaction 0.5, and the forcing that makes it
exact. Crank-Nicolson is exact for y linear in t, so the L2 error at t = 1 is the space error; the mesh size is
h_eff = sqrt(area / triangles), and the order is measured against it (the meshes are not nested).

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/fem_polygon_mms.py
"""

from __future__ import annotations

import sys

import numpy as np

from oed_fem.model import FEMModel

THETA = (0.1, 0.6, 0.8)
WIND = (0.3, -0.2)
REACTION = 0.5
ANGLES = np.linspace(0.0, 2 * np.pi, 7)[:-1] + 0.1
HEXAGON = (0.5 + 0.5 * np.column_stack([np.cos(ANGLES), np.sin(ANGLES)])).tolist()
HOLE = [[0.35, 0.4], [0.65, 0.38], [0.5, 0.65]]


def edge_lines(*rings):
    """(normals (n, 2), offsets (n,)) of every edge line of the rings: l_i(x) = a_i . x - b_i vanishes on edge i."""
    normals, offsets = [], []
    for ring in rings:
        ring = np.asarray(ring, dtype=float)
        for p, q in zip(ring, np.roll(ring, -1, axis=0)):
            a = np.array([q[1] - p[1], p[0] - q[0]])
            normals.append(a / np.linalg.norm(a))
            offsets.append(normals[-1] @ p)
    return np.array(normals), np.array(offsets)


def manufactured():
    """(exact(x1, x2, t), forcing(x1, x2, t)): y = t P(x) and the f that makes it solve
    y_t + b . grad y = div(kappa grad y) - r y + f (P's gradient and Laplacian by the product rule)."""
    a, b = edge_lines(HEXAGON, HOLE)
    n = len(b)

    def parts(x1, x2):
        x = np.stack([np.ravel(x1), np.ravel(x2)], axis=1)
        lines = x @ a.T - b  # (P, n)
        value = np.prod(lines, axis=1)
        without = np.array([np.prod(np.delete(lines, i, axis=1), axis=1) for i in range(n)]).T  # (P, n)
        grad = without @ a  # sum_i a_i prod_{j != i} l_j
        laplacian = np.zeros(x.shape[0])
        for i in range(n):
            for j in range(n):
                if i != j:
                    laplacian += (a[i] @ a[j]) * np.prod(np.delete(lines, [i, j], axis=1), axis=1)
        shape = np.shape(x1)
        return value.reshape(shape), grad.reshape(shape + (2,)), laplacian.reshape(shape)

    def exact(x1, x2, t):
        return t * parts(x1, x2)[0]

    def forcing(x1, x2, t):
        value, grad, laplacian = parts(x1, x2)
        kappa = THETA[0] + THETA[1] * x1 + THETA[2] * x2
        div = kappa * laplacian + THETA[1] * grad[..., 0] + THETA[2] * grad[..., 1]
        return value + t * (WIND[0] * grad[..., 0] + WIND[1] * grad[..., 1] - div + REACTION * value)

    return exact, forcing


def triangle_areas(mesh) -> np.ndarray:
    p = mesh.p[:, mesh.t]
    return 0.5 * np.abs((p[0, 1] - p[0, 0]) * (p[1, 2] - p[1, 0]) - (p[0, 2] - p[0, 0]) * (p[1, 1] - p[1, 0]))


def l2_error(element: str, h: float) -> tuple[float, float, FEMModel]:
    """(L2 error at t = 1, relative to |y(1)|_L2; h_eff; the model) on the mesh of size h."""
    from skfem import Basis, ElementTriP1

    exact, forcing = manufactured()
    model = FEMModel(domain="polygon", polygon=HEXAGON, holes=[HOLE], h=h, element=element, nt=4,
                     nominal=list(THETA), forcing=forcing, wind=list(WIND), reaction=REACTION)
    solution = model.solve()
    x = model.assembled().xq.T
    weights = Basis(model.mesh.mesh, ElementTriP1(), intorder=6).dx.ravel()
    truth = exact(x[:, 0], x[:, 1], 1.0)
    error = np.sqrt(weights @ (solution.evaluate(x, np.ones(len(x))).y - truth) ** 2) / np.sqrt(weights @ truth**2)
    area = triangle_areas(model.mesh.mesh)
    return float(error), float(np.sqrt(area.sum() / area.size)), model


def main() -> int:
    print("element      h  triangles   dofs    h_eff  rel. L2 error   order")
    for element, sizes in (("P1", (0.2, 0.1, 0.05, 0.025)), ("P2", (0.2, 0.1, 0.05))):
        previous = None
        for h in sizes:
            error, h_eff, model = l2_error(element, h)
            order = "" if previous is None else f"{np.log(previous[0] / error) / np.log(previous[1] / h_eff):.2f}"
            print(f"{element:>7} {h:6.3f} {model.mesh.mesh.t.shape[1]:10d} {model.n_dofs:6d} {h_eff:8.4f}  "
                  f"{error:13.3e}   {order}", flush=True)
            previous = (error, h_eff)
    return 0


if __name__ == "__main__":
    sys.exit(main())
