"""Quadric edge collapse (mesh/qem.py) and the object-wide polygon budget built on it."""

import numpy as np
import pytest

from gimdiff_cli.convert.metrics import surface_distance
from gimdiff_cli.mesh.decimate import decimate
from gimdiff_cli.mesh.parts import MeshPart, MeshParts
from gimdiff_cli.mesh.qem import plane_quadrics, quadric_cost, quadric_optimum, simplify
from gimdiff_cli.mesh.stitch import open_boundary_length


def grid(n: int, to3d) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An n x n vertex grid on [0, 1]^2 mapped by to3d((N, 2)) -> (N, 3): vertices, faces, uv."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    uv = np.stack([u.ravel(), v.ravel()], 1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return to3d(uv), faces, uv


def cube_parts(n: int = 24) -> MeshParts:
    """A unit cube as 6 parts (one per side, outward winding), seams coincident bit for bit."""
    parts = []
    for axis in range(3):
        for side in (0.0, 1.0):
            def to3d(uv, axis=axis, side=side):
                p = np.insert(uv, axis, side, axis=1)
                return p - 0.5
            v, f, uv = grid(n, to3d)
            normal = np.zeros(3)
            normal[axis] = 1 if side else -1
            tri = v[f]
            if (np.cross(tri[0, 1] - tri[0, 0], tri[0, 2] - tri[0, 0]) @ normal) < 0:
                f = f[:, ::-1]
            parts.append(MeshPart(name=f"side{axis}{int(side)}", vertices=v.astype(np.float32),
                                  faces=f.astype(np.int32), uv=uv.astype(np.float32)))
    return MeshParts(parts=parts)


def test_quadric_of_a_plane_measures_squared_distance_and_has_no_unique_optimum():
    q = plane_quadrics(np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 2.0]]), np.array([3.0]))
    assert quadric_cost(q, np.array([[5.0, -1.0, 4.0]]))[0] == pytest.approx(3.0 * 4.0)
    _, good = quadric_optimum(q)
    assert not good[0]
    # Three planes through (1, 2, 3) meet there.
    normals = np.eye(3)
    q3 = plane_quadrics(normals, np.tile([1.0, 2.0, 3.0], (3, 1)), np.ones(3)).sum(0, keepdims=True)
    p, good = quadric_optimum(q3)
    assert good[0] and np.allclose(p[0], [1, 2, 3])


def test_a_flat_square_keeps_its_outline_and_area():
    v, f, uv = grid(40, lambda uv: np.c_[uv, np.zeros(len(uv))])
    out = simplify(v, f, 200, attributes=uv)
    faces = out.faces
    assert 0 < len(faces) <= 200
    tri = out.vertices[faces]
    area = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
    assert np.all(area > 0)  # nothing flipped
    assert area.sum() == pytest.approx(1.0, abs=1e-9)  # the outline is the square's
    used = np.unique(faces)
    for corner in ([0, 0], [1, 0], [0, 1], [1, 1]):
        assert np.any(np.all(out.vertices[used, :2] == corner, axis=1))
    # Texture coordinates follow the positions (uv == xy on this square).
    np.testing.assert_allclose(out.attributes[used], out.vertices[used, :2], atol=1e-9)


def test_a_sphere_keeps_its_shape_within_the_budget():
    def to3d(uv):
        theta, phi = uv[:, 0] * 2 * np.pi, (uv[:, 1] - 0.5) * np.pi * 0.9
        return np.c_[np.cos(phi) * np.cos(theta), np.sin(phi), np.cos(phi) * np.sin(theta)]
    v, f, _ = grid(80, to3d)
    out = simplify(v, f, 1500)
    assert len(out.faces) <= 1500
    d = surface_distance(v, f, out.vertices, out.faces, samples=20000)
    assert d["symmetric_pct_diag"] < 0.1, d


def test_the_cube_simplifies_to_its_sides_with_seams_closed_and_uvs_mapping():
    cube = cube_parts()
    welded_length = open_boundary_length(*_merged(cube))
    assert welded_length == pytest.approx(0.0)
    small = decimate(cube, 120)
    assert small.num_faces <= 120
    assert [p.name for p in small.parts] == [p.name for p in cube.parts]
    v, f = _merged(small)
    assert open_boundary_length(v, f) == pytest.approx(0.0, abs=1e-9)  # both sides of every seam alike
    d = surface_distance(*_merged(cube), v, f, samples=20000)
    assert d["symmetric_pct_diag"] < 1e-6, d
    for k, part in enumerate(small.parts):
        # On each side uv is its two in-plane coordinates (+ 0.5): vertices the object-wide pass
        # kept or moved carry exact UVs; those the per-part first pass moved take the nearest
        # original vertex's, within one grid step.
        axis = k // 2
        truth = np.delete(part.vertices.astype(np.float64), axis, axis=1) + 0.5
        assert np.abs(part.uv - truth).max() <= 1.0 / 23 + 1e-6


def test_the_budget_holds_for_any_size():
    cube = cube_parts(12)
    for budget in (1000, 300, 40, 13):
        small = decimate(cube, budget)
        assert 0 < small.num_faces <= budget


def _merged(mesh: MeshParts) -> tuple[np.ndarray, np.ndarray]:
    m = mesh.merged().parts[0]
    return m.vertices.astype(np.float64), m.faces
