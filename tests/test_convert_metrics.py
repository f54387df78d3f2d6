import time

import numpy as np
import pytest
import trimesh

from gimdiff_cli.convert.metrics import (
    closest_point_on_triangles,
    point_to_surface_distance,
    sample_surface,
    surface_area,
    surface_distance,
)


def reference_closest(p, tri):
    """Closest points written the slow, obvious way (test oracle): the nearest of the 3 vertices,
    the 3 clamped edge projections and, when it falls inside, the projection onto the plane."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    cands = [a, b, c]
    for s0, s1 in ((a, b), (a, c), (b, c)):
        d = s1 - s0
        t = np.clip(np.einsum("ij,ij->i", p - s0, d) / np.einsum("ij,ij->i", d, d), 0, 1)
        cands.append(s0 + t[:, None] * d)
    # Plane projection by solving the 2x2 normal equations for p - a ~ u ab + v ac.
    m = np.stack([b - a, c - a], axis=2)  # (N, 3, 2)
    uv = np.linalg.solve(np.einsum("nki,nkj->nij", m, m), np.einsum("nki,nk->ni", m, p - a)[..., None])[..., 0]
    inside = (uv >= 0).all(1) & (uv.sum(1) <= 1)
    cands.append(np.where(inside[:, None], a + np.einsum("nij,nj->ni", m, uv), np.inf))
    cands = np.stack(cands)  # (7, N, 3)
    gap = np.linalg.norm(cands - p, axis=2)
    return cands[np.argmin(gap, axis=0), np.arange(len(p))], uv, inside


def brute_distance(p, v, f):
    """Distance from every point to every triangle, minimum taken: the oracle for the search."""
    tri = v[f]
    pp = np.repeat(p, len(f), axis=0)
    q = closest_point_on_triangles(pp, np.tile(tri, (len(p), 1, 1)))
    return np.linalg.norm(pp - q, axis=1).reshape(len(p), len(f)).min(axis=1)


def wobbly_sphere(subdivisions=2, seed=0):
    m = trimesh.creation.icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    return m.vertices + rng.normal(0, 0.03, m.vertices.shape), m.faces


def cad_like():
    """Two huge triangles (a 200 x 200 square at z = 0) next to a patch of ~800 tiny ones at
    z = 0.3 around (60, 60), plus a sliver, a collinear and a point-like face: nearest centroids
    there say little about nearest triangles."""
    big_v = np.array([[-100, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0]], float)
    big_f = np.array([[0, 1, 2], [0, 2, 3]])
    g = np.stack(np.meshgrid(np.linspace(0, 0.2, 21), np.linspace(0, 0.2, 21)), -1).reshape(-1, 2)
    tiny_v = np.column_stack([g + 60, 0.3 + 0.01 * np.sin(40 * g[:, 0])])
    i = np.arange(21 * 20).reshape(20, 21)[:, :20].ravel()
    tiny_f = np.concatenate([np.column_stack([i, i + 1, i + 22]), np.column_stack([i, i + 22, i + 21])]) + 4
    odd_v = np.array([[50, 50, 1], [70, 50, 1], [60, 50, 1 + 1e-12], [55, 55, 2], [65, 65, 2], [60, 60, 5]])
    n = 4 + len(tiny_v)
    odd_f = np.array([[n, n + 1, n + 2], [n + 3, n + 4, n + 3], [n + 5, n + 5, n + 5]])
    return np.concatenate([big_v, tiny_v, odd_v]), np.concatenate([big_f, tiny_f, odd_f])


def test_closest_point_matches_reference_in_all_seven_regions():
    rng = np.random.default_rng(0)
    n = 20_000
    tri = rng.normal(size=(n, 3, 3))
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    normal = np.cross(b - a, c - a)
    coef = rng.uniform(-1.5, 2.5, (n, 2))
    p = a + coef[:, :1] * (b - a) + coef[:, 1:] * (c - a) + rng.normal(size=(n, 1)) * normal
    want, _, _ = reference_closest(p, tri)
    got = closest_point_on_triangles(p, tri)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)

    # Which region each answer lies in, from its barycentric coordinates.
    m = np.stack([b - a, c - a], axis=2)
    uv = np.linalg.solve(np.einsum("nki,nkj->nij", m, m), np.einsum("nki,nk->ni", m, got - a)[..., None])[..., 0]
    bary = np.column_stack([1 - uv.sum(1), uv])
    zero = np.abs(bary) < 1e-9
    assert (bary > -1e-9).all()
    kind = [tuple(z) for z in zero]
    for region in [(False, True, True), (True, False, True), (True, True, False),  # vertices
                   (True, False, False), (False, True, False), (False, False, True),  # edges
                   (False, False, False)]:  # face
        assert kind.count(region) > 100, region


def test_closest_point_is_never_beaten_by_dense_samples():
    rng = np.random.default_rng(1)
    tri = rng.normal(size=(200, 3, 3))
    p = rng.normal(scale=2, size=(200, 3))
    got = closest_point_on_triangles(p, tri)
    s, t = np.meshgrid(np.linspace(0, 1, 120), np.linspace(0, 1, 120))
    keep = s + t <= 1
    s, t = s[keep], t[keep]
    dense = tri[:, None, 0] + s[None, :, None] * (tri[:, None, 1] - tri[:, None, 0]) \
        + t[None, :, None] * (tri[:, None, 2] - tri[:, None, 0])  # (200, S, 3)
    dense_best = np.linalg.norm(dense - p[:, None], axis=2).min(1)
    ours = np.linalg.norm(got - p, axis=1)
    assert (ours <= dense_best + 1e-12).all()
    assert (dense_best - ours).max() < 0.05  # the grid spacing bounds how far dense can lag


def test_closest_point_on_degenerate_triangles():
    rng = np.random.default_rng(2)
    p = rng.normal(scale=3, size=(300, 3))
    o, x = np.zeros(3), np.array([1.0, 0, 0])
    cases = {  # triangle -> the segment (or point) it really is
        "collinear, c between": ((o, 2 * x, x), (o, 2 * x)),
        "collinear, c beyond": ((o, x, 3 * x), (o, 3 * x)),
        "a == b": ((x, x, 2 * x + 1), (x, 2 * x + 1)),
        "all equal": ((x, x, x), (x, x)),
    }
    for name, (tri, (s0, s1)) in cases.items():
        tris = np.broadcast_to(np.array(tri, float), (len(p), 3, 3))
        d = s1 - s0
        t = np.clip((p - s0) @ d / max(d @ d, 1e-300), 0, 1)
        np.testing.assert_allclose(closest_point_on_triangles(p, tris), s0 + t[:, None] * d,
                                   rtol=0, atol=1e-12, err_msg=name)
    # A sliver of height 1e-10 is within 1e-10 of its longest edge: the answer may be off by that.
    tris = np.broadcast_to(np.array([o, 2 * x, x + [0, 1e-10, 0]]), (len(p), 3, 3))
    t = np.clip(p[:, 0] / 2, 0, 1)
    edge = np.linalg.norm(p - np.column_stack([2 * t, 0 * t, 0 * t]), axis=1)
    got = np.linalg.norm(p - closest_point_on_triangles(p, tris), axis=1)
    assert np.abs(got - edge).max() <= 2e-10


def test_point_to_surface_distance_equals_brute_force():
    rng = np.random.default_rng(3)
    v, f = wobbly_sphere(2)
    p = rng.normal(size=(400, 3)) * rng.choice([0.3, 1.0, 3.0], (400, 1))
    np.testing.assert_allclose(point_to_surface_distance(p, v, f), brute_distance(p, v, f), rtol=0, atol=1e-12)


def test_point_to_surface_distance_large_and_tiny_triangles():
    rng = np.random.default_rng(4)
    v, f = cad_like()
    p = np.concatenate([
        sample_surface(v[4:], f[2:] - 4, 300, seed=1) + rng.normal(0, 0.05, (300, 3)),  # over the patch
        np.column_stack([rng.uniform(55, 65, (300, 2)), rng.uniform(-0.2, 1.5, 300)]),  # around it
        rng.uniform(-150, 150, (200, 3)),  # anywhere
    ])
    want = brute_distance(p, v, f)
    np.testing.assert_allclose(point_to_surface_distance(p, v, f), want, rtol=0, atol=1e-12)
    # The test has teeth: the triangle of the nearest centroid is often not the nearest triangle.
    centre = v[f].mean(1)
    near = np.argmin(np.linalg.norm(p[:, None] - centre[None], axis=2), axis=1)
    naive = np.linalg.norm(p - closest_point_on_triangles(p, v[f[near]]), axis=1)
    assert (naive > want + 1e-3).sum() > 50


def test_point_to_surface_distance_duplicate_faces_and_far_points():
    # Every face twice (tied centroids across search rounds) and points far from a fine mesh
    # (each needs many rounds of candidate growth before it is certified).
    m = trimesh.creation.icosphere(3)
    v, f = m.vertices, np.concatenate([m.faces, m.faces[:, ::-1]])
    rng = np.random.default_rng(5)
    p = rng.normal(size=(150, 3)) * rng.choice([0.01, 1.0, 5.0, 40.0], (150, 1))
    np.testing.assert_allclose(point_to_surface_distance(p, v, f), brute_distance(p, v, f), rtol=0, atol=1e-12)


def test_point_to_surface_distance_slivers():
    # A cylinder of 256 sections: fans of needles on the caps, long thin strips on the side, which
    # the search cuts into slices; plus a flat obtuse sliver (a "cap" of height 1e-4).
    m = trimesh.creation.cylinder(radius=1, height=3, sections=256)
    v = np.concatenate([m.vertices, [[-2, -2, 0], [2, -2, 0], [0.3, -2, 1e-4]]])
    f = np.concatenate([m.faces, [[len(v) - 3, len(v) - 2, len(v) - 1]]])
    rng = np.random.default_rng(6)
    p = np.concatenate([sample_surface(v, f, 300, seed=2) + rng.normal(0, 0.01, (300, 3)),
                        rng.normal(0, 1.5, (100, 3))])
    np.testing.assert_allclose(point_to_surface_distance(p, v, f), brute_distance(p, v, f), rtol=0, atol=1e-12)


def test_many_zero_area_triangles_stay_whole_and_exact():
    # Thousands of collinear (zero-area) triangles among slivers: they have no height to slice
    # along; they used to be "thin" for ever, so the slicing budget loop ran until overflow.
    import warnings

    m = trimesh.creation.cylinder(radius=1, height=3, sections=256)
    n = 3000
    line = np.stack([np.linspace(-1, 1, 3 * n), np.full(3 * n, 2.0), np.zeros(3 * n)], 1)
    v = np.concatenate([m.vertices, line])
    f = np.concatenate([m.faces, len(m.vertices) + np.arange(3 * n).reshape(n, 3)])
    rng = np.random.default_rng(7)
    p = rng.normal(0, 1.5, (200, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = point_to_surface_distance(p, v, f)
    np.testing.assert_allclose(got, brute_distance(p, v, f), rtol=0, atol=1e-12)


def test_identical_meshes_read_exactly_zero():
    for v, f in (wobbly_sphere(3), cad_like()):
        out = surface_distance(v, f, v, f, samples=20_000)
        assert out["symmetric"] == 0.0 and out["symmetric_pct_diag"] == 0.0 and out["max_pct_diag"] == 0.0
        assert out["area_ratio"] == 1.0


def test_scaled_sphere_reads_its_offset_both_ways():
    m = trimesh.creation.icosphere(4)
    out = surface_distance(m.vertices, m.faces, 1.01 * m.vertices, m.faces, samples=20_000)
    # Face planes move out by 0.01 times their distance from the centre (0.998 .. 1).
    assert out["src_to_dst"] == pytest.approx(0.01, abs=2e-5)
    assert out["dst_to_src"] == pytest.approx(0.01, abs=2e-5)
    assert out["symmetric_pct_diag"] == pytest.approx(100 * 0.01 / (2 * np.sqrt(3)), rel=3e-3)
    assert out["area_ratio"] == pytest.approx(1.01**2, rel=1e-12)


def test_missing_half_shows_in_one_direction_only():
    m = trimesh.creation.icosphere(3)
    half = m.faces[m.vertices[m.faces].mean(1)[:, 2] < 0]
    out = surface_distance(m.vertices, m.faces, m.vertices, half, samples=20_000)
    assert out["dst_to_src"] == 0.0  # every dst sample lies on a src triangle
    assert out["src_to_dst"] > 0.2 > out["dst_to_src"]
    assert out["area_ratio"] == pytest.approx(0.5, abs=0.02)


def test_max_pct_diag_is_the_99th_percentile():
    # dst = the unit square plus a patch of 3 % of its area floating 1 above it: 2.9 % of the dst
    # samples lie at distance 1, the rest at 0, so the 99th percentile is 1 and the median 0.
    side = np.sqrt(0.03)
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    patch = np.array([[0.4, 0.4, 1], [0.4 + side, 0.4, 1], [0.4 + side, 0.4 + side, 1], [0.4, 0.4 + side, 1]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    out = surface_distance(v, f, np.concatenate([v, patch]), np.concatenate([f, f + 4]), samples=20_000)
    assert out["src_to_dst"] == 0.0
    assert out["dst_to_src"] == pytest.approx(0.03 / 1.03, abs=0.005)
    assert out["max_pct_diag"] == pytest.approx(100 / np.sqrt(2), rel=1e-9)
    assert out["area_ratio"] == pytest.approx(1.03, rel=1e-12)


def test_area_is_kept_by_subdivision():
    v, f = wobbly_sphere(2)
    fine = trimesh.Trimesh(v, f, process=False).subdivide()
    assert len(fine.faces) == 4 * len(f)
    assert surface_area(fine.vertices, fine.faces) / surface_area(v, f) == pytest.approx(1, abs=1e-9)
    assert surface_distance(v, f, fine.vertices, fine.faces, samples=1000)["area_ratio"] == pytest.approx(1, abs=1e-9)
    assert surface_area(v, f) == pytest.approx(trimesh.Trimesh(v, f, process=False).area, rel=1e-12)


def test_sample_surface_is_uniform_and_deterministic():
    # Left unit square in 2 triangles, right one in 200, plus zero-area faces far away.
    g = np.stack(np.meshgrid(np.linspace(1, 2, 11), np.linspace(0, 1, 11)), -1).reshape(-1, 2)
    i = np.arange(11 * 10).reshape(10, 11)[:, :10].ravel()
    right = np.concatenate([np.column_stack([i, i + 1, i + 12]), np.column_stack([i, i + 12, i + 11])])
    v = np.concatenate([[[0, 0], [1, 0], [1, 1], [0, 1]], g, [[100, 0], [200, 0], [300, 0]]])
    v = np.column_stack([v, np.zeros(len(v))])
    z = len(v) - 3
    f = np.concatenate([[[0, 1, 2], [0, 2, 3]], right + 4, [[z, z + 1, z + 2], [z, z, z + 1]]])
    pts = sample_surface(v, f, 100_000, seed=7)
    assert pts.shape == (100_000, 3) and pts.dtype == np.float64
    assert np.mean(pts[:, 0] < 1) == pytest.approx(0.5, abs=0.01)
    assert pts[:, 0].max() <= 2 and (pts[:, 2] == 0).all()
    assert point_to_surface_distance(pts[:2000], v, f).max() == 0.0
    np.testing.assert_array_equal(pts, sample_surface(v, f, 100_000, seed=7))
    assert not np.array_equal(pts, sample_surface(v, f, 100_000, seed=8))
    # Within one triangle each corner's half-size sub-triangle holds a quarter of the samples
    # (without the sqrt trick, the one at vertex a would hold half).
    one = sample_surface(v, f[:1], 100_000, seed=9)  # the triangle 0 <= y <= x <= 1
    x, y = one[:, 0], one[:, 1]
    for corner, inside in (("(0, 0)", x < 0.5), ("(1, 0)", x - y > 0.5), ("(1, 1)", y > 0.5)):
        assert inside.mean() == pytest.approx(0.25, abs=0.01), corner


def test_bad_input_is_named():
    v, f = wobbly_sphere(1)
    with pytest.raises(ValueError, match=r"faces index vertices 0\.\.999"):
        surface_area(v, np.vstack([f, [0, 1, 999]]))
    with pytest.raises(ValueError, match=r"shape \(5, 2\)"):
        point_to_surface_distance(np.zeros((5, 2)), v, f)
    with pytest.raises(ValueError, match="zero area"):
        sample_surface(np.zeros((3, 3)), np.array([[0, 1, 2]]), 10)


@pytest.mark.slow
def test_speed_100k_points_against_100k_triangles():
    m = trimesh.creation.icosphere(6)  # 81,920 triangles
    p = sample_surface(1.001 * m.vertices, m.faces, 100_000)
    start = time.perf_counter()
    point_to_surface_distance(p, m.vertices, m.faces)
    assert time.perf_counter() - start < 2.0
