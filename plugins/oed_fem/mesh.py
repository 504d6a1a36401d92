"""Triangular meshes for the FEM model: the unit square, polygons with holes, meshio files.

A mesh comes with its named boundary pieces (facet index arrays), which the
model's `neumann` option refers to: the unit square has left, right, bottom,
top; a polygon has outer and hole1, hole2, ...; a file has boundary.

Any polygon with holes is meshed by Shewchuk's Triangle (the `triangle`
package: a constrained Delaunay triangulation refined to a quality mesh, no
angle below 30 degrees, no triangle larger than the equilateral one of side h,
boundary edges split to length <= h first), `mesher = "triangle"`. Polygons
whose edges are all parallel to the axes (rooms, pillars, L shapes) may instead
be meshed by a structured grid, `mesher = "grid"`: a tensor grid whose lines
pass through every vertex coordinate, refined to spacing <= h, each cell cut in
two triangles, keeping the cells inside. The default, "auto", takes the grid
for those and Triangle for every other polygon. Mesh files: meshio (Gmsh, VTK, ...).
"""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass

import numpy as np
from skfem import MeshTri

from oed.core.validate import choice
from oed.errors import InputError


@dataclass(frozen=True)
class Mesh:
    mesh: MeshTri
    boundaries: dict  # name -> facet indices
    h: float  # the longest element edge
    polygon: object = None  # shapely geometry of the domain (None: the unit square)


def _longest_edge(mesh: MeshTri) -> float:
    p = mesh.p[:, mesh.facets]
    return float(np.max(np.linalg.norm(p[:, 1] - p[:, 0], axis=0)))


def unit_square(n: int) -> Mesh:
    """n x n squares, each cut by its diagonal: 2 n^2 triangles, h = sqrt(2)/n."""
    nodes = np.linspace(0.0, 1.0, n + 1)
    mesh = MeshTri.init_tensor(nodes, nodes)
    facets = mesh.boundary_facets()
    mid = mesh.p[:, mesh.facets[:, facets]].mean(axis=1)
    tol = 0.25 / n
    boundaries = {"left": facets[mid[0] < tol], "right": facets[mid[0] > 1 - tol],
                  "bottom": facets[mid[1] < tol], "top": facets[mid[1] > 1 - tol]}
    return Mesh(mesh, boundaries, _longest_edge(mesh))


def _breakpoints(values: np.ndarray, spacing: float) -> np.ndarray:
    values = np.unique(values)
    out = [values[:1]]
    for a, b in zip(values[:-1], values[1:]):
        pieces = max(1, int(np.ceil((b - a) / spacing - 1e-9)))
        out.append(np.linspace(a, b, pieces + 1)[1:])
    return np.concatenate(out)


MESHERS = ("auto", "triangle", "grid")
# Triangle's quality bound: no angle below this many degrees (it guarantees termination up to about 33.8)
MIN_ANGLE = 30.0


def _axis_parallel(ring: np.ndarray) -> bool:
    edges = np.roll(ring, -1, axis=0) - ring
    return bool(np.all((np.abs(edges[:, 0]) < 1e-12) | (np.abs(edges[:, 1]) < 1e-12)))


def _checked_polygon(outer, holes, where: str, pieces: dict | None, minimum: int):
    """(rings, shapely polygon, named segments) of a polygon given as vertex lists, each checked."""
    from shapely.geometry import Polygon  # deferred, as triangle and meshio are: the unit square needs none

    rings = []
    for k, ring in enumerate([outer] + list(holes)):
        field = f"{where}.polygon" if k == 0 else f"{where}.holes[{k - 1}]"
        try:
            ring = np.asarray(ring, dtype=float)
        except (TypeError, ValueError):
            raise InputError(field, "must be a list of [x, y] vertices (numbers)") from None
        if ring.ndim != 2 or ring.shape[1] != 2 or ring.shape[0] < minimum or not np.all(np.isfinite(ring)):
            raise InputError(field, f"must be a list of at least {minimum} finite [x, y] vertices, got shape "
                             f"{ring.shape}")
        rings.append(ring)
    polygon = Polygon(rings[0], rings[1:])
    if not polygon.is_valid or polygon.area <= 0:
        raise InputError(f"{where}.polygon", "outer boundary and holes must form a valid polygon with area > 0 "
                         "(holes inside the outer boundary, not overlapping)")
    segments = {}
    for name, segment in dict(pieces or {}).items():
        segment = np.asarray(segment, dtype=float)
        if segment.shape != (2, 2) or not np.all(np.isfinite(segment)):
            raise InputError(f"{where}.pieces.{name}", f"must be a segment [[x0, y0], [x1, y1]], got {segment.tolist()}")
        segments[name] = segment
    return rings, polygon, segments


