"""Chart packing: box rule, separation, scale, turns, the minimum-area rotation, and shape-aware
packing checked on the real raster."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import SHARED_MESHES
from scipy import ndimage

from gimdiff_cli.convert.pack import Packing, min_area_rotation, pack_charts, rotate
from gimdiff_cli.convert.raster import extend_boundary, rasterize_triangles


def random_charts(num: int, seed: int, max_aspect: float = 4.0) -> np.ndarray:
    """(num, 2) sizes: areas uniform in [0.5, 2], aspect ratios in [1, max_aspect], either way up."""
    rng = np.random.default_rng(seed)
    aspect, area = rng.uniform(1, max_aspect, num), rng.uniform(0.5, 2, num)
    long, short = np.sqrt(area * aspect), np.sqrt(area / aspect)
    upright = rng.random(num) < 0.5
    return np.stack([np.where(upright, short, long), np.where(upright, long, short)], axis=1)


def check_packing(p: Packing, sizes: np.ndarray, resolution: int, gap: int, margin: int) -> None:
    """Every invariant of the box rule, for any packing."""
    k = len(sizes)
    assert p.offsets.shape == (k, 2) and p.turned.shape == (k,) and p.boxes.shape == (k, 4)
    x0, y0, x1, y1 = p.boxes.T
    assert (x0 >= 0).all() and (y0 >= 0).all() and (x1 <= resolution).all() and (y1 <= resolution).all()
    # Box sides follow ceil(extent * s) + 1 + 2 margin, (w, h) swapped for turned charts.
    wh = np.where(p.turned[:, None], sizes[:, ::-1], sizes)
    np.testing.assert_array_equal(p.boxes[:, 2:] - p.boxes[:, :2], np.ceil(wh * p.scale) + 1 + 2 * margin)
    np.testing.assert_array_equal(p.offsets, p.boxes[:, :2] + margin)
    # Boxes grown by the gap on their far sides must not overlap: then >= gap pixels separate them.
    overlap = (
        (x0[:, None] < x1[None, :] + gap) & (x0[None, :] < x1[:, None] + gap)
        & (y0[:, None] < y1[None, :] + gap) & (y0[None, :] < y1[:, None] + gap)
    )
    np.fill_diagonal(overlap, False)
    assert not overlap.any(), f"{overlap.sum() // 2} pairs of boxes closer than {gap} pixels"


@pytest.mark.parametrize("gap, margin", [(2, 1), (0, 0), (3, 2)])
def test_boxes_are_disjoint_keep_the_gap_and_lie_inside(gap: int, margin: int) -> None:
    rng = np.random.default_rng(gap)
    sizes = np.concatenate([random_charts(250, gap), rng.lognormal(-2, 1.5, (50, 2)), [[0.0, 1.0]]])
    p = pack_charts(sizes, 384, gap=gap, margin=margin)
    check_packing(p, sizes, 384, gap, margin)


# At side 7, (253 / 7) * 7 rounds up past 253: the bound must not lose a pixel to that.
@pytest.mark.parametrize("side", [2.0, 7.0])
def test_single_square_chart_fills_the_image(side: float) -> None:
    r, margin = 256, 1
    p = pack_charts(np.array([[side, side]]), r, margin=margin)
    # The chart spans exactly R - 1 - 2 margin pixel steps, so its box is the whole image.
    assert p.scale == pytest.approx((r - 1 - 2 * margin) / side, rel=1e-9)
    np.testing.assert_array_equal(p.boxes, [[0, 0, r, r]])


@pytest.mark.parametrize("size", [[1.0, 4.0], [4.0, 1.0]])
def test_single_long_chart_is_limited_by_its_long_side(size: list[float]) -> None:
    r = 512
    p = pack_charts(np.array([size]), r)
    assert p.scale == pytest.approx((r - 3) / 4, rel=1e-9)
    side = p.boxes[0, 2:] - p.boxes[0, :2]
    assert side.max() == r and side.min() == np.ceil(p.scale) + 3


def test_turned_charts_swap_width_and_height_consistently_with_offsets() -> None:
    sizes = random_charts(120, 7)
    r, margin = 256, 1
    p = pack_charts(sizes, r, margin=margin)
    assert p.turned.any() and (~p.turned).any()  # otherwise the test checks only one case
    # Corners of every chart's bounding box and one counter-clockwise triangle, in chart units.
    k = np.repeat(np.arange(len(sizes)), 4)
    corners = np.stack([[0, 0], [1, 0], [1, 1], [0, 1]] * len(sizes)) * sizes[k]
    px = p.place(k, corners, sizes).reshape(-1, 4, 2)
    np.testing.assert_allclose(px.min(axis=1), p.offsets, atol=1e-9)
    extent = np.where(p.turned[:, None], sizes[:, ::-1], sizes) * p.scale
    np.testing.assert_allclose(px.max(axis=1) - px.min(axis=1), extent, atol=1e-9)
    # Chart pixels stay inside the box less its margin: centres x0 + margin .. x1 - 1 - margin.
    assert (px.min(axis=1) >= p.boxes[:, None, :2].min(axis=1) + margin - 1e-9).all()
    assert (px.max(axis=1) <= p.boxes[:, 2:] - 1 - margin + 1e-9).all()
    # A quarter turn is a rotation: the corners keep their counter-clockwise order.
    e1, e2 = px[:, 1] - px[:, 0], px[:, 2] - px[:, 0]
    assert (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0).all()


def test_doubling_all_sizes_halves_the_scale() -> None:
    sizes = random_charts(150, 3)
    a, b = pack_charts(sizes, 512), pack_charts(2 * sizes, 512)
    assert b.scale == pytest.approx(a.scale / 2, rel=1e-12)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.turned, b.turned)


def test_tiny_charts_are_flagged_and_still_get_boxes() -> None:
    rng = np.random.default_rng(0)
    tiny = rng.uniform(1e-7, 1e-4, (40, 2))
    graded = np.geomspace(0.01, 0.3, 30)[:, None] * [1.0, 0.5]  # about 0.3 to 7 pixels long
    sizes = np.concatenate([[[10.0, 8.0], [3.0, 2.0]], tiny, [[1e-6, 0.0]], graded])
    p = pack_charts(sizes, 256, min_pixels=2.0)
    check_packing(p, sizes, 256, 2, 1)
    pixels = sizes.max(axis=1) * p.scale
    np.testing.assert_array_equal(p.too_small, pixels < 2.0)
    assert ((pixels > 1) & (pixels < 2)).any() and ((pixels > 2) & (pixels < 3)).any()
    assert p.too_small[2:43].all() and not p.too_small[:2].any()
    # The tiny charts get the smallest box, one pixel step plus the margins (0 steps when flat).
    sides = p.boxes[2:43, 2:] - p.boxes[2:43, :2]
    assert (sides[:-1] == 4).all() and sorted(sides[-1]) == [3, 4]


def test_packing_efficiency_and_time() -> None:
    r = 512
    effs = []
    for seed in range(3):
        sizes = random_charts(200, seed)
        p = pack_charts(sizes, r)
        check_packing(p, sizes, r, 2, 1)
        effs.append(float((sizes[:, 0] * sizes[:, 1]).sum() * p.scale**2 / r**2))
    # Measured 0.62 to 0.63; the per-box overhead (1 + 2 margin + gap pixels a side) caps it near 0.7.
    assert min(effs) > 0.55, f"packed chart area fractions {effs}"
    sizes = random_charts(2000, 11)
    start = time.perf_counter()
    pack_charts(sizes, 1024)
    elapsed = time.perf_counter() - start
    assert elapsed < 2.0, f"2000 charts took {elapsed:.2f} s"  # about 0.1 s; loose for slow machines


def test_too_many_charts_for_the_image_raise() -> None:
    with pytest.raises(ValueError, match="10000 charts .* 8 x 8"):
        pack_charts(np.ones((10_000, 2)), 8)


def test_charts_that_fit_only_at_the_smallest_boxes() -> None:
    # 4 x 4 boxes of 4 pixels with gap 2 fill a 22 x 22 image exactly; one more cannot fit.
    p = pack_charts(np.full((16, 2), 3.0), 22)
    check_packing(p, np.full((16, 2), 3.0), 22, 2, 1)
    with pytest.raises(ValueError, match="17 charts"):
        pack_charts(np.full((17, 2), 3.0), 22)


@pytest.mark.parametrize(
    "sizes", [np.zeros((0, 2)), np.ones((3, 3)), np.array([[1.0, -1.0]]), np.zeros((2, 2)), np.full((1, 2), np.nan)]
)
def test_bad_sizes_raise(sizes: np.ndarray) -> None:
    with pytest.raises(ValueError):
        pack_charts(sizes, 64)


@pytest.mark.parametrize("kwargs", [{"resolution": 64.5}, {"resolution": 3}, {"gap": -1}, {"margin": 0.5}])
def test_bad_settings_raise(kwargs: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        pack_charts(np.ones((2, 2)), **{"resolution": 64, **kwargs})


def test_rotate_is_counter_clockwise() -> None:
    turned = rotate(np.array([[1.0, 0.0], [0.0, 2.0]]), np.pi / 2)
    np.testing.assert_allclose(turned, [[0, 1], [-2, 0]], atol=1e-15)


@pytest.mark.parametrize("theta", [0.0, 0.3, -0.7, 1.2, 2.9])
def test_min_area_rotation_recovers_a_rotated_rectangle(theta: float) -> None:
    rng = np.random.default_rng(1)
    w, h = 3.0, 1.25
    inside = rng.uniform([0, 0], [w, h], (200, 2))
    rect = np.concatenate([[[0, 0], [w, 0], [w, h], [0, h]], inside]) + [5.0, -2.0]
    points = rotate(rect, theta)
    q = rotate(points, min_area_rotation(points))
    assert np.ptp(q[:, 0]) * np.ptp(q[:, 1]) == pytest.approx(w * h, abs=1e-9)
    # The angle undoes theta up to quarter turns.
    angle = min_area_rotation(points)
    assert np.cos(4 * (angle + theta)) == pytest.approx(1.0, abs=1e-12)


def test_min_area_rotation_never_grows_the_box() -> None:
    rng = np.random.default_rng(2)
    for n in (3, 5, 40, 1000):
        points = rng.normal(size=(n, 2)) * rng.uniform(0.1, 3, 2)
        angle = min_area_rotation(points)
        assert -np.pi / 4 <= angle < np.pi / 4
        q = rotate(points, angle)
        area = np.ptp(q[:, 0]) * np.ptp(q[:, 1])
        assert area <= np.ptp(points[:, 0]) * np.ptp(points[:, 1]) * (1 + 1e-12)
        # No angle of a fine scan does better (the scan's own angles are only near the optimum).
        scan = np.linspace(0, np.pi / 2, 2000)[:, None]
        c, s = np.cos(scan), np.sin(scan)
        x, y = c * points[:, 0] - s * points[:, 1], s * points[:, 0] + c * points[:, 1]
        assert area <= (np.ptp(x, axis=1) * np.ptp(y, axis=1)).min() * (1 + 1e-12)


def test_min_area_rotation_of_degenerate_points_is_zero() -> None:
    assert min_area_rotation(np.array([[0.0, 0.0], [1.0, 1.0]])) == 0.0
    assert min_area_rotation(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])) == 0.0
    assert min_area_rotation(np.ones((5, 2))) == 0.0


# --- Shape-aware packing ------------------------------------------------------------------------


def shaped_charts(num: int, seed: int, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random L-shaped ("L"), triangular ("tri") or mixed charts: (triangles (M, 3, 2) in chart
    units with each chart's box minimum at the origin, chart ids (M,), sizes (num, 2)).

    An L is its box less a top-right notch of 40 to 80 % per side; a triangle has its apex
    anywhere above its base. Half of them are flipped upside down."""
    rng = np.random.default_rng(seed)
    tris, ids, sizes = [], [], []
    for k in range(num):
        w, h = rng.uniform(0.5, 2.0, 2)
        if kind == "L" or (kind == "mix" and k % 2):
            a, b = rng.uniform(0.2, 0.6, 2) * [w, h]
            quads = np.array([[(0, 0), (w, 0), (w, b), (0, b)], [(0, b), (a, b), (a, h), (0, h)]])
            t = quads[:, [[0, 1, 2], [0, 2, 3]]].reshape(-1, 3, 2)
        else:
            t = np.array([[(0, 0), (w, 0), (rng.uniform(0, w), h)]])
        if rng.random() < 0.5:  # upside down, corners reversed to stay counter-clockwise
            t = np.stack([t[..., 0], h - t[..., 1]], axis=-1)[:, ::-1]
        tris.append(t)
        ids.append(np.full(len(t), k))
        sizes.append([w, h])
    return np.concatenate(tris), np.concatenate(ids), np.array(sizes)


