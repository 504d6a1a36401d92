"""The time-expanded grid of a certificate: cells in space, layers in time, and what a sensor may do on them.

Cells are the half-open rectangles [lower + i h1, lower + (i+1) h1) x [...] of a uniform grid over the designed
sensors' regions (the last row and column closed), so that every point lies in exactly one cell. A sensor's
state at a layer (a subset of the FIM's quadrature nodes) is the cell it is in. It may go from cell c to cell c'
between layers tau and tau' if some point of c and some point of c' are close enough: |x' - x|_inf <= V (tau' -
tau) per axis (velocity-controlled vehicles, |u_k| <= V: exact) or |x' - x| <= S (tau' - tau) (any other vehicle
through its speed bound S: a relaxation of its dynamics). That is the speed bound inflated by the cells'
snapping distance, so every admissible continuous path, read at the layers, is a path of the grid.

Refining a grid halves its spacing: each cell splits into four, and a grid path of the finer grid maps onto one
of the coarser (the same witnesses x, x' serve), which is what makes refined bounds never smaller
(`oed.certificate.bound`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oed.core.validate import integer
from oed.core.geometry import Box

#: a relative allowance on reach radii against roundoff: a reach is never computed shorter than it is
REACH_SLACK = 1e-12


@dataclass(frozen=True)
class CellGrid:
    """n1 x n2 cells of spacing (h1, h2) over [lower, upper]."""

    lower: tuple[float, float]
    upper: tuple[float, float]
    shape: tuple[int, int]

    @property
    def spacing(self) -> np.ndarray:
        return (np.array(self.upper) - np.array(self.lower)) / np.array(self.shape)

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        h = self.spacing
        return tuple(self.lower[i] + (np.arange(self.shape[i]) + 0.5) * h[i] for i in range(2))

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        return tuple(np.linspace(self.lower[i], self.upper[i], self.shape[i] + 1) for i in range(2))

    def cell_of(self, point) -> tuple[int, int]:
        """The half-open cell holding `point` (the upper edges belong to the last cells)."""
        h = self.spacing
        index = np.floor((np.asarray(point, dtype=float) - np.array(self.lower)) / h).astype(int)
        return tuple(int(v) for v in np.clip(index, 0, np.array(self.shape) - 1))

    def cells_of(self, points: np.ndarray) -> np.ndarray:
        """(P, 2) cell indices of points (P, 2)."""
        h = self.spacing
        index = np.floor((np.asarray(points, dtype=float) - np.array(self.lower)) / h).astype(int)
        return np.clip(index, 0, np.array(self.shape) - 1)

    def halved(self) -> "CellGrid":
        return CellGrid(self.lower, self.upper, (2 * self.shape[0], 2 * self.shape[1]))

    def describe(self) -> str:
        h = self.spacing
        return f"{self.shape[0]} x {self.shape[1]} cells of {h[0]:.4g} x {h[1]:.4g}"


@dataclass(frozen=True)
class Layers:
    """Which quadrature nodes are layers (`nodes`, indices, the first and last included), the layer each node is
    assigned to (the nearest in time; its position then lies within `lag` of the layer's, per axis)."""

    nodes: np.ndarray
    assignment: np.ndarray  # (K,) layer index of each node
    lag: np.ndarray  # (K,) |t_k - t_layer|

    @classmethod
    def every(cls, times: np.ndarray, block: int) -> "Layers":
        k = times.size
        nodes = np.unique(np.r_[np.arange(0, k, block), k - 1])
        # the nearest layer in time; a tie goes to the earlier one
        later = np.clip(np.searchsorted(nodes, np.arange(k), side="left"), 0, nodes.size - 1)
        earlier = np.clip(later - 1, 0, nodes.size - 1)
        to_later = np.abs(times[nodes[later]] - times) < np.abs(times - times[nodes[earlier]])
        assignment = np.where(to_later, later, earlier)
        assignment[nodes] = np.arange(nodes.size)
        return cls(nodes, assignment, np.abs(times - times[nodes[assignment]]))

    @property
    def count(self) -> int:
        return self.nodes.size


@dataclass(frozen=True)
class Reach:
    """How far a sensor can move in a time span: per axis (`per_axis`, a velocity-controlled vehicle) or in the
    Euclidean norm (`speed`, any vehicle's speed bound)."""

    speed: float
    per_axis: bool
    exact: bool  # the reach is the vehicle's own (True) or a relaxation of its dynamics (False)

    def radius(self, duration: float) -> float:
        return self.speed * duration * (1 + REACH_SLACK)

    def footprint(self, duration: float, spacing: np.ndarray) -> np.ndarray:
        """The cell offsets (2q1+1, 2q2+1) bool a sensor may move by between layers `duration` apart: some point of
        the one cell within reach of some point of the other (half-open cells: offset d is reachable iff
        (|d| - 1) h < R, taken as <= R here, never smaller)."""
        r = self.radius(duration)
        q = np.array([0, 0]) if r == 0 else np.floor(r / spacing).astype(int) + 1
        d1 = np.arange(-q[0], q[0] + 1)[:, None]
        d2 = np.arange(-q[1], q[1] + 1)[None, :]
        if self.per_axis or r == 0:
            return np.ones((d1.size, d2.size), bool)
        gap1 = np.maximum(np.abs(d1) - 1, 0) * spacing[0]
        gap2 = np.maximum(np.abs(d2) - 1, 0) * spacing[1]
        return gap1 ** 2 + gap2 ** 2 <= r * r

    def describe(self, name: str) -> str:
        if self.per_axis:
            return (f"{name}: |dx_i/dt| <= {self.speed:g} per axis (a velocity-controlled vehicle: its exact reach)")
        return (f"{name}: |dx/dt| <= {self.speed:g}, the vehicle's speed bound (a relaxation of its dynamics: "
                f"every path it can drive has that speed, not every such path is drivable)")


def node_boxes(layers: Layers, reaches: list[Reach], spacing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each node, the cell offsets q (K, 2) and the box half-widths a (K, 2) such that a sensor in cell C at
    its layer is, at the node, in the union over |d_i| <= q_i of (C + d h) + [-a1, a1] x [-a2, a2], for every
    reach given (the widest is taken): C + [-r, r] per axis is covered with q = floor(r / h), a = h / 2 + r - q h."""
    r = max(reach.radius(1.0) for reach in reaches) * layers.lag  # per axis: |dx_i| <= |dx| <= S dt
    q = np.floor(r[:, None] / spacing[None, :]).astype(int)
    return q, spacing[None, :] / 2 + r[:, None] - q * spacing[None, :]


def cell_mask(grid: CellGrid, region, keep_out=()) -> np.ndarray:
    """(n1, n2) bool: the cells a sensor confined to `region` (an `oed.core.geometry.Domain`) outside the keep-out discs
    can be in. A cell is removed only if no point of it (closed) lies in the admissible set: cells that touch the
    region are kept, which keeps the relaxation a superset of the admissible paths."""
    e1, e2 = grid.edges()
    lo1 = e1[:-1][:, None] * np.ones((1, grid.shape[1]))
    hi1 = e1[1:][:, None] * np.ones((1, grid.shape[1]))
    lo2 = e2[:-1][None, :] * np.ones((grid.shape[0], 1))
    hi2 = e2[1:][None, :] * np.ones((grid.shape[0], 1))
    if isinstance(region, Box):
        (r1, r2), (s1, s2) = region.lower, region.upper
        mask = (hi1 >= r1) & (lo1 <= s1) & (hi2 >= r2) & (lo2 <= s2)
    else:  # a polygon (holes, obstacles): shapely on the closed cells
        import shapely  # deferred: shapely, for polygon domains only

        boxes = shapely.box(lo1.ravel(), lo2.ravel(), hi1.ravel(), hi2.ravel())
        mask = shapely.intersects(boxes, region.polygon).reshape(grid.shape)
    for centre, radius in keep_out:  # a cell wholly inside the open disc |x - c| < radius is inadmissible
        far1 = np.maximum(np.abs(lo1 - centre[0]), np.abs(hi1 - centre[0]))
        far2 = np.maximum(np.abs(lo2 - centre[1]), np.abs(hi2 - centre[1]))
        mask &= far1 ** 2 + far2 ** 2 >= radius ** 2
    return mask


def automatic_grid(bounds, times: np.ndarray, speed: float, cells: int | None, block: int | None,
                   target: int) -> tuple[CellGrid, int]:
    """The default grid and layer block: the reach between layers just below a whole number q of cells, so that a
    grid path moving q cells per layer is no faster than the vehicle (the cells' snapping distance does not add
    up over layers). `cells` (along the longer side) and `block` (nodes per layer) override the choice."""
    lower, upper = np.array(bounds.lower, float), np.array(bounds.upper, float)
    extent = upper - lower
    longer = float(extent.max())
    dt = float(np.median(np.diff(times))) if times.size > 1 else 1.0
    step = speed * dt  # reach per node
    if block is None:
        if step <= 0:
            block = 1
        else:
            per_node = step / (longer / (cells or target))  # cells crossed per node
            block = 1 if per_node >= 1 else max(1, int(round(1 / per_node)))
    if cells is None:
        reach = step * block
        if reach <= 0:
            cells = target
        else:
            q = max(1, int(round(reach / (longer / target))))
            cells = max(1, math.floor(q * longer / reach * (1 - 1e-9)))  # reach / h below q, with a margin
    shape = tuple(max(1, int(round(cells * extent[i] / longer))) for i in range(2))
    return CellGrid(tuple(lower), tuple(upper), shape), int(block)


def check_cells(value, field: str) -> int:
    return integer(value, field, low=2, note="cells along the longer side of the region")
