"""Rasterisation invariants: every centre of a tiled region held exactly once (top-left rule, exact
edge functions), barycentrics that reproduce the centre, clipping, overlap reporting, and chart
growth by boundary rings that sample the chart's closest points."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy import ndimage

from gimdiff_cli.convert import raster as raster_mod
from gimdiff_cli.convert.raster import Raster, extend_boundary, rasterize_triangles


def centres(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates (x, y), each (H, W)."""
    i, j = np.mgrid[0:h, 0:w]
    return j + 0.5, i + 0.5


def signed_area2(tri: np.ndarray) -> np.ndarray:
    """(F,) twice the signed area of (F, 3, 2) triangles."""
    d1, d2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    return d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]


def grid_mesh(x0: float, y0: float, cell: float, n: int, rng: np.random.Generator | None = None,
              jitter: float = 0.0, quantum: float = 0.0) -> np.ndarray:
    """(2 n^2, 3, 2) triangles of an n x n grid of square cells from (x0, y0), outline fixed.

    Interior vertices move by up to `jitter` cells (rounded to multiples of `quantum` px when
    given, so that many land on pixel centres); each cell takes a random diagonal and each triangle
    a random winding when `rng` is given."""
    g = np.arange(n + 1) * cell
    vx, vy = np.meshgrid(x0 + g, y0 + g)
    v = np.stack([vx, vy], -1)
    if rng is not None and jitter:
        move = rng.uniform(-jitter, jitter, v.shape) * cell
        move[[0, -1]] = 0
        move[:, [0, -1]] = 0
        v = v + move
        if quantum:
            v[1:-1, 1:-1] = np.round((v[1:-1, 1:-1] - 0.5) / quantum) * quantum + 0.5
    a, b = v[:-1, :-1].reshape(-1, 2), v[:-1, 1:].reshape(-1, 2)
    c, d = v[1:, :-1].reshape(-1, 2), v[1:, 1:].reshape(-1, 2)
    split = rng.random(len(a)) < 0.5 if rng is not None else np.zeros(len(a), bool)
    t1 = np.where(split[:, None, None], np.stack([a, b, c], 1), np.stack([a, b, d], 1))
    t2 = np.where(split[:, None, None], np.stack([b, d, c], 1), np.stack([a, d, c], 1))
    tri = np.concatenate([t1, t2])
    if rng is not None:
        flip = rng.random(len(tri)) < 0.5
        tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


def test_square_split_along_diagonal_holds_each_centre_once():
    # Corners on pixel centres, so both diagonals pass through centres.
    p0, p1 = 2.5, 12.5
    q = {"a": (p0, p0), "b": (p1, p0), "c": (p1, p1), "d": (p0, p1)}
    x, y = centres(16, 16)
    want = (x >= p0) & (x < p1) & (y >= p0) & (y < p1)  # top-left: left and top edges are kept
    for halves in (("abc", "acd"), ("abd", "bcd"), ("cba", "adc")):
        tri = np.array([[q[k] for k in half] for half in halves], float)
        r = rasterize_triangles(tri, 16, 16)
        assert r.coverage.max() == 1
        np.testing.assert_array_equal(r.face >= 0, want)
        assert (r.coverage == 1).sum() == (p1 - p0) ** 2  # the area, exactly


def test_large_triangle_pixel_count_matches_area():
    tri = np.array([[[3.17, 5.91], [480.33, 40.2], [120.7, 501.05]]])
    r = rasterize_triangles(tri, 512, 512)
    area = abs(signed_area2(tri)[0]) / 2
    perimeter = np.linalg.norm(tri[0] - np.roll(tri[0], 1, axis=0), axis=1).sum()
    assert abs(int((r.face == 0).sum()) - area) <= perimeter
    assert r.coverage.max() == 1


def test_matches_a_brute_force_inside_test_away_from_ties():
    rng = np.random.default_rng(5)
    tri = rng.uniform(-10, 50, (60, 3, 2))
    x, y = centres(40, 44)
    p = np.stack([x, y], -1)[None, :, :, None]  # (1, H, W, 1, 2)
    a, b = tri[:, None, None], np.roll(tri, -1, axis=1)[:, None, None]  # (F, 1, 1, 3, 2)
    edge = (b - a)[..., 0] * (p - a)[..., 1] - (b - a)[..., 1] * (p - a)[..., 0]  # (F, H, W, 3)
    assert np.abs(edge).min() > 1e-6  # no centre on an edge: the fill rule plays no part
    inside = (edge > 0).all(-1) | (edge < 0).all(-1)
    r = rasterize_triangles(tri, 40, 44)
    np.testing.assert_array_equal(r.coverage, inside.sum(0))
    np.testing.assert_array_equal(r.face, np.where(inside.any(0), np.argmax(inside, 0), -1))