def chart_image(p: Packing, tri: np.ndarray, ids: np.ndarray, sizes: np.ndarray, resolution: int,
                rings: int) -> np.ndarray:
    """(R, R) chart id of every pixel once the charts are placed as pipeline.py places them (v
    flipped, raster centres at half-integers), rasterised and grown by `rings`; -1 where empty."""
    px = p.place(np.repeat(ids, 3), tri.reshape(-1, 2), sizes, flip_v=True)
    tri_px = (px + 0.5).reshape(-1, 3, 2)
    raster = extend_boundary(rasterize_triangles(tri_px, resolution, resolution), tri_px, ids, rings=rings)
    return np.where(raster.face >= 0, ids[np.maximum(raster.face, 0)], -1)


def closer_than(image: np.ndarray, gap: int) -> np.ndarray:
    """(R, R) bool: pixels of a chart with a pixel of another chart within Chebyshev distance gap."""
    if gap == 0:
        return np.zeros(image.shape, bool)
    size, big = 2 * gap + 1, np.iinfo(np.int32).max
    hi = ndimage.maximum_filter(image, size=size, mode="constant", cval=-1)
    lo = ndimage.minimum_filter(np.where(image >= 0, image, big), size=size, mode="constant", cval=big)
    return (image >= 0) & ((hi != image) | (lo != image))