def polygon_mesh(outer, holes, spacing: float, where: str, pieces: dict | None = None, mesher: str = "auto") -> Mesh:
    """The polygon `outer` minus `holes` (vertex lists) meshed with elements of size about `spacing`
    (module docstring: `mesher` "auto", "triangle" or "grid").

    `pieces` names boundary segments {name: [[x0, y0], [x1, y1]]} (a door in a wall): their facets form
    that piece and leave outer/holeK.
    """
    choice(mesher, f"{where}.mesher", MESHERS)
    rings, polygon, segments = _checked_polygon(outer, holes, where, pieces, 3)
    rectilinear = all(_axis_parallel(ring) for ring in rings)
    if mesher == "grid" and not rectilinear:
        k = next(k for k, ring in enumerate(rings) if not _axis_parallel(ring))
        raise InputError(f"{where}.polygon" if k == 0 else f"{where}.holes[{k - 1}]",
                         "mesher = \"grid\" meshes polygons whose edges are parallel to the axes; use mesher = "
                         "\"triangle\" (or \"auto\") for this one")
    if mesher == "grid" or (mesher == "auto" and rectilinear):
        return rectilinear_polygon(outer, holes, spacing, where, pieces)
    return triangulated_polygon(rings, polygon, segments, spacing, where)


def _split_ring(ring: np.ndarray, spacing: float, extra: np.ndarray) -> np.ndarray:
    """The ring's vertices with the `extra` points that lie on its edges inserted, every edge then split into
    pieces of length <= spacing."""
    out = []
    for p, q in zip(ring, np.roll(ring, -1, axis=0)):
        d = q - p
        length = float(np.hypot(*d))
        stops = [0.0]
        for e in extra:  # a named piece's end point on this edge (a door's jamb) becomes a vertex
            s = float(np.dot(e - p, d) / length**2)
            if 1e-12 < s < 1 - 1e-12 and np.hypot(*(p + s * d - e)) < 1e-10:
                stops.append(s)
        stops = sorted(stops) + [1.0]
        for a, b in zip(stops[:-1], stops[1:]):
            pieces = max(1, int(np.ceil((b - a) * length / spacing - 1e-9)))
            out.extend(p + d * s for s in np.linspace(a, b, pieces + 1)[:-1])
    return np.array(out)


def triangle_area(spacing: float) -> str:
    """Triangle's area bound (the equilateral triangle of side `spacing`) in fixed notation, 12 significant
    digits: Triangle reads no exponent (in 'a1e-05' it would read the area 1 and a switch 'e')."""
    area = np.sqrt(3.0) / 4.0 * spacing**2
    return np.format_float_positional(area, precision=12, unique=False, fractional=False, trim="-")


def triangulated_polygon(rings, polygon, segments: dict, spacing: float, where: str) -> Mesh:
    """A quality mesh of the polygon by Triangle (module docstring)."""
    try:  # deferred, with shapely below: only a polygon meshed by Triangle needs them
        import triangle
    except ImportError:
        raise InputError(f"{where}.mesher", "meshing this polygon needs the Python package triangle "
                         "(pip install triangle), or mesher = \"grid\" for polygons with axis-parallel edges") from None
    from shapely.geometry import Polygon

    extra = np.concatenate(list(segments.values())) if segments else np.zeros((0, 2))
    vertices, edges, holes, start = [], [], [], 0
    for k, ring in enumerate(rings):
        points = _split_ring(ring, spacing, extra)
        n = points.shape[0]
        vertices.append(points)
        edges.append(np.column_stack([start + np.arange(n), start + (np.arange(n) + 1) % n]))
        if k > 0:
            holes.append(np.asarray(Polygon(ring).representative_point().coords[0]))
        start += n
    data = {"vertices": np.concatenate(vertices), "segments": np.concatenate(edges)}
    if holes:
        data["holes"] = np.array(holes)
    out = triangle.triangulate(data, f"pq{MIN_ANGLE:g}a{triangle_area(spacing)}")
    mesh = MeshTri(np.ascontiguousarray(out["vertices"].T), np.ascontiguousarray(out["triangles"].T))
    return _with_boundaries(mesh, rings, polygon, segments, where)


