"""Vehicles inside a region that is not a box: smooth NLP rows for the Pyomo.dae planners, and the plan's check.

A region R (a `PolygonDomain`: a polygon with holes, obstacles cut out) lies in its bounding box B, which the
planners already impose as bounds on the positions. What is left, B minus R, is cut into convex pieces P_k
(`exterior_pieces`: the parts of B - R and the holes; a part that is not convex is triangulated by shapely's
constrained Delaunay triangulation and its triangles merged greedily while their union stays convex). Each piece
is an intersection of half-planes, P_k = {x in B : a_i . x - b_i <= 0 for all i}, |a_i| = 1, the edges on the
boundary of B left out (the bounds keep them). A point of B lies in R if and only if it lies in the interior of
no piece: max_i (a_i . x - b_i) >= 0 for every k.

The rows, at every collocation point of every vehicle whose region is not a box, one per piece with n_k
half-planes (a log-sum-exp, smooth, with exact first and second derivatives):

    (1/rho) log sum_i exp(rho (a_i . x - b_i))  >=  margin + log(n_k) / rho.

The log-sum-exp exceeds the max by at most log(n_k)/rho, so a row implies max_i (a_i . x - b_i) >= margin, and as
the distance from x to the convex piece is at least every a_i . x - b_i, dist(x, P_k) >= margin. The rows are
conservative by at most log(n_k)/rho, where several half-planes are nearly equal (next to a corner of a piece).

They hold at the collocation points only. `margin` is half the longest distance a vehicle can cover between two
consecutive collocation points (its dynamics' `speed_bound` times the longest step of the window): the distance to
a piece is 1-Lipschitz, so on a straight segment of length L between two points at distance >= margin >= L/2
it stays >= 0, and the plan (linear between its collocation points) stays in R on every segment. Each plan is
checked on every segment all the same (`PolygonDomain.contains_path`, and the signed distance on 2001 times,
`check_plan`); a path that leaves R between its points is reported (the plan's status and `info["region"]`), not
hidden.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oed.core.problem import Trajectories
from oed.errors import InputError
from oed_pyomo.options import WHERE
from oed_pyomo.trajectory import pin

# rho in units of the bounding box's diameter D: exponents rho (a . x - b) stay below RHO_TIMES_DIAMETER inside B
# (no overflow), and the rows are conservative by at most log(n) D / RHO_TIMES_DIAMETER (0.7% of D for n = 4)
RHO_TIMES_DIAMETER = 200.0
# a sample point counts as inside when its signed distance is at least -CHECK_TOLERANCE (Ipopt's roundoff)
CHECK_TOLERANCE = 1e-8


@dataclass(frozen=True)
class ConvexPiece:
    """{x in B : normals @ x - offsets <= 0}: a convex part of the bounding box that a vehicle must stay out of."""

    normals: np.ndarray  # (n, 2), unit outward normals of the kept edges
    offsets: np.ndarray  # (n,)
    polygon: object  # the shapely polygon (for checks and pictures)

    def values(self, x: np.ndarray) -> np.ndarray:
        """(P, n): a_i . x - b_i; all <= 0 inside the piece, the max is >= 0 outside it."""
        return np.atleast_2d(x) @ self.normals.T - self.offsets


def _is_convex(polygon) -> bool:
    return polygon.convex_hull.area - polygon.area <= 1e-12 * max(polygon.area, 1e-300)


def _convex_parts(polygon) -> list:
    """Convex polygons whose union is `polygon`: itself if convex, else its triangles merged greedily."""
    import shapely  # deferred (all shapely imports here): polygon regions only

    polygon = shapely.normalize(polygon.simplify(0.0))
    if _is_convex(polygon):
        return [polygon]
    parts = list(shapely.constrained_delaunay_triangles(polygon).geoms)
    merged = True
    while merged:
        merged = False
        for i in range(len(parts)):
            for j in range(i + 1, len(parts)):
                if parts[i].intersection(parts[j]).length <= 1e-12:  # no shared edge
                    continue
                union = parts[i].union(parts[j])
                if union.geom_type == "Polygon" and _is_convex(union):
                    parts[i] = union.simplify(0.0)
                    del parts[j]
                    merged = True
                    break
            if merged:
                break
    return parts


def _half_planes(part, lower, upper) -> ConvexPiece:
    from shapely.geometry.polygon import orient  # deferred: polygon regions only

    ring = np.asarray(orient(part, sign=1.0).exterior.coords)  # counter-clockwise, closed
    normals, offsets = [], []
    for p, q in zip(ring[:-1], ring[1:]):
        d = q - p
        length = float(np.hypot(*d))
        if length <= 1e-14:
            continue
        on_box = any(abs(p[c] - bound[c]) <= 1e-12 and abs(q[c] - bound[c]) <= 1e-12
                     for c in range(2) for bound in (lower, upper))
        if on_box:  # the bounds on the positions keep a vehicle on this side
            continue
        n = np.array([d[1], -d[0]]) / length  # outward for a counter-clockwise ring
        normals.append(n)
        offsets.append(float(n @ p))
    return ConvexPiece(np.array(normals).reshape(-1, 2), np.array(offsets), part)


def exterior_pieces(region) -> list[ConvexPiece]:
    """The convex pieces of (bounding box of `region`) minus `region` (module docstring); [] for a box."""
    if region.is_convex_box():
        return []
    import shapely  # deferred: polygon regions only

    polygon = getattr(region, "polygon", None)
    if polygon is None:
        raise InputError("design.region", f"the region {region} is neither a box nor a polygon: the Pyomo.dae planners "
                         "keep vehicles in boxes and polygons (with holes) only")
    lower, upper = np.array(region.lower), np.array(region.upper)
    rest = shapely.box(*lower, *upper).difference(polygon)
    parts = [] if rest.is_empty else [g for g in getattr(rest, "geoms", [rest]) if g.area > 1e-14]
    pieces = [_half_planes(c, lower, upper) for part in parts for c in _convex_parts(part)]
    return [p for p in pieces if p.normals.shape[0] > 0]


@dataclass(frozen=True)
class RegionRows:
    """The rows of one vehicle's region: its convex exterior pieces, rho and the margin (module docstring)."""

    pieces: tuple[ConvexPiece, ...]
    rho: float
    margin: float

    @classmethod
    def of(cls, region, margin: float) -> "RegionRows":
        diameter = float(np.linalg.norm(np.array(region.upper) - np.array(region.lower)))
        return cls(tuple(exterior_pieces(region)), RHO_TIMES_DIAMETER / diameter, float(margin))

    def values(self, x: np.ndarray) -> np.ndarray:
        """(P, pieces): the left-hand side minus the right-hand side of each row at points x; >= 0 is feasible."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        out = np.empty((x.shape[0], len(self.pieces)))
        for k, piece in enumerate(self.pieces):
            z = self.rho * piece.values(x)
            top = z.max(axis=1)
            lse = (top + np.log(np.exp(z - top[:, None]).sum(axis=1))) / self.rho
            out[:, k] = lse - self.bound(k)
        return out

    def expression(self, k: int, point):
        """Row k's left-hand side minus its constant, (1/rho) log sum exp(rho (a_i . x - b_i)), for Pyomo `point`."""
        import pyomo.environ as pyo  # deferred (all Pyomo imports here): only an NLP needs it

        piece = self.pieces[k]
        terms = [pyo.exp(self.rho * (float(a[0]) * point[0] + float(a[1]) * point[1] - float(b)))
                 for a, b in zip(piece.normals, piece.offsets)]
        return pyo.log(sum(terms)) / self.rho

    def bound(self, k: int) -> float:
        """Row k's right-hand side at a collocation point: margin + log(n_k) / rho."""
        return self.margin + math.log(self.pieces[k].normals.shape[0]) / self.rho

    def describe(self) -> dict:
        """What the rows are built from (for the NLP cache's key and the plan's info)."""
        return {"pieces": [[np.round(p.normals, 12).tolist(), np.round(p.offsets, 12).tolist()] for p in self.pieces],
                "rho": self.rho, "margin": self.margin}


