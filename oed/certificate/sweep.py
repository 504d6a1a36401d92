"""The linear oracle: the cheapest path of one sensor through the time-expanded grid (dynamic programming).

min over grid paths (c_0, ..., c_{L-1}) of sum_b cost[b, c_b], where c_b is allowed (`allowed`, and c_0 the start
cell if given) and c_{b+1} - c_b lies in the footprint of transition b. The value function
V_b = cost_b + min over the footprint of V_{b-1} is a minimum filter (scipy.ndimage: separable for box footprints,
any footprint otherwise), so a sweep costs O(L n1 n2) for boxes; the path is read back from the stored V.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def _min_filter(values: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    if footprint.all():  # a box: two 1-d passes
        return ndimage.minimum_filter(values, size=footprint.shape, mode="constant", cval=np.inf)
    return ndimage.minimum_filter(values, footprint=footprint, mode="constant", cval=np.inf)


def sweep(costs: np.ndarray, footprints: list[np.ndarray], allowed: np.ndarray,
          start: tuple[int, int] | None = None) -> tuple[float, np.ndarray]:
    """(the minimum, the cells (L, 2) of a path attaining it) of sum_b costs[b] along grid paths.

    costs (L, n1, n2); footprints: L - 1 bool arrays of odd shapes, centred (offset 0 at the middle), symmetric;
    allowed (n1, n2): the cells a path may visit; start: the cell of layer 0 (a fixed start), else any allowed."""
    layers = costs.shape[0]
    barred = np.where(allowed, 0.0, np.inf)
    value = np.empty(costs.shape)
    value[0] = costs[0] + barred
    if start is not None:
        first = np.full(allowed.shape, np.inf)
        first[start] = value[0][start]
        value[0] = first
    for b in range(1, layers):
        value[b] = costs[b] + barred + _min_filter(value[b - 1], footprints[b - 1])
    cells = np.empty((layers, 2), dtype=int)
    cells[-1] = np.unravel_index(int(np.argmin(value[-1])), allowed.shape)
    best = float(value[-1][tuple(cells[-1])])
    for b in range(layers - 2, -1, -1):
        cells[b] = _best_in(value[b], cells[b + 1], footprints[b])
    return best, cells


def _best_in(values: np.ndarray, centre: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """The cell of least value among centre + the footprint's offsets (inside the grid)."""
    q1, q2 = footprint.shape[0] // 2, footprint.shape[1] // 2
    i0, j0 = int(centre[0]), int(centre[1])
    lo1, lo2 = max(i0 - q1, 0), max(j0 - q2, 0)
    window = values[lo1:i0 + q1 + 1, lo2:j0 + q2 + 1]
    s1, s2 = lo1 - (i0 - q1), lo2 - (j0 - q2)  # where the window starts in the footprint (cut at the grid's edge)
    masked = np.where(footprint[s1:s1 + window.shape[0], s2:s2 + window.shape[1]], window, np.inf)
    i, j = np.unravel_index(int(np.argmin(masked)), masked.shape)
    return np.array([lo1 + i, lo2 + j])


def window_argmin(values: np.ndarray, centre: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """The cell of least value in the box centre +- reach (inside the grid): where a node's bound is attained."""
    q = np.zeros((2 * int(reach[0]) + 1, 2 * int(reach[1]) + 1), bool)
    q[:] = True
    return _best_in(values, centre, q)


def node_minimum(values: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """min of `values` (n1, n2) over the box of cell offsets +- reach (a node's bound over the cells it may be in)."""
    if not np.any(reach):
        return values
    return ndimage.minimum_filter(values, size=(2 * int(reach[0]) + 1, 2 * int(reach[1]) + 1), mode="constant",
                                  cval=np.inf)