def rectilinear_polygon(outer, holes, spacing: float, where: str, pieces: dict | None = None) -> Mesh:
    """The polygon `outer` minus `holes` (vertex lists), all edges parallel to the axes, grid spacing <= spacing.

    `pieces` names boundary segments {name: [[x0, y0], [x1, y1]]} (a door in a wall): their facets form
    that piece and leave outer/holeK.
    """
    from shapely import contains_xy  # deferred: only polygons need shapely

    rings, polygon, segments = _checked_polygon(outer, holes, where, pieces, 4)
    for k, ring in enumerate(rings):
        if not _axis_parallel(ring):
            raise InputError(f"{where}.polygon" if k == 0 else f"{where}.holes[{k - 1}]",
                             "the structured grid meshes polygons whose edges are parallel to the axes")
    all_vertices = np.concatenate(rings + list(segments.values()))
    xs, ys = _breakpoints(all_vertices[:, 0], spacing), _breakpoints(all_vertices[:, 1], spacing)
    grid = MeshTri.init_tensor(xs, ys)
    centres = grid.p[:, grid.t].mean(axis=1)
    outside = np.flatnonzero(~contains_xy(polygon, centres[0], centres[1]))
    mesh = grid.remove_elements(outside) if outside.size else grid
    return _with_boundaries(mesh, rings, polygon, segments, where)


def _with_boundaries(mesh: MeshTri, rings, polygon, segments: dict, where: str) -> Mesh:
    """The mesh with its named boundary pieces: each named segment's facets, then outer and holeK (the rest)."""
    from shapely.geometry import LinearRing, LineString, Point  # deferred: only polygons need shapely

    facets = mesh.boundary_facets()
    mid = mesh.p[:, mesh.facets[:, facets]].mean(axis=1)
    boundaries = {}
    taken = np.zeros(facets.size, dtype=bool)
    for name, segment in segments.items():
        line = LineString(segment)
        on = np.array([line.distance(Point(x, y)) < 1e-9 for x, y in mid.T])
        if not on.any():
            raise InputError(f"{where}.pieces.{name}", f"the segment {segment.tolist()} lies on no boundary edge")
        boundaries[name] = facets[on]
        taken |= on
    for k, ring in enumerate(rings):
        line = LinearRing(ring)
        distance = np.array([line.distance(Point(x, y)) for x, y in mid.T])
        boundaries["outer" if k == 0 else f"hole{k}"] = facets[(distance < 1e-9) & ~taken]
    return Mesh(mesh, boundaries, _longest_edge(mesh), polygon)


def from_file(path: str, where: str) -> Mesh:
    """The triangles of a mesh file (meshio); one boundary piece, `boundary`."""
    import meshio  # deferred, with shapely: only a mesh file needs them
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    try:
        info = os.stat(path)
    except OSError as exc:
        raise InputError(f"{where}.mesh_file", f"cannot read {path!r} ({exc.strerror})") from None
    if not stat.S_ISREG(info.st_mode):  # a FIFO or a device would be read without end
        kind = "a folder" if stat.S_ISDIR(info.st_mode) else "not a regular file (a pipe, socket or device)"
        raise InputError(f"{where}.mesh_file", f"cannot read {path!r}: it is {kind}")
    try:
        data = meshio.read(path)
    except Exception as exc:  # meshio raises many kinds (missing file, unknown format, parse errors)
        raise InputError(f"{where}.mesh_file", f"cannot read {path!r}: {exc}") from None
    triangles = [c.data for c in data.cells if c.type == "triangle"]
    if not triangles:
        raise InputError(f"{where}.mesh_file", f"{path!r} has no triangle cells (the FEM model needs P1 triangles)")
    t = np.concatenate(triangles).T
    used = np.unique(t)
    renumber = np.full(data.points.shape[0], -1)
    renumber[used] = np.arange(used.size)
    mesh = MeshTri(np.ascontiguousarray(data.points[used, :2].T), renumber[t])
    polygon = unary_union([Polygon(mesh.p[:, tri].T) for tri in mesh.t.T])
    return Mesh(mesh, {"boundary": mesh.boundary_facets()}, _longest_edge(mesh), polygon)
