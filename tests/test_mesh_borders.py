"""Border simplification before a polygon budget (mesh/borders.py)."""

from __future__ import annotations

import numpy as np

from gimdiff_cli.mesh.borders import border_vertex_count, simplify_borders
from gimdiff_cli.mesh.parts import MeshPart, MeshParts
from gimdiff_cli.mesh.stitch import open_boundary_length


def grid(n: int, x0: float = 0.0, bump: float = 0.0) -> MeshPart:
    """An n x n vertex grid on [x0, x0 + 1] x [0, 1] in z = bump * sin(pi x) sin(pi y), with UVs."""
    j, i = np.meshgrid(np.arange(n), np.arange(n))
    x, y = j.ravel() / (n - 1), i.ravel() / (n - 1)
    v = np.stack([x0 + x, y, bump * np.sin(np.pi * x) * np.sin(np.pi * y)], 1).astype(np.float32)
    a = (i[:-1, :-1] * n + j[:-1, :-1]).ravel()
    f = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    return MeshPart(name=f"grid{x0}", vertices=v, faces=f.astype(np.int32), uv=np.stack([x, y], 1).astype(np.float32))


def area(part: MeshPart) -> float:
    t = part.vertices[part.faces].astype(np.float64)
    return float(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum())


def test_a_straight_border_keeps_only_its_corners():
    mesh = MeshParts(parts=[grid(41)])
    assert border_vertex_count(mesh) == 160
    out, err = simplify_borders(mesh, 1e-4)
    part = out.parts[0]
    assert border_vertex_count(out) <= 12  # the 4 corners, and a few the independent sets left
    assert abs(area(part) - 1.0) < 1e-6  # a flat square stays the square: nothing slid inward
    assert part.uv.shape == (len(part.vertices), 2) and np.all(err <= 1e-4)
    # Kept vertices are original vertices: positions and UVs unchanged.
    src = mesh.parts[0]
    index = {tuple(p): k for k, p in enumerate(src.vertices.tolist())}
    ids = np.array([index[tuple(p)] for p in part.vertices.tolist()])
    np.testing.assert_array_equal(part.uv, src.uv[ids])


def test_a_curved_border_stays_within_the_tolerance():
    from gimdiff_cli.mesh.borders import _border_neighbours, _segment_distance
    from gimdiff_cli.mesh.stitch import boundary_vertices

    flat = grid(41)
    v = flat.vertices.astype(np.float64)
    v[:, 2] = 0.2 * np.sin(3 * v[:, 0]) + 0.1 * np.cos(2 * v[:, 1])  # every side of the border curves
    part = MeshPart(name="curved", vertices=v.astype(np.float32), faces=flat.faces, uv=flat.uv)
    tol = 2e-3
    out, err = simplify_borders(MeshParts(parts=[part]), tol)
    kept = out.parts[0]
    assert border_vertex_count(out) < 0.5 * border_vertex_count(MeshParts(parts=[part]))
    assert np.all(err <= tol + 1e-9)
    # Every original border vertex lies within tol of the simplified border polyline.
    b, _, nxt = _border_neighbours(kept.faces.astype(np.int64), len(kept.vertices))
    a, c = kept.vertices[b].astype(np.float64), kept.vertices[nxt].astype(np.float64)
    original = part.vertices[boundary_vertices(part.faces, len(part.vertices))].astype(np.float64)
    d = np.min([_segment_distance(original, np.broadcast_to(a[k], original.shape), np.broadcast_to(c[k], original.shape))
                for k in range(len(a))], axis=0)
    assert d.max() <= tol + 1e-6


def test_a_shared_seam_loses_the_same_vertices_on_both_sides():
    left, right = grid(21, 0.0), grid(21, 1.0)  # the seam x = 1: the same 21 positions on both sides
    mesh = MeshParts(parts=[left, right])
    out, _ = simplify_borders(mesh, 1e-4)
    assert border_vertex_count(out) < 0.3 * border_vertex_count(mesh)
    seam = [{tuple(q) for q in p.vertices[p.vertices[:, 0] == 1.0].tolist()} for p in out.parts]
    assert seam[0] == seam[1] and len(seam[0]) < 21
    merged = out.merged().parts[0]
    assert open_boundary_length(merged.vertices, merged.faces) <= 6.0 + 1e-5  # the outline only: no crack