def test_empty_input_gives_an_empty_raster():
    r = rasterize_triangles(np.zeros((0, 3, 2)), 5, 7)
    assert r.face.shape == (5, 7) and (r.face == -1).all() and r.bary.shape == (5, 7, 3)
    assert r.face.dtype == np.int32 and r.bary.dtype == np.float32 and r.coverage.dtype == np.uint8
    same = extend_boundary(r, np.zeros((0, 3, 2)), np.zeros(0, int))
    assert (same.face == -1).all()


def test_barycentrics_reproduce_the_pixel_centre():
    rng = np.random.default_rng(1)
    tri = rng.uniform(-4, 36, (40, 3, 2))
    for k in range(len(tri)):  # one triangle at a time, so that overlaps do not hide any
        r = rasterize_triangles(tri[k:k + 1], 32, 32)
        ii, jj = np.nonzero(r.face == 0)
        b = r.bary[ii, jj].astype(np.float64)
        assert (b >= 0).all()
        np.testing.assert_allclose(b.sum(1), 1, atol=1e-6)
        np.testing.assert_allclose(b @ tri[k], np.stack([jj + 0.5, ii + 0.5], 1), atol=1e-5)
        assert (r.bary[r.face < 0] == 0).all()


def test_winding_does_not_change_the_result():
    rng = np.random.default_rng(2)
    tri = rng.uniform(0, 48, (30, 3, 2))
    ccw = np.where((signed_area2(tri) > 0)[:, None, None], tri, tri[:, [0, 2, 1]])
    cw = ccw[:, [0, 2, 1]]
    a, b = rasterize_triangles(ccw, 48, 48), rasterize_triangles(cw, 48, 48)
    assert (a.face >= 0).sum() > 500
    np.testing.assert_array_equal(a.face, b.face)
    np.testing.assert_array_equal(a.coverage, b.coverage)
    np.testing.assert_allclose(a.bary, b.bary[..., [0, 2, 1]], atol=1e-7)


def test_overlap_is_reported_on_the_intersection_only():
    tri = np.array([[[2.0, 3.0], [30.0, 5.0], [10.0, 28.0]], [[28.5, 27.5], [4.5, 12.5], [31.0, 2.0]]])
    both = rasterize_triangles(tri, 32, 32)
    one, two = rasterize_triangles(tri[:1], 32, 32), rasterize_triangles(tri[1:], 32, 32)
    inter = (one.face >= 0) & (two.face >= 0)
    assert inter.sum() > 20
    np.testing.assert_array_equal(both.coverage, (one.face >= 0).astype(int) + (two.face >= 0))
    assert (both.face[inter] == 0).all()  # the lowest index wins
    np.testing.assert_array_equal(both.bary[inter], one.bary[inter])
    assert (both.face[(two.face >= 0) & ~inter] == 1).all()


def test_fan_around_a_vertex_on_a_pixel_centre_holds_it_once():
    centre = np.array([16.5, 16.5])
    # Spokes along the axes and the diagonals run through centres, so many ties meet there.
    angles = np.deg2rad([0, 37, 45, 90, 133, 180, 225, 251, 270, 315])
    rim = centre + 12 * np.stack([np.cos(angles), np.sin(angles)], 1)
    tri = np.stack([np.broadcast_to(centre, rim.shape), rim, np.roll(rim, -1, 0)], 1)
    tri[::3] = tri[::3][:, [0, 2, 1]]  # mixed windings
    r = rasterize_triangles(tri, 33, 33)
    assert r.coverage[16, 16] == 1
    assert r.coverage.max() == 1
    # Every centre well inside the rim polygon is held (no hole at or around the shared vertex).
    x, y = centres(33, 33)
    assert (r.coverage[np.hypot(x - 16.5, y - 16.5) < 12 * np.cos(np.pi / 4) - 0.01] == 1).all()