def check_shape_packing(p: Packing, tri: np.ndarray, ids: np.ndarray, sizes: np.ndarray,
                        resolution: int, gap: int, margin: int) -> np.ndarray:
    """The invariants of shape-aware packing, on the real raster -> the chart id image."""
    k = len(sizes)
    assert p.offsets.shape == (k, 2) and p.turned.shape == (k,) and p.boxes.shape == (k, 4)
    assert p.footprints.ndim == 2 and p.footprints.shape[1] == 4
    chart, x, y0, y1 = p.footprints.T
    assert (y0 < y1).all() and (np.diff(chart) >= 0).all()
    assert not (np.diff(chart * resolution + x) == 0).any()  # one run per column and chart
    footprints = p.footprint_image(resolution)
    assert (footprints >= 0).sum() == (y1 - y0).sum()  # runs never overlap
    x0, y0, x1, y1 = p.boxes.T
    assert (x0 >= 0).all() and (y0 >= 0).all() and (x1 <= resolution).all() and (y1 <= resolution).all()
    wh = np.where(p.turned[:, None], sizes[:, ::-1], sizes)
    np.testing.assert_array_equal(p.boxes[:, 2:] - p.boxes[:, :2], np.ceil(wh * p.scale) + 1 + 2 * margin)
    np.testing.assert_array_equal(p.offsets, p.boxes[:, :2] + margin)
    image = chart_image(p, tri, ids, sizes, resolution, rings=margin)
    yy, xx = np.nonzero(image >= 0)
    c = image[yy, xx]
    # Every pixel of chart c, rings included, lies in its box and in its footprint.
    box = p.boxes[c]
    assert ((xx >= box[:, 0]) & (xx < box[:, 2]) & (yy >= box[:, 1]) & (yy < box[:, 3])).all()
    off = footprints[yy, xx] != c
    assert not off.any(), f"{off.sum()} pixels off their footprint"
    # Footprints lie in their boxes, and charts (and footprints) keep the gap.
    fy, fx = np.nonzero(footprints >= 0)
    fbox = p.boxes[footprints[fy, fx]]
    assert ((fx >= fbox[:, 0]) & (fx < fbox[:, 2]) & (fy >= fbox[:, 1]) & (fy < fbox[:, 3])).all()
    assert not closer_than(image, gap).any(), f"{closer_than(image, gap).sum()} pixels closer than {gap}"
    assert not closer_than(footprints, gap).any()
    return image


