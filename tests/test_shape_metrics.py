"""gimdiff_cli.shape_metrics on small cases whose answers are known by construction."""

from __future__ import annotations

import numpy as np
import pytest

from gimdiff_cli import shape_metrics as sm


def grid(n: int = 5, size: float = 1.0, fold_deg: float = 0.0):
    """An n x n vertex grid in the XZ plane (2 (n-1)^2 triangles, consistent winding), the half
    x > size/2 turned about the line x = size/2 by `fold_deg` degrees."""
    u = np.linspace(0, size, n)
    x, z = np.meshgrid(u, u, indexing="ij")
    v = np.stack([x, np.zeros_like(x), z], -1).reshape(-1, 3)
    a = np.radians(fold_deg)
    right = v[:, 0] > size / 2
    dx = v[right, 0] - size / 2
    v[right, 0], v[right, 1] = size / 2 + dx * np.cos(a), dx * np.sin(a)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    p = (i * n + j).reshape(-1)
    faces = np.concatenate([np.stack([p, p + 1, p + n], 1), np.stack([p + 1, p + n + 1, p + n], 1)])
    return v, faces


def cloud(seed: int, n: int = 256, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, 3)) * 0.1 + np.asarray(centre)


def test_chamfer_zero_on_itself_and_symmetric():
    x, y = cloud(0), cloud(1, 300)
    assert sm.chamfer(x, x) == 0.0
    assert sm.chamfer(x, y) == pytest.approx(sm.chamfer(y, x), rel=1e-12)
    assert sm.chamfer(x, y) > 0


def test_chamfer_uses_squared_distances_summed_over_both_directions():
    x = np.zeros((1, 3))
    y = np.array([[0.0, 0.0, 2.0]])
    assert sm.chamfer(x, y) == pytest.approx(8.0)  # 2^2 one way + 2^2 the other


def test_identical_sets_cover_everything_at_zero_distance_and_read_as_memorised():
    s = [cloud(k) for k in range(5)]
    r = [c.copy() for c in s]
    out = sm.set_metrics(s, r)
    assert out["COV"] == 1.0
    assert out["MMD"] == 0.0
    # Each copy's nearest other shape is its twin from the other set: the classifier is always
    # wrong (0 %), the signature of a model that memorises its references.
    assert out["1-NNA"] == 0.0


def test_set_metrics_takes_the_references_matrix_once_computed():
    s, r = [cloud(k) for k in range(4)], [cloud(10 + k, centre=(0.05, 0.0, 0.0)) for k in range(5)]
    d_rr = sm.chamfer_matrix(r)
    assert sm.set_metrics(s, r, d_rr) == sm.set_metrics(s, r)
    # and it is the one used: references made far from each other read as a collapsed sample set
    far = sm.set_metrics(s, r, d_rr + 1e3 * (1 - np.eye(5)))
    assert far["spread"] < 1e-2 * sm.set_metrics(s, r)["spread"]


def test_far_apart_sets_are_told_apart():
    s = [cloud(k) for k in range(4)]
    r = [cloud(10 + k, centre=(5.0, 0.0, 0.0)) for k in range(4)]
    out = sm.set_metrics(s, r)
    assert out["1-NNA"] == 1.0
    assert out["MMD"] > 20  # about 2 * 5^2


def test_one_nna_half_by_construction():
    # Single points on a line: s0=0, s1=1, r0=1.6, r1=2.8. Nearest others: s0->s1 (right),
    # s1->r0 (wrong), r0->s1 (wrong), r1->r0 (right): 50 %.
    s, r = np.array([0.0, 1.0]), np.array([1.6, 2.8])
    d = lambda a, b: np.abs(a[:, None] - b[None, :])
    assert sm.one_nna(d(s, s), d(r, r), d(s, r)) == 0.5


def test_one_nna_near_half_for_two_draws_of_one_distribution():
    rng = np.random.default_rng(0)
    s, r = rng.normal(size=(300, 2)), rng.normal(size=(300, 2))
    d = lambda a, b: np.linalg.norm(a[:, None] - b[None], axis=-1)
    assert 0.4 < sm.one_nna(d(s, s), d(r, r), d(s, r)) < 0.6


def test_coverage_counts_distinct_nearest_references():
    d_sr = np.array([[0.1, 5.0, 5.0], [0.2, 5.0, 5.0], [5.0, 5.0, 0.3]])
    assert sm.coverage(d_sr) == pytest.approx(2 / 3)
    assert sm.mmd(d_sr) == pytest.approx((0.1 + 5.0 + 0.3) / 3)


