"""Polygons of any shape meshed by a mesh generator (Triangle), against independent truth.

The mesh covers exactly shapely's polygon (areas agree to rounding), its boundary pieces are named, and P1 on
it keeps its order: a manufactured solution that vanishes on every edge of a hexagon with a triangular hole
(none of them parallel to an axis) converges with observed order ~2 in L2.
"""

import sys
from pathlib import Path

import numpy as np
import pytest
import shapely

from oed.errors import InputError
from oed_fem.model import FEMModel

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from fem_polygon_mms import HEXAGON, HOLE, l2_error, triangle_areas  # noqa: E402  (the manufactured solution)


def test_a_hexagon_with_a_triangular_hole_is_meshed_exactly_and_p1_converges_at_order_two():
    errors, sizes = [], []
    for h in (0.2, 0.1, 0.05):
        error, h_eff, model = l2_error("P1", h)
        mesh = model.mesh.mesh
        area = triangle_areas(mesh)
        np.testing.assert_allclose(area.sum(), shapely.Polygon(HEXAGON, [HOLE]).area, rtol=1e-12)
        assert set(model.mesh.boundaries) == {"outer", "hole1"}
        assert sum(len(v) for v in model.mesh.boundaries.values()) == mesh.boundary_facets().size
        # Triangle's bound: no triangle above the equilateral one of side h
        assert area.max() <= np.sqrt(3) / 4 * h**2 * (1 + 1e-9)
        errors.append(error)
        sizes.append(h_eff)
    observed = np.log(np.array(errors[:-1]) / errors[1:]) / np.log(np.array(sizes[:-1]) / sizes[1:])
    assert errors[-1] < errors[0] / 10
    np.testing.assert_allclose(observed[-1], 2.0, atol=0.25)


def test_the_axis_parallel_l_keeps_its_structured_grid_and_triangle_meshes_it_too_on_request():
    l_shape = [[0.0, 0.0], [1.0, 0.0], [1.0, 0.5], [0.5, 0.5], [0.5, 1.0], [0.0, 1.0]]
    grid = FEMModel(domain="polygon", polygon=l_shape, h=0.1, element="P1")
    unstructured = FEMModel(domain="polygon", polygon=l_shape, h=0.1, element="P1", mesher="triangle")
    assert grid.mesh.mesh.t.shape[1] == 2 * 75  # 75 squares of side 0.1, each cut in two
    assert unstructured.mesh.mesh.t.shape[1] != grid.mesh.mesh.t.shape[1]
    np.testing.assert_allclose(triangle_areas(unstructured.mesh.mesh).sum(), 0.75, rtol=1e-12)


def test_a_door_on_a_slanted_wall_is_its_own_boundary_piece():
    room = [[0.0, 0.0], [2.0, 0.0], [1.6, 1.0], [0.0, 1.0]]  # the right wall slants
    door = [[1.92, 0.2], [1.76, 0.6]]  # on it
    model = FEMModel(domain="polygon", polygon=room, h=0.1, element="P1", basis="constant", nominal=[0.05],
                     pieces={"door": door}, neumann=["outer"])
    mesh = model.mesh.mesh
    ends = mesh.p[:, mesh.facets[:, model.mesh.boundaries["door"]]]  # (2, 2, F)
    np.testing.assert_allclose(np.sum(np.linalg.norm(ends[:, 1] - ends[:, 0], axis=0)), np.hypot(0.16, 0.4),
                               rtol=1e-12)


@pytest.mark.parametrize("options, field", [
    ({"mesher": "delaunay"}, "model.mesher"),
    ({"mesher": "grid", "polygon": HEXAGON}, "model.polygon"),
    ({"polygon": [[0.0, 0.0], [1.0, 0.0]]}, "model.polygon"),
    ({"holes": [[[2.0, 2.0], [3.0, 2.0], [2.5, 3.0]]]}, "model.polygon"),
])
def test_bad_polygon_meshes_name_their_field(options, field):
    settings = {"domain": "polygon", "polygon": HEXAGON, "h": 0.2, "element": "P1", **options}
    with pytest.raises(InputError) as info:
        FEMModel(**settings)
    assert info.value.field == field