@pytest.mark.parametrize("kind", ["L", "tri", "mix"])
@pytest.mark.parametrize("gap, margin", [(2, 1), (0, 0), (1, 1), (3, 2)])
def test_shapes_keep_the_gap_stay_in_their_boxes_and_inside(kind: str, gap: int, margin: int) -> None:
    tri, ids, sizes = shaped_charts(120, gap + 10 * margin, kind)
    p = pack_charts(sizes, 384, gap=gap, margin=margin, triangles=tri, chart_of_triangle=ids)
    check_shape_packing(p, tri, ids, sizes, 384, gap, margin)
    assert p.turned.any() and (~p.turned).any()  # both orientations are exercised
    # Boxes of a shape packing may overlap (that is where the coverage comes from).
    x0, y0, x1, y1 = p.boxes.T
    overlap = ((x0[:, None] < x1[None]) & (x0[None] < x1[:, None])
               & (y0[:, None] < y1[None]) & (y0[None] < y1[:, None]))
    np.fill_diagonal(overlap, False)
    assert overlap.any()


# Coverage (covered pixels / R^2 at R = 512, gap 2, margin 1) measured: box -> shape packing
# L 0.54 -> 0.67, triangles 0.43 -> 0.58, mixed 0.48 -> 0.62.
@pytest.mark.parametrize("kind, gain", [("L", 0.08), ("tri", 0.10), ("mix", 0.08)])
def test_shapes_cover_more_of_the_image_than_boxes(kind: str, gain: float) -> None:
    r = 512
    tri, ids, sizes = shaped_charts(150, 1, kind)
    boxes = pack_charts(sizes, r)
    shapes = pack_charts(sizes, r, triangles=tri, chart_of_triangle=ids)
    covered = [(check_shape_packing(p, tri, ids, sizes, r, 2, 1) >= 0).mean() for p in (boxes, shapes)]
    assert covered[1] > covered[0] + gain, f"coverage box {covered[0]:.4f}, shapes {covered[1]:.4f}"
    assert shapes.scale >= boxes.scale