def test_spread_tells_collapse_from_variety():
    # Points on a line: references spaced 1 apart; samples of the same layout score 1, samples
    # squeezed to a tenth of the spacing 0.1 (a model that makes one shape a category).
    d = lambda a: np.abs(a[:, None] - a[None, :])
    r = np.arange(5.0)
    assert sm.spread(d(r + 7.0), d(r)) == pytest.approx(1.0)
    assert sm.spread(d(0.1 * r), d(r)) == pytest.approx(0.1)
    with pytest.raises(ValueError):
        sm.spread(d(np.zeros(1)), d(r))


def test_set_metrics_spread_of_clouds():
    r = [cloud(k, centre=(k, 0.0, 0.0)) for k in range(4)]
    same = sm.set_metrics([c + 0.01 for c in r], r)["spread"]
    collapsed = sm.set_metrics([cloud(20 + k, centre=(1.5, 0.0, 0.0)) for k in range(4)], r)["spread"]
    assert same == pytest.approx(1.0, rel=0.05)
    assert collapsed < 0.1
    assert np.isnan(sm.set_metrics(r[:1], r)["spread"])


def test_sampling_is_area_proportional():
    # Two separate squares, areas 1 and 9: a tenth of the points on the small one.
    v1, f1 = grid(2, 1.0)
    v2, f2 = grid(2, 3.0)
    v = np.concatenate([v1, v2 + [10.0, 0, 0]])
    f = np.concatenate([f1, f2 + len(v1)])
    p = sm.sample_surface(v, f, 20000, seed=0)
    small = np.mean(p[:, 0] < 5)
    assert small == pytest.approx(0.1, abs=0.01)
    assert np.all(p[:, 1] == 0)
    assert np.array_equal(p, sm.sample_surface(v, f, 20000, seed=0))  # seeded


def test_normalise_points_unit_box():
    p = sm.normalise_points(np.array([[1.0, 2.0, 3.0], [5.0, 4.0, 3.5]]))
    assert np.allclose(p.max(0) + p.min(0), 0)
    assert (p.max(0) - p.min(0)).max() == pytest.approx(1.0)


def test_speck_share_of_a_tiny_separate_piece():
    big_v, big_f = grid(5, 1.0)  # area 1
    tiny_v, tiny_f = grid(2, 0.05)  # area 0.0025: a speck (< 1 %)
    v = np.concatenate([big_v, tiny_v + [0, 0.5, 0]])
    f = np.concatenate([big_f, tiny_f + len(big_v)])
    assert sm.speck_share(v, f) == pytest.approx(0.0025 / 1.0025)
    assert sm.speck_share(big_v, big_f) == 0.0


def test_speck_share_joins_pieces_through_welded_vertices():
    # One square cut into two parts whose shared edge has duplicated vertices: one piece.
    v, f = grid(5, 1.0)
    small = f[:2]  # two triangles of 1/32 each, given their own copies of their vertices
    v2 = np.concatenate([v, v[small.reshape(-1)]])
    f2 = np.concatenate([f[2:], len(v) + np.arange(6).reshape(2, 3)])
    assert sm.speck_share(v2, f2, threshold=0.5) == 0.0
    moved = v2.copy()
    moved[len(v):] += [0, 0.5, 0]  # now they are apart: their area share is 2/32
    assert sm.speck_share(moved, f2, threshold=0.5) == pytest.approx(1 / 16)


def test_detached_share_sees_gaps_in_space_not_mesh_pieces():
    # A pole under a shade, both sampled by area: touching, one piece; lifted 0.2 apart, the pole
    # (its share of the points) is detached. Two touching charts count as one piece.
    shade_v, shade_f = grid(9, 1.0)  # area 1, in y = 0
    pole_v, pole_f = grid(2, 0.3)  # area 0.09 in the XZ plane, turned upright below the shade
    pole_v = pole_v[:, [0, 2, 1]] * [1, -1, 1] + [0.45, 0, 0.45]
    f = np.concatenate([shade_f, pole_f + len(shade_v)])
    touching = sm.sample_surface(np.concatenate([shade_v, pole_v]), f, 4096, seed=1)
    lifted = sm.sample_surface(np.concatenate([shade_v, pole_v - [0, 0.2, 0]]), f, 4096, seed=1)
    on_pole = np.mean(lifted[:, 1] < -0.1)
    assert sm.detached_share(touching) == 0.0
    # (a few pole points on its edges fall in stray clusters under min_piece: not counted)
    assert on_pole > 0.05 and sm.detached_share(lifted) == pytest.approx(on_pole, rel=0.1)
    # pieces under min_piece of the points do not count; nor does the density of the sampling
    assert sm.detached_share(lifted, min_piece=0.5) == 0.0
    sparse = sm.sample_surface(np.concatenate([shade_v, pole_v - [0, 0.2, 0]]), f, 1024, seed=2)
    assert sm.detached_share(sparse) == pytest.approx(np.mean(sparse[:, 1] < -0.1), rel=0.1)
    with pytest.raises(ValueError, match="at least 2 points"):
        sm.detached_share(np.zeros((1, 3)))