def test_degenerate_triangles_cover_nothing():
    tri = np.array([
        [[1.5, 1.5], [10.5, 10.5], [20.5, 20.5]],  # collinear through centres
        [[3.0, 7.0], [3.0, 7.0], [15.0, 2.0]],  # repeated corner
        [[5.5, 5.5], [5.5, 5.5], [5.5, 5.5]],  # a point on a centre
        [[2.5, 9.5], [30.5, 9.5], [12.5, 9.5]],  # flat along a row of centres
    ])
    r = rasterize_triangles(tri, 32, 32)
    assert (r.face == -1).all() and (r.coverage == 0).all() and (r.bary == 0).all()


def test_triangles_outside_the_image_are_clipped():
    tri = np.array([[[-20.25, -7.5], [30.125, 10.0], [4.0, 41.0625]]])  # dyadic: exact at any snap
    small = rasterize_triangles(tri, 24, 24)
    big = rasterize_triangles(tri + 32, 96, 96)
    np.testing.assert_array_equal(small.face, big.face[32:56, 32:56])
    np.testing.assert_array_equal(small.coverage, big.coverage[32:56, 32:56])
    np.testing.assert_allclose(small.bary, big.bary[32:56, 32:56], atol=1e-6)
    outside = np.array([[[-50.0, 3], [-10, 3], [-30, 20]], [[3, 40], [9, 41], [5, 60]]])
    away = rasterize_triangles(outside, 24, 24)
    assert (away.face == -1).all()
    whole = rasterize_triangles(np.array([[[-1e4, -1e4], [3e4, -1e4], [-1e4, 3e4]]]), 40, 50)
    assert whole.face.shape == (40, 50) and (whole.face == 0).all() and (whole.coverage == 1).all()


@pytest.mark.parametrize("seed", range(6))
def test_random_grids_tile_without_overlap_or_hole(seed):
    rng = np.random.default_rng(seed)
    n, cell, x0, y0 = 12, 3.5, 4.5, 6.5  # outline corners on centres
    # Odd seeds put interior vertices on the half-pixel lattice (many on centres, many ties).
    # Jitter stays below what could fold a triangle: a corner and its opposite edge each move
    # less than half the 2.47 px between them.
    quantum = 0.5 if seed % 2 else 0.0
    tri = grid_mesh(x0, y0, cell, n, rng, jitter=0.15 if quantum else 0.2, quantum=quantum)
    ref = grid_mesh(x0, y0, cell, n)
    area = np.abs(signed_area2(tri))
    assert area.min() > 0 and np.isclose(area.sum(), np.abs(signed_area2(ref)).sum())  # no folds
    r = rasterize_triangles(tri, 56, 52)
    assert r.coverage.max() == 1
    x, y = centres(56, 52)
    x1, y1 = x0 + n * cell, y0 + n * cell
    np.testing.assert_array_equal(r.face >= 0, (x >= x0) & (x < x1) & (y >= y0) & (y < y1))


def test_chunking_does_not_change_the_result(monkeypatch):
    rng = np.random.default_rng(7)
    tri = np.concatenate([grid_mesh(1.3, 2.1, 2.7, 10, rng, jitter=0.3), rng.uniform(0, 40, (5, 3, 2))])
    want = rasterize_triangles(tri, 40, 36)
    monkeypatch.setattr(raster_mod, "_MAX_ROWS", 7)
    monkeypatch.setattr(raster_mod, "_MAX_HITS", 5)
    got = rasterize_triangles(tri, 40, 36)
    assert want.coverage.max() > 1  # the random triangles overlap the grid
    for name in ("face", "bary", "coverage"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))


def test_bad_input_names_the_value():
    with pytest.raises(ValueError, match=r"\(4, 3\)"):
        rasterize_triangles(np.zeros((4, 3)), 8, 8)
    with pytest.raises(ValueError, match="face 1"):
        rasterize_triangles(np.array([[[0, 0], [1, 0], [0, 1]], [[0, 0], [np.nan, 0], [0, 1]]]), 8, 8)
    with pytest.raises(ValueError, match="1e\\+09"):
        rasterize_triangles(np.array([[[0.0, 0.0], [1e9, 0.0], [0.0, 1e9]]]), 8, 8)
    r = rasterize_triangles(np.zeros((1, 3, 2)), 8, 8)
    with pytest.raises(ValueError, match=r"\(2,\)"):
        extend_boundary(r, np.zeros((1, 3, 2)), np.zeros(2, int))
    with pytest.raises(ValueError, match="float64"):
        extend_boundary(r, np.zeros((1, 3, 2)), np.zeros(1))