def test_box_packings_are_shape_packings_with_box_footprints() -> None:
    tri, ids, sizes = shaped_charts(60, 4, "mix")
    p = pack_charts(sizes, 256)
    check_packing(p, sizes, 256, 2, 1)
    check_shape_packing(p, tri, ids, sizes, 256, 2, 1)
    painted = np.zeros((256, 256), int)
    for k, (x0, y0, x1, y1) in enumerate(p.boxes):
        painted[y0:y1, x0:x1] += k + 1
    np.testing.assert_array_equal(p.footprint_image(256), painted - 1)


def test_place_with_flip_v_is_the_pipeline_mapping() -> None:
    tri, ids, sizes = shaped_charts(80, 5, "mix")
    p = pack_charts(sizes, 256, triangles=tri, chart_of_triangle=ids)
    k, local = np.repeat(ids, 3), tri.reshape(-1, 2)
    w, h, turned = sizes[k, 0], sizes[k, 1], p.turned[k]
    # pipeline.py: u, v after the quarter turn, then y = offset + (height - v) s.
    u = np.where(turned, h - local[:, 1], local[:, 0])
    v = np.where(turned, local[:, 0], local[:, 1])
    expect = p.offsets[k] + p.scale * np.stack([u, np.where(turned, w, h) - v], axis=1)
    np.testing.assert_allclose(p.place(k, local, sizes, flip_v=True), expect, rtol=0, atol=1e-9)


