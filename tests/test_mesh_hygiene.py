"""Mesh hygiene in every output: no degenerate faces, no unused vertices, no non-manifold edge
after welding, no face turned by stitching (issue 15, item 4)."""

import numpy as np
import pytest

from conftest import SHARED_MESHES, grid_gim
from gimdiff_cli.gim import GeometryImage
from gimdiff_cli.mesh import MeshPart, MeshParts, extract_mesh
from gimdiff_cli.mesh.normals import face_normals
from gimdiff_cli.mesh.stitch import hygiene

CLEAN = {"zero_area_faces": 0, "unused_vertices": 0, "non_manifold_edges": 0}


def ringed_gim(h: int = 16, w: int = 24) -> GeometryImage:
    """Two charts whose outermost pixels sit on their outlines, as `gimdiff convert` writes its
    boundary ring: border pixels repeat their inner neighbour's position (corners three times)."""
    gim = grid_gim(h, w, chart_cols=2, gap=2)
    xyz = gim.xyz.copy()
    for lo, hi in ((0, 11), (13, 24)):
        band = xyz[:, lo:hi]
        band[0], band[-1] = band[1], band[-2]
        band[:, 0], band[:, -1] = band[:, 1], band[:, -2]
    return GeometryImage(xyz=xyz, mask=gim.mask, albedo=gim.albedo, chart=gim.chart)


def test_hygiene_counts_what_it_says():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [5, 5, 5], [0, 0, 1]], np.float32)
    f = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 5]], np.int32)  # a zero-area face; vertex 4 unused
    got = hygiene(MeshParts(parts=[MeshPart("a", v, f), MeshPart("b", v[[0, 1, 5]], np.array([[0, 1, 2]], np.int32))]))
    # Welded, edge 0-1 has five faces (the zero-area one welds away): one non-manifold edge.
    assert got == {"zero_area_faces": 1, "unused_vertices": 1, "non_manifold_edges": 1}


@pytest.mark.parametrize("stitch", [False, True])
def test_coincident_border_pixels_give_a_clean_mesh(stitch):
    gim = ringed_gim()
    mesh = extract_mesh(gim, stitch=stitch, normals=False)
    assert hygiene(mesh) == CLEAN
    for part in mesh.parts:
        assert part.uv.shape == (len(part.vertices), 2)
        assert np.linalg.norm(face_normals(part.vertices, part.faces), axis=1).min() > 0
    # With normals and hard edges, every vertex still belongs to a face.
    for part in extract_mesh(gim, stitch=stitch, crease_angle=30).parts:
        assert len(np.unique(part.faces)) == len(part.vertices) == len(part.normals)


def test_faces_the_guard_drops_leave_no_vertex_behind():
    gim = grid_gim(20, 24)
    xyz = gim.xyz.copy()
    xyz[5, 4, 1] += 1.0  # a lone pixel jumps: the guard drops all its faces
    mesh = extract_mesh(GeometryImage(xyz=xyz, mask=gim.mask, albedo=gim.albedo, chart=gim.chart), normals=False)
    assert hygiene(mesh) == CLEAN
    assert mesh.num_vertices == 20 * 24 - 1


@pytest.mark.skipif(not (SHARED_MESHES / "DamagedHelmet.glb").exists(), reason="shared meshes absent")
def test_a_converted_shared_mesh_extracts_clean_and_stitching_costs_little():
    from gimdiff_cli.convert.load import load_mesh
    from gimdiff_cli.convert.metrics import surface_distance
    from gimdiff_cli.convert.pipeline import convert_mesh

    # DamagedHelmet: 521 charts, mirrored and stacked UVs, thin shells, the boundary ring's
    # coincident pixels everywhere. Measured before: 1-3 % of its faces had zero area, stitching
    # left ~1000 non-manifold edges and ~800 unused vertices and raised Chamfer by 14-26 %.
    # (At 128 and 192 px a few edges of its faces on the mirror plane, coincident in the source,
    # are used by four faces before any stitching; 160 px has none.)
    path = SHARED_MESHES / "DamagedHelmet.glb"
    gim = convert_mesh(path, resolution=160).gim
    plain, stitched = extract_mesh(gim, stitch=False, normals=False), extract_mesh(gim, normals=False)
    assert hygiene(plain) == hygiene(stitched) == CLEAN
    src = load_mesh(path).corners.reshape(-1, 3)
    sf = np.arange(len(src)).reshape(-1, 3)
    d = [surface_distance(src, sf, m.merged().parts[0].vertices.astype(np.float64), m.merged().parts[0].faces,
                          samples=20000)["symmetric_pct_diag"] for m in (plain, stitched)]
    assert d[1] <= 1.03 * d[0], d