def collocation_margin(vehicle, tau: np.ndarray, duration: float, option: float, where: str) -> float:
    """The margin of a vehicle's rows: `option` if given (>= 0), else half the longest distance it can cover between
    two consecutive collocation points at its dynamics' speed bound over a window of `duration`."""
    if option >= 0:
        return float(option)
    speed = vehicle.dynamics.speed_bound
    if speed is None:
        raise InputError(f"{where}.region_margin", f"the vehicle {type(vehicle.dynamics).__name__} states no speed "
                         "bound (VehicleDynamics.speed_bound), so the distance it covers between collocation points is "
                         "unknown: give region_margin (a length >= 0) for its region, which is not a box")
    return 0.5 * float(speed) * float(duration) * float(np.max(np.diff(tau)))


def check_plan(vehicles, times: np.ndarray, positions: np.ndarray, samples: int = 2001) -> dict:
    """Every vehicle's path (linear between `times`) against its region: knots, segments (exact containment) and
    the signed distance at `samples` times. Returns {"segments_inside", "knots_inside", "min_distance_knots",
    "min_distance_dense" (None when every region is a box), "samples", "vehicles_outside"}."""
    dense = np.linspace(times[0], times[-1], samples)
    report = {"segments_inside": True, "knots_inside": True, "min_distance_knots": math.inf,
              "min_distance_dense": math.inf, "samples": samples, "vehicles_outside": []}
    for j, v in enumerate(vehicles):
        if v.region.is_convex_box():
            continue
        region = v.region
        knots = region.signed_distance(positions[j])
        at = np.column_stack([np.interp(dense, times, positions[j][:, c]) for c in range(positions.shape[2])])
        inside = bool(np.all(region.contains_path(positions[j], CHECK_TOLERANCE)))
        report["knots_inside"] &= bool(np.all(knots >= -CHECK_TOLERANCE))
        report["segments_inside"] &= inside
        report["min_distance_knots"] = min(report["min_distance_knots"], float(knots.min()))
        report["min_distance_dense"] = min(report["min_distance_dense"], float(region.signed_distance(at).min()))
        if not inside:
            report["vehicles_outside"].append(v.name)
    for key in ("min_distance_knots", "min_distance_dense"):  # no region but boxes: nothing measured (JSON has no inf)
        if math.isinf(report[key]):
            report[key] = None
    return report


