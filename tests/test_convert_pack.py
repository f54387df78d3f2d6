"""Chart packing: box rule, separation, scale, turns, and the minimum-area rotation."""

from __future__ import annotations

import time

import numpy as np
import pytest

from gimdiff_cli.convert.pack import Packing, min_area_rotation, pack_charts, rotate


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
