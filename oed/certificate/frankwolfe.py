"""Frank-Wolfe on the relaxation: the vertices are grid paths' FIMs, the weights a distribution per sensor group.

M(lambda) = M0 + sum_g n_g sum_v lambda_gv S_gv, lambda_g in the simplex, where S_gv is the FIM of path v of
group g (n_g identical sensors: the sum of n_g points of one convex set is n_g times one of its points). Each
outer step adds the linear oracle's path (`oed.certificate.sweep`) to its group; the weights are then re-optimized
over all vertices found (fully corrective, by pairwise steps with an exact line search), so the iterates converge
in a few tens of oracle calls. The iterates only choose the M_bar at which the bound is taken: any positive
definite M_bar gives a valid bound, so nothing here needs to be exact.
"""

from __future__ import annotations

import numpy as np


class Relaxation:
    """The vertices and weights of every group; `fim()` is the current iterate M(lambda)."""

    def __init__(self, base: np.ndarray, multiplicities: list[int]):
        self.base = np.asarray(base, dtype=float)
        self.multiplicity = [int(n) for n in multiplicities]
        self.vertices: list[list[np.ndarray]] = [[] for _ in multiplicities]
        self.paths: list[list[np.ndarray]] = [[] for _ in multiplicities]
        self.weights: list[np.ndarray] = [np.zeros(0) for _ in multiplicities]

    def add(self, group: int, fim: np.ndarray, path: np.ndarray, weight: float = 0.0) -> None:
        """A vertex of `group` (its FIM per sensor, the node cells of its path), with `weight` taken from the others
        in proportion (weight 1 for a group's first vertex)."""
        w = self.weights[group]
        if w.size == 0:
            weight = 1.0
        self.vertices[group].append(np.asarray(fim, dtype=float))
        self.paths[group].append(path)
        self.weights[group] = np.append(w * (1.0 - weight), weight)

    def fim(self) -> np.ndarray:
        out = self.base.copy()
        for n, vertices, w in zip(self.multiplicity, self.vertices, self.weights):
            if w.size:
                out += n * np.tensordot(w, np.array(vertices), axes=1)
        return out

    def correct(self, criterion, sweeps: int = 60, tolerance: float = 1e-12) -> None:
        """Re-optimize the weights (pairwise Frank-Wolfe steps with an exact line search, group by group), for at
        most `sweeps` passes or until a pass gains less than `tolerance` (relative): a nonsmooth criterion (E)
        would otherwise creep on for many passes, where the iterate only needs to be near the optimum."""
        fim = self.fim()
        for _ in range(sweeps):
            moved = False
            before = float(criterion.value(fim))
            gradient = _gradient(criterion, fim)
            if gradient is None:
                return
            for g, (n, vertices, w) in enumerate(zip(self.multiplicity, self.vertices, self.weights)):
                if w.size < 2:
                    continue
                scores = np.einsum("ab,vab->v", gradient, np.array(vertices))
                towards = int(np.argmin(scores))
                active = np.flatnonzero(w > 0)
                away = int(active[np.argmax(scores[active])])
                if scores[away] - scores[towards] <= tolerance * max(1.0, abs(scores[towards])):
                    continue
                direction = n * (vertices[towards] - vertices[away])
                step = line_search(criterion, fim, direction, float(w[away]))
                if step <= 0:
                    continue
                w[towards] += step
                w[away] -= step
                if w[away] < 1e-15:  # dropped: the vertex leaves the active set
                    w[towards] += w[away]
                    w[away] = 0.0
                fim = fim + step * direction
                moved = True
                gradient = _gradient(criterion, fim)
                if gradient is None:
                    return
            if not moved or before - float(criterion.value(fim)) <= tolerance * max(1.0, abs(before)):
                return

    def occupation(self, shape: tuple[int, int], node_weights: np.ndarray) -> np.ndarray:
        """The relaxed occupation (n1, n2): the time each cell is occupied, summed over the sensors (the quadrature
        weight of each node at the cell of each vertex path, weighted by lambda and the group's count)."""
        out = np.zeros(shape)
        for n, paths, w in zip(self.multiplicity, self.paths, self.weights):
            for path, weight in zip(paths, w):
                if weight > 0:
                    np.add.at(out, (path[:, 0], path[:, 1]), n * weight * node_weights)
        return out


def _gradient(criterion, fim):
    try:
        value = criterion.value(fim)
        if not np.isfinite(value):
            return None
        g = np.asarray(criterion.gradient(fim), dtype=float)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError):
        return None
    return (g + g.T) / 2


def line_search(criterion, fim: np.ndarray, direction: np.ndarray, longest: float, steps: int = 40) -> float:
    """The minimizer in [0, longest] of Psi(fim + s direction) (convex in s), by bisection on its derivative."""
    def slope(s: float) -> float:
        g = _gradient(criterion, fim + s * direction)
        return np.inf if g is None else float(np.sum(g * direction))

    if slope(0.0) >= 0:
        return 0.0
    if slope(longest) <= 0:
        return longest
    lo, hi = 0.0, longest
    for _ in range(steps):
        mid = (lo + hi) / 2
        if slope(mid) > 0:
            hi = mid
        else:
            lo = mid
        if hi - lo <= 1e-10 * longest:
            break
    return (lo + hi) / 2