def test_face_angle_flat_and_folded():
    v, f = grid(5, 1.0)
    assert sm.mean_face_angle(v, f) == pytest.approx(0.0, abs=1e-6)
    v, f = grid(5, 1.0, fold_deg=90.0)
    # 4 x 4 cells: 16 diagonal edges + 24 interior grid edges = 40 edges, of which the 4 along the fold are at 90 deg.
    assert sm.mean_face_angle(v, f) == pytest.approx(90.0 * 4 / 40)
    # Edges between parts do not count: make the two halves separate parts.
    part = (v[f].mean(1)[:, 1] > 1e-9).astype(int)  # the turned half rises in y
    assert sm.mean_face_angle(v, f, part) == pytest.approx(0.0, abs=1e-6)


def test_long_face_share():
    v, f = grid(5, 1.0)  # edges 0.25 and diagonals 0.35: all long at 0.1
    assert sm.long_face_share(v, f) == 1.0
    v, f = grid(21, 1.0)  # edges 0.05, diagonals 0.07: none
    assert sm.long_face_share(v, f) == 0.0
    v[-1] += [0.5, 0, 0]  # stretch the corner vertex out: its triangle(s) are long
    a = sm.face_areas(v, f)
    long = (f == len(v) - 1).any(1)
    assert sm.long_face_share(v, f) == pytest.approx(a[long].sum() / a.sum())


def test_mask_components_and_iou_and_spacing():
    from gimdiff_cli.mesh.parts import label_mask_components

    m = np.zeros((6, 6), bool)
    m[0:2, 0:2] = True
    m[2, 2] = True  # touches only diagonally: its own component
    m[4:, 4:] = True
    assert sm.mask_components(m) == 3 == label_mask_components(m).max() + 1
    assert sm.mask_iou(m, m) == 1.0
    other = np.zeros_like(m)
    other[0:2, 0:2] = True
    assert sm.mask_iou(m, other) == pytest.approx(4 / 9)
    i, j = np.mgrid[0:6, 0:6]
    xyz = np.stack([i * 0.5, j * 0.5, np.zeros_like(i)], -1).astype(float)
    assert sm.neighbour_spacing(xyz, np.ones((6, 6), bool), np.zeros((6, 6), int)) == pytest.approx(0.5)


def test_pixel_areas_are_the_surface_each_pixel_stands_for():
    """eval_default names an object's colour by surface area: a stretched chart's pixels weigh
    more, differences never cross into another chart, and a plane's pixels sum to its area."""
    h, w = 10, 12
    u, v = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    xyz = np.stack([u * 0.1, v * 0.3, np.zeros_like(u, float)], -1).astype(np.float32)  # 0.1 x 0.3 cells
    chart = np.where(v < 6, 0, 1)
    xyz[chart == 1, 2] = 5.0  # chart 1 lies far away: a jump the derivative must not see
    mask = np.ones((h, w), bool)
    mask[0, 0] = False
    area = sm.pixel_areas(xyz, mask, chart)
    assert area[0, 0] == 0.0
    assert np.allclose(area[mask], 0.03)  # one-sided at borders, central inside: exact on a plane
    xyz[..., 1] = np.where(chart == 1, v * 0.6, v * 0.3)  # chart 1 stretched twice as far along v
    area = sm.pixel_areas(xyz, mask, chart)
    assert np.allclose(area[chart == 1], 0.06) and np.allclose(area[mask & (chart == 0)], 0.03)
    lone = np.zeros((h, w), bool)
    lone[4, 4] = True
    assert sm.pixel_areas(xyz, lone, chart).sum() == 0.0  # no neighbour on its chart: no area