@pytest.mark.parametrize("gap, margin", [(2, 1), (1, 2)])
def test_footprints_hold_charts_whose_corners_sit_on_pixel_centres(gap: int, margin: int) -> None:
    # With one chart of longest side 8 the scale is (R - 1 - 2 margin) / 8 = 20 px per unit, so
    # integer corners land on pixel centres and edges run along rows, columns and diagonals of
    # them: every tie of the fill rule is met.
    r = 8 * 20 + 1 + 2 * margin
    staircase = np.array([(0, 0), (8, 0), (8, 2), (6, 2), (6, 4), (3, 4), (3, 7), (1, 7), (1, 8), (0, 8)],
                         float)
    fan = np.stack([np.repeat(staircase[:1], 8, axis=0), staircase[1:-1], staircase[2:]], axis=1)
    shapes = {
        "staircase": fan,
        "triangle": np.array([[(0, 0), (8, 0), (3, 8)]], float),
        "slivers": np.array([[(0, 0), (8, 0), (8, 0.02)], [(0, 3), (0.01, 3), (4, 8)],
                             [(1, 1), (7, 1), (4, 1.5)]]),
    }
    for name, tri in shapes.items():
        for flip in (False, True):
            t = np.stack([tri[..., 0], 8 - tri[..., 1]], axis=-1)[:, ::-1] if flip else tri
            t = t - t.reshape(-1, 2).min(axis=0)
            size = t.reshape(-1, 2).max(axis=0)[None]
            ids = np.zeros(len(t), int)
            p = pack_charts(size, r, gap=gap, margin=margin, triangles=t, chart_of_triangle=ids)
            assert p.scale == pytest.approx(20.0 * 8 / size.max(), rel=1e-9), name
            image = check_shape_packing(p, t, ids, size, r, gap, margin)
            assert (image >= 0).any()


def test_corners_on_pixel_centres_in_both_orientations() -> None:
    # Integer corners at an integer scale land on pixel centres whichever way a chart is turned.
    # pack_charts picks its own scale, so this drives the profile packer at 6 px per unit.
    from gimdiff_cli.convert import pack_shapes

    tri, ids, _ = shaped_charts(60, 9, "mix")
    tri, sizes = local_frames(np.round(tri * 3), ids)
    s, r, gap, margin = 6.0, 256, 2, 1
    wh = np.ceil(sizes * s).astype(np.int64) + 1 + 2 * margin
    order = np.lexsort((-sizes.min(axis=1), -sizes.max(axis=1)))
    height, (xy, turned, box, runs) = pack_shapes.pack_profiles(
        pack_shapes.Shapes.build(tri, ids, sizes), s, wh, margin, gap, r + gap, order)
    assert height <= r + gap and turned.any() and (~turned).any()
    p = Packing(scale=s, offsets=(xy + margin).astype(np.float64), turned=turned,
                boxes=np.concatenate([xy, xy + box], axis=1), too_small=np.zeros(len(sizes), bool),
                footprints=runs)
    check_shape_packing(p, tri, ids, sizes, r, gap, margin)


