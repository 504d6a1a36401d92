"""The meshes of one domain at any spacing h: the model's own, and the coarser ones its error estimate solves on.

A family is what the options say about the domain without a size: the unit square (n = ceil(1/h) squares per
side), a polygon with its holes, pieces and mesher (`oed_fem.mesh.polygon_mesh` at spacing h), or a mesh
file (as read; at another h, its polygon meshed by Triangle, one boundary piece `boundary`). With grading
(`refinement = "graded"`) each mesh is refined towards its singular corners (`oed_fem.grading`). The size
of a mesh for orders and error estimates is h_eff = sqrt(area / degrees of freedom), which every mesh has,
graded or not.
"""

from __future__ import annotations

import numpy as np

from oed_fem import grading
from oed_fem import mesh as meshes

#: P_p elements: degrees of freedom per unit area at spacing h, for the size of a mesh before it is built
#: (a structured grid cut in two; Triangle's quality meshes of side h have about 1.6 times as many triangles)
DOFS_PER_AREA = {"P1": 1.0, "P2": 4.0}


class MeshFamily:
    """Meshes of the options' domain at any spacing (module docstring)."""

    def __init__(self, opts, neumann: tuple = (), graded: bool = False):
        self.opts = opts
        self.order = 2 if opts.element == "P2" else 1
        self.neumann = tuple(neumann)
        self.graded = graded
        self._file = None

    def base(self, h: float | None) -> meshes.Mesh:
        """The ungraded mesh at spacing h (None: the file's own mesh)."""
        opts = self.opts
        if opts.domain == "unit_square":
            return meshes.unit_square(max(2, int(np.ceil(1 / h - 1e-9))))
        if opts.domain == "polygon":
            return meshes.polygon_mesh(opts.polygon, opts.holes or [], h, "model", opts.pieces, opts.mesher)
        if self._file is None:
            self._file = meshes.from_file(opts.mesh_file, "model")
        if h is None:
            return self._file
        polygon = self._file.polygon
        rings = [np.asarray(polygon.exterior.coords)[:-1]] + [np.asarray(r.coords)[:-1] for r in polygon.interiors]
        mesh = meshes.triangulated_polygon(rings, polygon, {}, h, "model")
        return meshes.Mesh(mesh.mesh, {"boundary": mesh.mesh.boundary_facets()}, mesh.h, polygon)

    def corners(self, mesh: meshes.Mesh) -> list[grading.Corner]:
        return grading.singular_corners(mesh, self.neumann, self.order)

    def at(self, h: float | None) -> meshes.Mesh:
        """The family's mesh at spacing h, graded if the family grades."""
        mesh = self.base(h)
        return grading.graded(mesh, self.corners(mesh), self.order) if self.graded else mesh

    def order_cap(self, mesh: meshes.Mesh) -> float:
        """The highest order in h_eff the FIM reaches on the family's meshes: p + 1 for smooth solutions and
        graded meshes; 2 lambda below that on uniform meshes with a singular corner (module `grading`)."""
        cap = self.order + 1.0
        if not self.graded:
            for corner in self.corners(mesh):
                cap = min(cap, 2 * corner.exponent)
        return cap

    def area(self, mesh: meshes.Mesh) -> float:
        return 1.0 if mesh.polygon is None else float(mesh.polygon.area)


def effective_h(area: float, dofs: int) -> float:
    return float(np.sqrt(area / dofs))
