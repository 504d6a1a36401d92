"""What a certificate needs of the field: g at cell centres and a rigorous lower bound of the linearization's
integrand g^T A g over boxes around them.

A model's solution states (`oed.core.model.Solution.field_bounds`, declared by `offers_field_bounds`) g and its
gradient J = dg/dx at the points of a tensor grid, and bounds D11, D12, D22 >= sup |d2 g / dx_i dx_j| (Euclidean
norms over the m parameters) on each piece of a partition of the domain. From these, for a symmetric A and the
box X = x0 + [-a1, a1] x [-a2, a2] (clipped to the domain), every x in X has, with delta = x - x0,

    g(x) = g0 + J0 delta + r,   |r| <= rho = (D11 a1^2 + 2 D12 a1 a2 + D22 a2^2) / 2       (Taylor, sup over X)

    g^T A g >= c0 + grad c0 . delta + delta^T J0^T A J0 delta - 2 |A (g0 + J0 delta)| rho - lambda_-(A) rho^2

where c0 = g0^T A g0, grad c0 = 2 J0^T A g0 and lambda_-(A) = max(0, -lambda_min(A)). Minimizing each term over
the box gives the cell's lower bound c0 - e with the error term

    e = |d1 c0| a1 + |d2 c0| a2                                   (the first-order change: what snapping costs)
        - (min(H11, 0) a1^2 + min(H22, 0) a2^2 - 2 |H12| a1 a2)  (H = J0^T A J0, exact second-order part)
        + 2 (|A g0| + |A J0 e1| a1 + |A J0 e2| a2) rho + lambda_-(A) rho^2   (the remainder, from the bounds).

Nothing here is estimated: e follows from the stated bounds and the values at x0, so the cost is a lower bound
wherever those are right (the tests sample points and compare). Roundoff is below 1e-13 relative.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oed.certificate.grid import CellGrid


@dataclass(frozen=True)
class FieldBounds:
    """A solution's g on a tensor grid of points at Q times, and bounds on its second derivatives.

    g, dg1, dg2: (m, Q, n1, n2), g and dg/dx1, dg/dx2 at points1[i] x points2[j] (as `Solution.evaluate`
    gives them, to roundoff). edges1 (p1 + 1,), edges2 (p2 + 1,): a partition of the domain's bounding box
    into p1 x p2 pieces; curvature (Q, p1, p2, 3): bounds on sup |d2g/dx1^2|, sup |d2g/dx1 dx2| and
    sup |d2g/dx2^2| over each closed piece (Euclidean norms over the parameters). `how`: how they were
    derived, shown with the certificate."""

    g: np.ndarray
    dg1: np.ndarray
    dg2: np.ndarray
    edges1: np.ndarray
    edges2: np.ndarray
    curvature: np.ndarray
    how: str


class CellField:
    """The field data of one cell grid at the quadrature nodes: g0, J0 at the cell centres and, for each node's
    box half-widths a_k (per axis), the remainder bound rho (K, n1, n2) of the Taylor expansion about the centre.

    Costs are computed for a matrix G by `costs`, in chunks of nodes (the temporaries stay small)."""

    CHUNK = 16  # nodes per chunk of the cost computation

    def __init__(self, solution, grid: CellGrid, times: np.ndarray, half_widths: np.ndarray):
        c1, c2 = grid.centres()
        bounds = solution.field_bounds(times, c1, c2)
        self.grid, self.times = grid, np.asarray(times, dtype=float)
        self.g0, self.j1, self.j2 = bounds.g, bounds.dg1, bounds.dg2  # (m, K, n1, n2)
        self.how = bounds.how
        self.half_widths = np.asarray(half_widths, dtype=float)  # (K, 2)
        self.rho = remainder_bound(bounds, grid, self.half_widths)

    @property
    def m(self) -> int:
        return self.g0.shape[0]

    def costs(self, gradient: np.ndarray, certified: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """(c, e) on every node and cell: c = g0^T G g0 at the centres (K, n1, n2) and, if `certified`, the error
        term e >= 0 with g^T G g >= c - e everywhere in each node's box (for A = G; scale both for w / sigma^2)."""
        gm = (np.asarray(gradient, dtype=float) + np.asarray(gradient, dtype=float).T) / 2
        shortfall = max(0.0, -float(np.linalg.eigvalsh(gm)[0]))  # lambda_-(G)
        k_all = self.g0.shape[1]
        c = np.empty(self.g0.shape[1:])
        e = np.empty(self.g0.shape[1:]) if certified else None
        m = self.m
        for start in range(0, k_all, self.CHUNK):
            part = slice(start, min(start + self.CHUNK, k_all))
            g0 = self.g0[:, part]
            u0 = (gm @ g0.reshape(m, -1)).reshape(g0.shape)  # G g0, (m, k, n1, n2)
            c[part] = _dot(u0, g0)
            if not certified:
                continue
            j1, j2 = self.j1[:, part], self.j2[:, part]
            u1 = (gm @ j1.reshape(m, -1)).reshape(j1.shape)
            u2 = (gm @ j2.reshape(m, -1)).reshape(j2.shape)
            a1 = self.half_widths[part, 0][:, None, None]
            a2 = self.half_widths[part, 1][:, None, None]
            out = np.abs(_dot(u0, j1))
            out *= 2 * a1
            out += 2 * a2 * np.abs(_dot(u0, j2))
            out -= np.minimum(_dot(u1, j1), 0) * (a1 * a1)
            out -= np.minimum(_dot(u2, j2), 0) * (a2 * a2)
            out += 2 * a1 * a2 * np.abs(_dot(u1, j2))  # H12 = u1 . j2 = u2 . j1: G is symmetric
            norm = np.sqrt(_dot(u0, u0))
            norm += np.sqrt(_dot(u1, u1)) * a1
            norm += np.sqrt(_dot(u2, u2)) * a2
            rho = self.rho[part]
            out += 2 * norm * rho
            out += shortfall * rho * rho
            e[part] = out
        return c, e

    def values_at(self, nodes: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """g0 (len(nodes), m) at node k's cell (i, j), for the FIM of a grid path."""
        return self.g0[:, nodes, cells[:, 0], cells[:, 1]].T


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """sum_a x[a] y[a] over the leading (parameter) axis, accumulated in place."""
    out = x[0] * y[0]
    for a in range(1, x.shape[0]):
        out += x[a] * y[a]
    return out


def remainder_bound(bounds: FieldBounds, grid: CellGrid, half_widths: np.ndarray) -> np.ndarray:
    """rho (K, n1, n2): the largest of (D11 a1^2 + 2 D12 a1 a2 + D22 a2^2) / 2 over the pieces that the box
    centre +- a_k (clipped to the partition) meets, a bound on |g - g0 - J0 delta| in the box (every point of it
    lies in one of those pieces, where |d2g[delta, delta]| <= D11 delta1^2 + 2 D12 |delta1 delta2| + D22 delta2^2)."""
    curvature = np.asarray(bounds.curvature, dtype=float)
    k_all = curvature.shape[0]
    out = np.empty((k_all,) + grid.shape)
    c1, c2 = grid.centres()
    distinct, inverse = np.unique(np.round(half_widths, 15), axis=0, return_inverse=True)
    for index, (a1, a2) in enumerate(distinct):
        nodes = np.flatnonzero(inverse.ravel() == index)
        lo1, hi1 = _pieces(bounds.edges1, c1 - a1, c1 + a1)
        lo2, hi2 = _pieces(bounds.edges2, c2 - a2, c2 + a2)
        # the piece's own combination first: max over pieces of the sum is a bound, and no larger than the sum of
        # the maxima
        piece = 0.5 * (curvature[nodes, ..., 0] * a1 * a1 + 2 * curvature[nodes, ..., 1] * a1 * a2
                       + curvature[nodes, ..., 2] * a2 * a2)
        out[nodes] = _range_max(_range_max(piece, lo1, hi1, axis=1), lo2, hi2, axis=2)
    return out


def _pieces(edges: np.ndarray, low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The first and last piece that each closed interval [low, high] meets (clipped to the partition); a point on
    an edge between pieces counts in both (the bounds hold on closed pieces)."""
    count = edges.size - 1
    lo = np.clip(np.searchsorted(edges, low, side="left") - 1, 0, count - 1)
    hi = np.clip(np.searchsorted(edges, high, side="right") - 1, 0, count - 1)
    return lo, hi


def _range_max(values: np.ndarray, lo: np.ndarray, hi: np.ndarray, axis: int) -> np.ndarray:
    """max of values[..., lo[i]..hi[i], ...] along `axis`, for each i (ranges of a few pieces)."""
    width = int((hi - lo).max()) + 1
    out = np.take(values, lo, axis=axis)
    for offset in range(1, width):
        np.maximum(out, np.take(values, np.minimum(lo + offset, hi), axis=axis), out=out)
    return out