def local_frames(tri: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangles (M, 3, 2) of charts `ids` (M,), sorted by chart -> (triangles moved so that each
    chart's box minimum is the origin, (K, 2) box sizes), as pipeline.py computes them."""
    flat = tri.reshape(-1, 2)
    starts = np.flatnonzero(np.r_[True, np.diff(ids) != 0]) * 3
    lo = np.stack([np.minimum.reduceat(flat[:, d], starts) for d in range(2)], axis=1)
    hi = np.stack([np.maximum.reduceat(flat[:, d], starts) for d in range(2)], axis=1)
    return (flat - lo[np.repeat(ids, 3)]).reshape(-1, 3, 2), hi - lo


@pytest.mark.skipif(not (SHARED_MESHES / "DamagedHelmet.glb").is_file(), reason="shared meshes absent")
def test_real_charts_pack_tighter_by_shape() -> None:
    from gimdiff_cli.convert.charts import build_charts
    from gimdiff_cli.convert.load import load_mesh

    charts = build_charts(load_mesh(SHARED_MESHES / "DamagedHelmet.glb"))
    coords = charts.coords.copy()
    starts = np.flatnonzero(np.r_[True, np.diff(charts.chart) != 0])
    for s, e in zip(starts, np.r_[starts[1:], len(coords)]):  # as pipeline.py rotates them
        pts = coords[s:e].reshape(-1, 2)
        coords[s:e] = rotate(pts, min_area_rotation(pts)).reshape(-1, 3, 2)
    tri, sizes = local_frames(coords, charts.chart)
    ids = charts.chart
    r = 512
    boxes = pack_charts(sizes, r)
    start = time.perf_counter()
    shapes = pack_charts(sizes, r, triangles=tri, chart_of_triangle=ids)
    elapsed = time.perf_counter() - start
    covered = [(check_shape_packing(p, tri, ids, sizes, r, 2, 1) >= 0).mean() for p in (boxes, shapes)]
    # Measured: coverage 0.48 -> 0.60, scale +13 %, about 0.2 s for 524 charts, 15k triangles.
    assert covered[1] > covered[0] + 0.07, f"coverage box {covered[0]:.4f}, shapes {covered[1]:.4f}"
    assert elapsed < 2.0, f"shape packing took {elapsed:.2f} s"


@pytest.mark.parametrize("kwargs, match", [
    ({"triangles": np.zeros((2, 3, 2))}, "both"),
    ({"chart_of_triangle": np.zeros(2, int)}, "both"),
    ({"triangles": np.zeros((2, 3, 3)), "chart_of_triangle": np.zeros(2, int)}, r"\(M, 3, 2\)"),
    ({"triangles": np.zeros((2, 3, 2)), "chart_of_triangle": np.zeros(3, int)}, "chart_of_triangle"),
    ({"triangles": np.zeros((2, 3, 2)), "chart_of_triangle": np.array([0, 2])}, "ids 0 .. 2"),
    ({"triangles": np.zeros((2, 3, 2)), "chart_of_triangle": np.zeros(2)}, "integer"),
    ({"triangles": np.full((2, 3, 2), 1.5), "chart_of_triangle": np.zeros(2, int)}, "outside"),
    ({"triangles": np.full((2, 3, 2), np.nan), "chart_of_triangle": np.zeros(2, int)}, "NaN"),
])
def test_bad_triangles_raise(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        pack_charts(np.ones((2, 2)), 64, **kwargs)


def subdivided(tri: np.ndarray, ids: np.ndarray, times: int) -> tuple[np.ndarray, np.ndarray]:
    """Each triangle split into 4 at its edge midpoints, `times` over: (4^times M, 3, 2), ids."""
    for _ in range(times):
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        quarters = ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))
        tri = np.stack([np.stack(t, axis=1) for t in quarters], axis=1)
        tri, ids = tri.reshape(-1, 3, 2), np.repeat(ids, 4)
    return tri, ids


def test_shape_packing_time() -> None:
    tri, ids, sizes = shaped_charts(500, 12, "mix")
    tri, ids = subdivided(tri, ids, 2)  # 20,000 triangles, a little over a real mesh's 15,000
    # CPU time of this process (all its threads), not wall time: a guard against a slower
    # algorithm, which other processes on a busy machine must not trip (wall time 3.6 s was seen
    # beside a training run, for about 0.2 s of work).
    start = time.process_time()
    pack_charts(sizes, 512, triangles=tri, chart_of_triangle=ids)
    elapsed = time.process_time() - start
    assert elapsed < 2.0, f"500 charts, {len(tri)} triangles took {elapsed:.2f} s of CPU"  # about 0.2 s; loose