def square(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """(2, 3, 2) triangles of an axis-aligned rectangle, one counter-clockwise, one clockwise."""
    return np.array([[[x0, y0], [x1, y0], [x1, y1]], [[x0, y0], [x0, y1], [x1, y1]]])


def check_ring(before: Raster, after: Raster) -> np.ndarray:
    """Assert the shared invariants of grown pixels; returns their mask."""
    new = (after.face >= 0) & (before.face < 0)
    np.testing.assert_array_equal(after.face[before.face >= 0], before.face[before.face >= 0])
    np.testing.assert_array_equal(after.bary[before.face >= 0], before.bary[before.face >= 0])
    assert (after.coverage[new] == 1).all()
    b = after.bary[new].astype(np.float64)
    assert (b >= 0).all()
    np.testing.assert_allclose(b.sum(1), 1, atol=1e-6)
    assert (b.min(1) == 0).all()  # the sampled point lies on the triangle's boundary
    return new


@pytest.mark.parametrize("rings", [1, 2, 3])
def test_extend_boundary_adds_exact_rings_sampling_the_closest_point(rings):
    tri = np.concatenate([square(4.2, 5.7, 17.9, 14.3),
                          np.array([[[24.0, 4.0], [36.3, 9.1], [27.2, 20.8]]])])
    chart = np.array([0, 0, 1])
    r = rasterize_triangles(tri, 32, 44)
    grown = extend_boundary(r, tri, chart, rings=rings)
    new = check_ring(r, grown)
    ring = ndimage.binary_dilation(r.face >= 0, np.ones((3, 3), bool), iterations=rings)
    np.testing.assert_array_equal(grown.face >= 0, ring)
    ii, jj = np.nonzero(new)
    f = grown.face[ii, jj]
    assert (chart[f] == np.where(jj < 21, 0, 1)).all()  # each ring stays with its chart
    point = np.einsum("nk,nkd->nd", grown.bary[ii, jj].astype(np.float64), tri[f])
    centre = np.stack([jj + 0.5, ii + 0.5], 1)
    # Square chart: the closest point is the centre clamped to the rectangle.
    sq = chart[f] == 0
    clamp = np.clip(centre[sq], [4.2, 5.7], [17.9, 14.3])
    np.testing.assert_allclose(point[sq], clamp, atol=1e-5)
    # Triangle chart: no point of its boundary (densely sampled) is closer than the chosen one.
    s = np.linspace(0, 1, 4001)[:, None]
    corners = tri[2]
    boundary = np.concatenate([corners[m] + s * (corners[(m + 1) % 3] - corners[m]) for m in range(3)])
    best = np.sqrt(((centre[~sq, None] - boundary[None]) ** 2).sum(-1)).min(1)
    # (2e-5 px: the barycentrics are float32.)
    assert (np.linalg.norm(point[~sq] - centre[~sq], axis=1) <= best + 2e-5).all()


def test_extend_boundary_keeps_charts_apart():
    # Charts hold columns 2..9 and 11..18: one free column (centre x = 10.5) between them.
    tri = np.concatenate([square(2.0, 2.0, 10.0, 10.0), square(11.0, 2.0, 19.0, 10.0)])
    r = rasterize_triangles(tri, 14, 22)
    assert (r.face[:, 10] == -1).all()
    tie = extend_boundary(r, tri, np.array([5, 5, 3, 3]))  # equally near: chart 3 (faces 2, 3)
    check_ring(r, tie)
    assert np.isin(tie.face[1:11, 10], [2, 3]).all()
    np.testing.assert_array_equal(tie.face >= 0, ndimage.binary_dilation(r.face >= 0, np.ones((3, 3))))
    again = extend_boundary(r, tri, np.array([5, 5, 3, 3]))
    np.testing.assert_array_equal(again.face, tie.face)  # deterministic
    # Chart 1 moved 0.2 px further away: the gap column goes to the nearer chart 0 despite its id.
    tri_far = np.concatenate([square(2.0, 2.0, 10.0, 10.0), square(11.2, 2.0, 19.0, 10.0)])
    far = extend_boundary(rasterize_triangles(tri_far, 14, 22), tri_far, np.array([1, 1, 0, 0]))
    assert np.isin(far.face[1:11, 10], [0, 1]).all()


def test_extend_boundary_samples_the_whole_outline_not_just_the_neighbours_triangles():
    # Chart 0 is a rectangle x in [2, 10.3] made of a body up to 9.8 and a sliver beyond it that
    # holds no pixel centre (centres lie at 9.5 and 10.5). The ring column at x = 10.5 has only
    # body triangles among its neighbours, but its closest point is on the sliver's far edge:
    # a ring sampling x = 9.8 would cut 0.5 px off the chart. Chart 1, a lone sliver at
    # x in [10.6, 10.9], is nearer still but has no covered neighbour: it must not win.
    tri = np.concatenate([square(2.0, 2.0, 9.8, 10.0), square(9.8, 2.0, 10.3, 10.0),
                          square(10.6, 2.0, 10.9, 10.0)])
    chart = np.array([0, 0, 0, 0, 1, 1])
    r = rasterize_triangles(tri, 14, 14)
    assert np.isin(r.face[r.face >= 0], [0, 1]).all(), "the slivers hold no centre"
    grown = extend_boundary(r, tri, chart)
    new = check_ring(r, grown)
    np.testing.assert_array_equal(new, ndimage.binary_dilation(r.face >= 0, np.ones((3, 3))) & (r.face < 0))
    ii, jj = np.nonzero(new)
    f = grown.face[ii, jj]
    assert (chart[f] == 0).all()
    point = np.einsum("nk,nkd->nd", grown.bary[ii, jj].astype(np.float64), tri[f])
    centre = np.stack([jj + 0.5, ii + 0.5], 1)
    np.testing.assert_allclose(point, np.clip(centre, [2.0, 2.0], [10.3, 10.0]), atol=1e-5)
    assert np.isin(f[jj == 10], [2, 3]).all(), "the far column samples the sliver"


def test_extend_boundary_zero_rings_is_identity():
    tri = square(2.0, 2.0, 9.0, 7.0)
    r = rasterize_triangles(tri, 10, 12)
    same = extend_boundary(r, tri, np.zeros(2, int), rings=0)
    for name in ("face", "bary", "coverage"):
        np.testing.assert_array_equal(getattr(same, name), getattr(r, name))


def atlas(
    n_triangles: int, size: int, fill: float = 0.6, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """A UV-atlas-like layout: 8 x 8 jittered grid charts covering `fill` of a size^2 image."""
    rng = np.random.default_rng(seed)
    slot = size / 8
    n = int(round(np.sqrt(n_triangles / 128)))
    charts = [grid_mesh(cj * slot + 1.5, ci * slot + 1.5, slot * np.sqrt(fill) / n, n, rng, jitter=0.2)
              for ci in range(8) for cj in range(8)]
    return np.concatenate(charts), np.repeat(np.arange(64), 2 * n * n)


if __name__ == "__main__":  # timing: PYTHONPATH=. python tests/test_convert_raster.py
    tri, chart = atlas(100_000, 768)
    r = rasterize_triangles(tri, 768, 768)
    times = []
    for _ in range(7):
        t0 = time.perf_counter()
        r = rasterize_triangles(tri, 768, 768)
        times.append(time.perf_counter() - t0)
    print(f"rasterize_triangles: {len(tri)} triangles, {(r.face >= 0).mean():.1%} of 768^2 "
          f"covered: best {min(times) * 1e3:.0f} ms, median {np.median(times) * 1e3:.0f} ms")
    t0 = time.perf_counter()
    extend_boundary(r, tri, chart, rings=1)
    print(f"extend_boundary (1 ring): {(time.perf_counter() - t0) * 1e3:.0f} ms")
    whole = np.array([[[-1e4, -1e4], [3e4, -1e4], [-1e4, 3e4]]])
    rasterize_triangles(whole, 2048, 2048)
    t0 = time.perf_counter()
    rasterize_triangles(whole, 2048, 2048)
    print(f"one triangle over all of 2048^2: {(time.perf_counter() - t0) * 1e3:.0f} ms")