def retracted(vehicles, times: np.ndarray, positions: np.ndarray, samples: int = 2001):
    """(times, positions) of the paths resampled at `samples` times, each sample outside its region moved to the
    nearest point inside: what a path that leaves its region between collocation points is re-checked along (the
    model may have no field outside its domain)."""
    dense = np.linspace(times[0], times[-1], samples)
    out = np.array([np.column_stack([np.interp(dense, times, positions[j][:, c]) for c in range(positions.shape[2])])
                    for j in range(positions.shape[0])])
    for j, v in enumerate(vehicles):
        if not v.region.is_convex_box():
            out[j] = v.region.nearest_inside(out[j], margin=1e-9)
    return dense, out


# the right-hand side of a start's region rows when the start is pinned (the rows then say nothing): below any
# log-sum-exp inside the bounding box, whose half-plane values are at least minus its diameter
REGION_ROW_OFF = 1e6


def region_constraint(model, vehicles, tau: np.ndarray, duration: float, margin_option: float) -> list:
    """The log-sum-exp rows that keep each vehicle whose region is not a box outside every convex piece of its
    complement (py) at every collocation point; a free start is held by the same rows through the pinned
    `region_start_margin[j]` (the margin, or -REGION_ROW_OFF where the start is given). Returns each vehicle's
    `RegionRows` (none for a box: its bounds suffice)."""
    import pyomo.environ as pyo  # deferred: only an NLP needs Pyomo

    rows = []
    for v in vehicles:
        if v.region.is_convex_box():
            rows.append(RegionRows((), 1.0, 0.0))
        else:
            margin = collocation_margin(v, tau, duration, margin_option, WHERE)
            rows.append(RegionRows.of(v.region, margin))
    walled = [j for j, r in enumerate(rows) if r.pieces]
    if not walled:
        return rows
    pos = vehicles[0].dynamics.position_indices
    index = [(j, k) for j in walled for k in range(len(rows[j].pieces))]
    model.region_start_margin = pyo.Var(walled, initialize=0.0)
    for j in walled:
        pin(model.region_start_margin[j], -REGION_ROW_OFF)

    def rule(mdl, j, k, t):
        point = [mdl.s[j, c, t] for c in pos]
        lse = rows[j].expression(k, point)
        if t == 0.0:
            return lse >= mdl.region_start_margin[j] + (rows[j].bound(k) - rows[j].margin)
        return lse >= rows[j].bound(k)

    model.region = pyo.Constraint(index, model.t, rule=rule)
    return rows


def checked_in_regions(vehicles, times, positions, result):
    """(trajectories to re-check, the region report, status, optimal) of a plan's positions: a plan whose path
    leaves a region between (or at) its collocation points is reported in its status and not optimal, and is
    re-checked along the nearest points inside (the model may have no field outside its domain)."""
    report = check_plan(vehicles, times, positions)
    if report["segments_inside"]:
        return Trajectories(times, positions), report, result.status, result.optimal
    dense, inside = retracted(vehicles, times, positions)
    report["rechecked_along"] = "the nearest points inside"
    status = (f"{result.status}; the path of {', '.join(report['vehicles_outside'])} leaves its region by up to "
              f"{-report['min_distance_dense']:.2e} between collocation points (re-checked along the nearest points "
              f"inside)")
    return Trajectories(dense, inside), report, status, False

