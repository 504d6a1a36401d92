"""Triangular meshes for the FEM model: the unit square, polygons with holes, meshio files.

A mesh comes with its named boundary pieces (facet index arrays), which the
model's `neumann` option refers to: the unit square has left, right, bottom,
top; a polygon has outer and hole1, hole2, ...; a file has boundary.

Polygons whose edges are all parallel to the axes (rooms, pillars, L shapes)
are meshed exactly, without a mesh generator: a tensor grid whose lines pass
through every vertex coordinate, refined to spacing <= h, each cell cut in two
triangles, keeping the cells inside. Other polygons need a mesh file (meshio
reads Gmsh, VTK, ...).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from skfem import MeshTri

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


def rectilinear_polygon(outer, holes, spacing: float, where: str, pieces: dict | None = None) -> Mesh:
    """The polygon `outer` minus `holes` (vertex lists), all edges parallel to the axes, grid spacing <= spacing.

    `pieces` names boundary segments {name: [[x0, y0], [x1, y1]]} (a door in a wall): their facets form
    that piece and leave outer/holeK.
    """
    from shapely.geometry import Point, Polygon

    rings = [np.asarray(outer, dtype=float)] + [np.asarray(h, dtype=float) for h in holes]
    for k, ring in enumerate(rings):
        field = f"{where}.polygon" if k == 0 else f"{where}.holes[{k - 1}]"
        if ring.ndim != 2 or ring.shape[1] != 2 or ring.shape[0] < 4:
            raise InputError(field, f"must be a list of at least 4 [x, y] vertices, got shape {ring.shape}")
        edges = np.roll(ring, -1, axis=0) - ring
        if not np.all((np.abs(edges[:, 0]) < 1e-12) | (np.abs(edges[:, 1]) < 1e-12)):
            raise InputError(field, "the FEM model meshes polygons whose edges are parallel to the axes; "
                             "give other shapes as model.mesh_file (any format meshio reads)")
    polygon = Polygon(rings[0], rings[1:])
    if not polygon.is_valid or polygon.area <= 0:
        raise InputError(f"{where}.polygon", "outer boundary and holes must form a valid polygon with area > 0 "
                         "(holes inside the outer boundary, not overlapping)")
    pieces = dict(pieces or {})
    segments = {}
    for name, segment in pieces.items():
        segment = np.asarray(segment, dtype=float)
        if segment.shape != (2, 2) or not np.all(np.isfinite(segment)):
            raise InputError(f"{where}.pieces.{name}", f"must be a segment [[x0, y0], [x1, y1]], got {segment.tolist()}")
        segments[name] = segment
    all_vertices = np.concatenate(rings + list(segments.values()))
    xs, ys = _breakpoints(all_vertices[:, 0], spacing), _breakpoints(all_vertices[:, 1], spacing)
    grid = MeshTri.init_tensor(xs, ys)
    centres = grid.p[:, grid.t].mean(axis=1)
    from shapely import contains_xy

    outside = np.flatnonzero(~contains_xy(polygon, centres[0], centres[1]))
    mesh = grid.remove_elements(outside) if outside.size else grid
    facets = mesh.boundary_facets()
    mid = mesh.p[:, mesh.facets[:, facets]].mean(axis=1)
    boundaries = {}
    from shapely.geometry import LinearRing, LineString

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
    import meshio
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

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
