"""Where a mesh's solution is singular, and meshes graded towards those points.

At a boundary vertex of interior angle omega the solution of div(kappa grad y) = f behaves like
r^lambda sin(lambda theta) with lambda = pi / omega where both sides carry the same condition (Dirichlet
or Neumann) and lambda = pi / (2 omega) where they differ (a door's jamb: lambda = 1/2). Where lambda is not
an integer (an integer power is a polynomial, smooth) and below p + 1 for P_p elements, it limits the
convergence on a uniform mesh: the FIM entries, quadratic in the sensitivities at the sensors, converge at
order about 2 lambda in h (4/3 at a re-entrant right angle; 1.36 was measured on a square with a square hole).

The graded mesh keeps the base mesh's size H away from these points and asks, within R of a corner,

    diam(T) <= H (r / R)^(1 - mu),   mu = min(1, 0.9 lambda / p),    r = |centroid(T) - corner|,

the grading of Babuska and Apel that restores the smooth rate h^p in energy (mu < lambda / p) and so the
FIM's; it is reached by refining the marked triangles with scikit-fem's red-green-blue refinement
(`MeshTri.refined(marked)`, the longest edge split first, so angles stay bounded) until none is marked. The
triangle at the corner ends at size about (H (3 R)^(mu - 1))^(1 / mu).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from oed_fem.mesh import Mesh, _longest_edge

#: the grading radius, as a fraction of the domain's diameter (its bounding box's diagonal)
RADIUS = 0.1
#: the refinement passes allowed (each halves the marked triangles: 2^-40 is far below any useful size)
MAX_PASSES = 40


@dataclass(frozen=True)
class Corner:
    """A boundary point where the solution is singular: r^exponent at interior angle `angle`."""

    point: np.ndarray
    angle: float
    exponent: float


def _vertex_angles(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The sum of the triangles' angles at each vertex (2 pi inside, the interior angle on the boundary)."""
    out = np.zeros(p.shape[1])
    for i in range(3):
        a, b, c = p[:, t[i]], p[:, t[(i + 1) % 3]], p[:, t[(i + 2) % 3]]
        u, v = b - a, c - a
        angle = np.arctan2(np.abs(u[0] * v[1] - u[1] * v[0]), np.sum(u * v, axis=0))
        np.add.at(out, t[i], angle)
    return out


def singular_corners(mesh: Mesh, neumann: tuple, order: int) -> list[Corner]:
    """The boundary vertices where lambda (module docstring) is not an integer and is below order + 1."""
    m = mesh.mesh
    angles = _vertex_angles(m.p, m.t)
    kind = np.zeros(m.facets.shape[1], dtype=int)  # 1 Dirichlet, 2 Neumann, per boundary facet
    for name, facets in mesh.boundaries.items():
        kind[facets] = 2 if name in neumann else 1
    boundary = m.boundary_facets()
    seen: dict[int, set] = {}
    for f in boundary:
        for v in m.facets[:, f]:
            seen.setdefault(int(v), set()).add(int(kind[f]))
    out = []
    for v, kinds in seen.items():
        omega = angles[v]
        exponent = np.pi / (2 * omega) if len(kinds) > 1 else np.pi / omega
        if abs(exponent - round(exponent)) > 1e-6 and exponent < order + 1 - 1e-9:
            out.append(Corner(m.p[:, v].copy(), float(omega), float(exponent)))
    return out


def graded(mesh: Mesh, corners: list[Corner], order: int) -> Mesh:
    """The mesh refined towards `corners` as the module docstring says, its boundary pieces carried over."""
    if not corners:
        return mesh
    m, size = mesh.mesh, mesh.h
    lower, upper = m.p.min(axis=1), m.p.max(axis=1)
    radius = RADIUS * float(np.hypot(*(upper - lower)))
    points = np.array([c.point for c in corners]).T  # (2, C)
    mu = np.minimum(1.0, 0.9 * np.array([c.exponent for c in corners]) / order)
    for _ in range(MAX_PASSES):
        corners_of = m.p[:, m.t]  # (2, 3, T)
        centroid = corners_of.mean(axis=1)
        diam = np.max([np.linalg.norm(corners_of[:, i] - corners_of[:, (i + 1) % 3], axis=0) for i in range(3)],
                      axis=0)
        r = np.linalg.norm(centroid[:, :, None] - points[:, None, :], axis=0)  # (T, C)
        target = size * np.min(np.minimum(1.0, r / radius) ** (1 - mu), axis=1)
        marked = np.flatnonzero(diam > target * (1 + 1e-9))
        if marked.size == 0:
            break
        m = m.refined(marked)
    return Mesh(m, _carried_boundaries(mesh, m), _longest_edge(m), mesh.polygon)


def _carried_boundaries(old: Mesh, new) -> dict:
    """The new mesh's boundary facets named as the old facets they lie on (refinement splits, never moves, them)."""
    p = old.mesh.p
    names, segments = [], []
    for name, facets in old.boundaries.items():
        for f in facets:
            names.append(name)
            segments.append(p[:, old.mesh.facets[:, f]].T)  # (2 ends, 2)
    segments = np.array(segments)  # (F, 2, 2)
    tree = cKDTree(segments.mean(axis=1))
    reach = 0.5 * float(np.max(np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1))) + 1e-12
    facets = new.boundary_facets()
    mid = new.p[:, new.facets[:, facets]].mean(axis=1).T  # (B, 2)
    out: dict = {name: [] for name in old.boundaries}
    for k, candidates in enumerate(tree.query_ball_point(mid, reach)):
        a, b = segments[candidates, 0], segments[candidates, 1]
        d = b - a
        s = np.clip(np.sum((mid[k] - a) * d, axis=1) / np.sum(d * d, axis=1), 0.0, 1.0)
        distance = np.linalg.norm(a + s[:, None] * d - mid[k], axis=1)
        out[names[candidates[int(np.argmin(distance))]]].append(facets[k])
    return {name: np.array(v, dtype=int) for name, v in out.items()}
