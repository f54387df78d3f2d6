"""Chart packing for multi-chart GIMs: the largest common scale at which all charts fit.

Every chart has already been rescaled so that its image area is proportional to its 3D area;
one global scale s (pixels per chart unit) then sets the size of all of them, and
`pack_charts` finds (to about 0.5 %) the largest s at which they fit into the R x R image.

Pixels and boxes. Pixel (x, y) is column x, row y; its centre sits at the integer point (x, y).
A chart of size (w, h) in chart units ((h, w) once turned) at scale s reserves the half-open
pixel rectangle

    x0 <= x < x1 = x0 + ceil(w * s) + 1 + 2 * margin,   y0 <= y < y1 = y0 + ceil(h * s) + 1 + 2 * margin

and its bounding box lands at `offsets` = (x0 + margin, y0 + margin), so its pixel extent
[offset, offset + w * s] lies within the pixel centres x0 + margin .. x1 - 1 - margin (ceil(w s)
+ 1 of them: a chart spanning exactly n pixel steps covers n + 1 centres) and `margin` free
pixels remain on every side for the boundary ring. Boxes lie inside [0, R) and any two are
separated by at least `gap` empty pixels along x or along y (gap >= 1 already keeps every 2 x 2
block of pixels off two charts at once). Turning a chart is the quarter turn (u, v) -> (h - v, u)
of its points relative to its bounding-box minimum: a rotation, so it keeps triangle winding.

The packer is a skyline bottom-left packer over boxes grown by `gap` on their far sides inside
an (R + gap) square (so that the growth of the last row and column is allowed to fall outside
the image): charts go longest side first, each to the lowest, then leftmost, position of either
orientation. The scale comes from a safeguarded secant search on the packed height.

Shape-aware packing (`triangles` given). Boxes waste the concave and slanted parts of charts,
so the charts are packed by their footprints instead: the pixels a chart can reach once placed
the way the pipeline places it (`Packing.place` with flip_v: rows run down while v runs up),
boundary rings included. A footprint is kept as one row range per pixel column of the chart's
box, conservatively: the column holds every centre that lies within 1e-3 px of a triangle on
the column's centre line (the rasteriser moves corners by far less), and the rings grow it by
`margin` along x and y, as 8-neighbour rings can. The skyline then holds, per column, the
first free row; a chart in either orientation, its footprint grown by `gap` to the right and
below, rests on it at the lowest y0 = max_c(skyline[x0 + c] - top[c]) over every x0 (coarse
to fine for charts hundreds of pixels wide), and raises it to y0 + bottom[c] + 1. Grown
footprints are disjoint, so footprints of different charts keep `gap` empty pixels between
them along x or along y, exactly as boxes do; boxes keep their rule and stay inside the image,
but may overlap. The search starts from the box packing's scale, which it can only improve on.
A chart that reaches no pixel centre at all (a sliver, a speck) is given the footprint of one
seed pixel instead (pack_shapes.py), so that it never vanishes.

Foreseeing the scale. Where the charts cannot fit at any scale (thousands of islands in a small
image), `affordable_scale` estimates the scale that the larger charts can afford once the ones
too small to hold a few pixels at it are taken out, and which those are: pipeline.py merges them
into clusters (or, as a last resort, leaves them out).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from gimdiff_cli.arrays import group_offsets
from gimdiff_cli.convert.pack_shapes import Shapes, pack_profiles
from gimdiff_cli.errors import InputError

# Relative precision of the scale search: stop once a fitting scale is within this of a failing one.
SCALE_TOLERANCE = 0.005
# Upper limit on packings per call; the search typically needs 4 to 8.
_MAX_PACKINGS = 60
# Share of the (R + gap)^2 square that a shape packing fills with the model footprints of
# `affordable_scale`: 0.55 to 0.84 on the shared meshes at 256 and 768 px (median 0.69).
PACKING_EFFICIENCY = 0.7


class PackingError(InputError):
    """The charts cannot fit into the image at any scale (too many for its pixels)."""


def min_area_rotation(points: np.ndarray) -> float:
    """points: (N, 2) -> angle in radians, in [-pi/4, pi/4).

    Rotating the points counter-clockwise by the angle makes their axis-aligned bounding box
    the smallest-area one. The optimal box has a side on an edge of the convex hull (Freeman and
    Shapira 1975), so every hull edge is tried (rotating calipers, all edges at once). Boxes
    repeat every quarter turn, so angles are folded into [-pi/4, pi/4); among equal areas (to
    1e-12) the smallest turn wins, so an axis-aligned rectangle gets 0. Returns 0 for fewer
    than 3 points and for collinear or coincident points, whose hull has no area.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points have shape {p.shape}, want (N, 2)")
    if not np.isfinite(p).all():
        raise ValueError("points contain NaN or infinite values")
    if len(p) < 3:
        return 0.0
    p = p - p.mean(axis=0)  # centred, so that the projections below lose no precision
    try:
        hull = p[ConvexHull(p).vertices]
    except QhullError:  # flat: collinear or coincident points
        return 0.0
    edges = np.roll(hull, -1, axis=0) - hull
    # Rotating by minus an edge's direction lays that edge along the x axis.
    angles = (-np.arctan2(edges[:, 1], edges[:, 0]) + np.pi / 4) % (np.pi / 2) - np.pi / 4
    areas = np.empty(len(angles))
    step = max(1, (1 << 20) // len(hull))  # bounds the (edges, hull) projection block in memory
    for i in range(0, len(angles), step):
        c, s = np.cos(angles[i:i + step, None]), np.sin(angles[i:i + step, None])
        x = c * hull[:, 0] - s * hull[:, 1]
        y = s * hull[:, 0] + c * hull[:, 1]
        areas[i:i + step] = np.ptp(x, axis=1) * np.ptp(y, axis=1)
    near_best = areas <= areas.min() * (1 + 1e-12)
    return float(angles[near_best][np.argmin(np.abs(angles[near_best]))])


def rotate(points: np.ndarray, angle: float) -> np.ndarray:
    """points: (N, 2) -> (N, 2) float64, rotated counter-clockwise by angle (radians) about the origin."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points have shape {p.shape}, want (N, 2)")
    c, s = np.cos(angle), np.sin(angle)
    return p @ np.array([[c, s], [-s, c]])  # row vectors times the transposed rotation


@dataclass(frozen=True, eq=False)
class Packing:
    """Where each of K charts goes in the R x R image; the box rule is in the module docstring.

    | field        | shape  | dtype   | meaning                                                          |
    |--------------|--------|---------|------------------------------------------------------------------|
    | `scale`      | ()     | float   | s, pixels per chart unit, the same for every chart               |
    | `offsets`    | (K, 2) | float64 | pixel (x, y) of the bounding-box minimum, after the turn         |
    | `turned`     | (K,)   | bool    | chart turned a quarter (its (w, h) swapped) before placement     |
    | `boxes`      | (K, 4) | int64   | reserved rectangle (x0, y0, x1, y1), half-open, margin included  |
    | `too_small`  | (K,)   | bool    | longer side under `min_pixels` pixels                            |
    | `footprints` | (F, 4) | int64   | runs (chart, x, y0, y1): rows y0 .. y1 - 1 of column x reserved  |

    Footprint k, the union of chart k's runs (one per column it uses), is what its pixels and
    `margin` boundary rings can reach; `footprint_image` paints them all. Without triangles,
    boxes are disjoint and footprint k is box k. With triangles (shape-aware packing) box k is
    still chart k's reserved bounding rectangle, always inside the image and holding footprint
    k, but boxes may overlap; footprints of different charts never do, and keep `gap` empty
    pixels between them along x or along y (Chebyshev distance > gap).
    """

    scale: float
    offsets: np.ndarray
    turned: np.ndarray
    boxes: np.ndarray
    too_small: np.ndarray
    footprints: np.ndarray | None = None  # always set by pack_charts

    def footprint_image(self, resolution: int) -> np.ndarray:
        """(R, R) int32: the chart whose footprint holds each pixel, -1 for none.

        Each run adds chart + 1 at its first row and takes it away below its last, so that a
        running sum down the columns paints it (runs never overlap)."""
        chart, x, y0, y1 = (self.footprints[:, i] for i in range(4))
        steps = np.zeros((resolution + 1) * resolution, dtype=np.int32)
        np.add.at(steps, y0 * resolution + x, (chart + 1).astype(np.int32))
        np.add.at(steps, y1 * resolution + x, -(chart + 1).astype(np.int32))
        return np.cumsum(steps.reshape(resolution + 1, resolution)[:-1], axis=0, dtype=np.int32) - 1

    def place(
        self, chart: np.ndarray, points: np.ndarray, sizes: np.ndarray, flip_v: bool = False
    ) -> np.ndarray:
        """Pixel (x, y) of chart points: chart (N,) int ids, points (N, 2) in chart units relative
        to their chart's bounding-box minimum, sizes (K, 2) as given to `pack_charts` -> (N, 2).

        flip_v also mirrors v inside the (turned) box, y = offset + s (h' - v') with h' the turned
        height, as pipeline.py does so that v runs up while rows run down; shape-aware packing
        computes footprints for this mapping.
        """
        chart = np.asarray(chart, dtype=np.int64)
        p = np.asarray(points, dtype=np.float64)
        turned = self.turned[chart, None]
        wh = np.asarray(sizes, dtype=np.float64)[chart]
        p = np.where(turned, np.stack([wh[:, 1] - p[:, 1], p[:, 0]], axis=1), p)
        if flip_v:
            p = np.stack([p[:, 0], np.where(turned[:, 0], wh[:, 0], wh[:, 1]) - p[:, 1]], axis=1)
        return self.offsets[chart] + self.scale * p


def pack_charts(
    sizes: np.ndarray,
    resolution: int,
    gap: int = 2,
    margin: int = 1,
    min_pixels: float = 2.0,
    triangles: np.ndarray | None = None,
    chart_of_triangle: np.ndarray | None = None,
) -> Packing:
    """sizes: (K, 2) float64 (width, height) of each chart's bounding box in chart units, >= 0.

    Returns the packing at (close to) the largest scale s at which every chart, by the rule in
    the module docstring, fits into the resolution x resolution image. The scale is within
    SCALE_TOLERANCE of one at which the packer failed, or is the upper bound itself (a single
    chart fills the image along its longer side). Charts far below a pixel still get the
    smallest box (ceil(w s) = 1) and are flagged in `too_small`. Raises PackingError (an
    InputError, so a ValueError) when the charts cannot fit even at that smallest size.

    triangles: optional (M, 3, 2) float64 corners of every chart triangle in chart units, in its
    chart's frame with the bounding-box minimum at the origin (chart k spans [0, w_k] x [0, h_k]);
    chart_of_triangle: (M,) int chart of each. Given both, charts are packed by their shapes
    (module docstring) for the pipeline's mapping (`Packing.place` with flip_v=True), never at
    a smaller scale than the boxes alone would get.
    """
    sizes = np.asarray(sizes, dtype=np.float64)
    if sizes.ndim != 2 or sizes.shape[1] != 2 or len(sizes) == 0:
        raise ValueError(f"chart sizes have shape {sizes.shape}, want (K, 2) with K >= 1")
    if not (np.isfinite(sizes).all() and (sizes >= 0).all()):
        raise ValueError(f"chart sizes must be finite and >= 0, got min {sizes.min()}, max {sizes.max()}")
    for name, value in (("resolution", resolution), ("gap", gap), ("margin", margin)):
        if int(value) != value or value < 0:
            raise ValueError(f"{name} is {value}, want an integer >= 0")
    if not min_pixels >= 0:
        raise ValueError(f"min_pixels is {min_pixels}, want >= 0")
    if (triangles is None) != (chart_of_triangle is None):
        raise ValueError("give both triangles and chart_of_triangle, or neither")
    shapes = None if triangles is None else Shapes.build(triangles, chart_of_triangle, sizes)
    resolution, gap, margin = int(resolution), int(gap), int(margin)
    num, longest = len(sizes), float(sizes.max())
    if longest == 0:
        raise ValueError(f"all {num} charts have zero size")
    if resolution < 2 + 2 * margin:
        raise InputError(f"resolution {resolution} is below the smallest chart box, {2 + 2 * margin} pixels")
    side = resolution + gap  # the image plus the gap that the last boxes' growth may overhang
    extra = 1 + 2 * margin
    too_many = f"{num} charts cannot fit into a {resolution} x {resolution} image, even at one pixel each"
    s_hi = _scale_bound(sizes, resolution, gap, margin)
    if s_hi <= 0:
        raise PackingError(too_many)
    # Below this scale every box is as small as it gets, so a failure there is final.
    s_min = min(s_hi, 0.5 / longest)
    # Longest side first (shorter side breaking ties): the order is the same at every scale.
    order = np.lexsort((-sizes.min(axis=1), -sizes.max(axis=1)))

    def pack_boxes(s: float) -> tuple[int, tuple]:
        wh = np.ceil(sizes * s).astype(np.int64) + extra
        xy, turned, height = _skyline(wh[:, 0] + gap, wh[:, 1] + gap, side, order)
        return height, (xy, turned, np.where(turned[:, None], wh[:, ::-1], wh), None)

    s, layout = _largest_scale(pack_boxes, s_hi, s_min, side, too_many)
    if shapes is not None:
        def pack_shapes(s: float) -> tuple[int, tuple]:
            wh = np.ceil(sizes * s).astype(np.int64) + extra
            return pack_profiles(shapes, s, wh, margin, gap, side, order)

        # The box layout is a valid shape layout (footprints lie in their boxes), so the search
        # starts from it and can only gain; the shape packing at the box scale anchors the secant.
        height, shaped = pack_shapes(s)
        start = (s, height, shaped) if height <= side else (s, side, layout)
        s_hi_shape = _scale_bound(sizes, resolution, gap, margin, shapes.areas)
        s, layout = _largest_scale(pack_shapes, max(s_hi_shape, s), s_min, side, too_many, start)
    xy, turned, wh, runs = layout
    if runs is None:  # boxes: each its own footprint
        k = np.repeat(np.arange(num), wh[:, 0])
        runs = np.stack([k, xy[k, 0] + group_offsets(wh[:, 0]), xy[k, 1], xy[k, 1] + wh[k, 1]], axis=1)
    return Packing(
        scale=float(s),
        offsets=(xy + margin).astype(np.float64),
        turned=turned,
        boxes=np.concatenate([xy, xy + wh], axis=1),
        too_small=sizes.max(axis=1) * s < min_pixels,
        footprints=runs,
    )


def affordable_scale(
    areas: np.ndarray,
    longest: np.ndarray,
    resolution: int,
    gap: int = 2,
    margin: int = 1,
    min_pixels: float = 9.0,
    efficiency: float = PACKING_EFFICIENCY,
) -> tuple[float, np.ndarray]:
    """The common scale the larger charts can afford when the charts too small to hold
    `min_pixels` pixels at it are taken out of the packing -> (s, keep: (K,) bool).

    areas: (K,) chart areas in chart units^2; longest: (K,) longer bounding-box side of each, in
    chart units. Used where `pack_charts` cannot fit all charts (or to foresee its scale): chart
    k at scale s is taken to cost (sqrt(A_k) s + c)^2 pixels, c = 1 + 2 margin + gap (its pixels
    grown by the rings and the gap, as in the shape bound of `_scale_bound`), and a packing to
    fill `efficiency` of the (R + gap)^2 square. With the n largest charts (by area; ties by
    index), s_n solves sum (sqrt(A) s + c)^2 = efficiency (R + gap)^2 and is capped so that the
    longest of them fits the image; s_n falls as n grows. The answer is the largest n at which
    the n-th chart still holds min_pixels (A_n s_n^2 >= min_pixels), and keep marks those n
    charts. Always keeps at least the largest chart. Everything is one pass over cumulative sums.
    """
    areas = np.asarray(areas, dtype=np.float64)
    longest = np.asarray(longest, dtype=np.float64)
    if areas.ndim != 1 or longest.shape != areas.shape or len(areas) == 0:
        raise ValueError(f"areas have shape {areas.shape} and longest {longest.shape}, want (K,) each, K >= 1")
    if not (0 < efficiency <= 1):
        raise ValueError(f"efficiency is {efficiency}, want 0 < efficiency <= 1")
    order = np.argsort(-areas, kind="stable")
    c = 1 + 2 * margin + gap
    n = np.arange(1, len(areas) + 1, dtype=np.float64)
    a = np.cumsum(areas[order])
    b = 2 * c * np.cumsum(np.sqrt(areas[order]))
    c0 = n * c * c - efficiency * float(resolution + gap) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        # The positive root of a s^2 + b s + c0 = 0 in the form that stays exact for a -> 0.
        by_area = np.where(c0 < 0, 2 * -c0 / (b + np.sqrt(b * b - 4 * a * c0)), 0.0)
        by_side = (resolution - 1 - 2 * margin) / np.maximum.accumulate(longest[order])
    scale = np.minimum(by_area, by_side)
    # True up to some n and false beyond (s_n and A_n both fall), up to rounding at the switch:
    # the last n that holds is the answer.
    holds = areas[order] * scale**2 >= min_pixels
    count = int(np.flatnonzero(holds)[-1]) + 1 if holds.any() else 1
    keep = np.zeros(len(areas), bool)
    keep[order[:count]] = True
    return float(scale[count - 1]), keep


def _largest_scale(
    pack, s_hi: float, s_min: float, side: int, too_many: str, start: tuple | None = None
) -> tuple[float, tuple]:
    """Largest scale (to SCALE_TOLERANCE) at which pack(s) -> (height, layout) gives a height
    <= side -> (s, layout). start: optional (scale, height, layout) known to fit, below s_hi.

    The search is safeguarded secant on the packed height, in the bracket (fitting, failing),
    and begins at s_hi.
    """
    lo, h_lo, best = (0.0, 0, None) if start is None else (start[0], start[1], start[:1] + start[2:])
    hi, h_hi = s_hi, 0
    s, fails, last_width = s_hi, 0, np.inf
    for _ in range(_MAX_PACKINGS):
        height, layout = pack(s)
        if height <= side:
            lo, h_lo, best = s, height, (s, layout)
        else:
            hi, h_hi = s, height
        if lo == s_hi or hi <= lo * (1 + SCALE_TOLERANCE):
            break
        if lo == 0:
            if s <= s_min:
                raise PackingError(too_many)
            # Nothing fits yet. The packed height grows about linearly with the scale, plus a
            # constant from the fixed pixels of every box, so shrinking in proportion overshoots
            # a little: shrink by the tolerance more. Where that constant dominates, the height
            # hardly moves, so the shrink is also at least 5 %, 10 %, 19 %, 34 % ... in turn.
            s = max(s * min(side / height * (1 - SCALE_TOLERANCE), 0.95 ** (2**fails)), s_min)
            fails += 1
        elif hi - lo > 0.5 * last_width:
            # The last step did not halve the bracket (the height jumps where a row of charts
            # overflows, which fools the secant): bisect, in log scale for relative precision.
            last_width, s = hi - lo, float(np.sqrt(lo * hi))
        else:
            # Secant on the packed height between the bracket ends, aimed at the image side and
            # kept inside the bracket.
            t = (side - h_lo) / max(h_hi - h_lo, 1)
            last_width, s = hi - lo, lo + (hi - lo) * min(max(t, 0.1), 0.9)
    if best is None:
        raise RuntimeError(f"scale search did not converge in {_MAX_PACKINGS} packings ({too_many})")
    return best


def _scale_bound(
    sizes: np.ndarray, resolution: int, gap: int, margin: int, areas: np.ndarray | None = None
) -> float:
    """Largest scale any packing could have: each chart's longer side must fit the image, and
    the gap-grown boxes, each at least (w s + c) x (h s + c) with c = 1 + 2 margin + gap, must
    not cover more than the (R + gap) square. The second bound is the root of
    a s^2 + b s + c0 = 0; it is <= 0 when the charts cannot fit at any scale.

    areas: (K,) true chart areas for shape packing, where a chart of area A grown by the c-pixel
    square covers at least (sqrt(A) s + c)^2 (Brunn-Minkowski): a looser bound, as it must be.
    (Slivers that hold no pixel centre can beat it; the search then merely stops at the bound.)
    """
    c = 1 + 2 * margin + gap
    if areas is None:
        a, b = float((sizes[:, 0] * sizes[:, 1]).sum()), c * float(sizes.sum())
    else:
        a, b = float(areas.sum()), 2 * c * float(np.sqrt(areas).sum())
    c0 = len(sizes) * c * c - float(resolution + gap) ** 2
    # The root in the form that stays exact when a = 0 (all charts are lines) and scales exactly.
    by_area = 2 * -c0 / (b + np.sqrt(b * b - 4 * a * c0)) if c0 < 0 else 0.0
    by_side = (resolution - 1 - 2 * margin) / float(sizes.max())
    # Just under the bound, so that w * s rounds to at most the integer the bound was solved for.
    return min(by_area, by_side) * (1 - 1e-12)


def _skyline(
    box_w: np.ndarray, box_h: np.ndarray, width: int, order: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int]:
    """Skyline bottom-left packing into a strip `width` wide and unbounded upwards.

    box_w, box_h: (K,) int; order: (K,) the placement order. The skyline is the height of every
    column, so a box resting on uneven ground wastes the space below it. Each box goes, in either
    orientation, to the lowest position (ties: lowest top, then unturned, then leftmost). The
    lowest position for width c is the minimum over x of the maximum height in [x, x + c),
    computed from a sparse table of maxima over power-of-two windows. Returns xy (K, 2) int64,
    turned (K,) bool and the height of the highest box.
    """
    heights = np.zeros(width, dtype=np.int64)
    xy = np.zeros((len(box_w), 2), dtype=np.int64)
    turned = np.zeros(len(box_w), dtype=bool)
    for k in order.tolist():
        w, h = int(box_w[k]), int(box_h[k])
        table = [heights]
        best = None
        for cw, ch, turn in ((w, h, False), (h, w, True)):
            if cw > width or (turn and w == h):
                continue
            ground = _window_max(table, cw)
            x = int(ground.argmin())
            key = (int(ground[x]), int(ground[x]) + ch, turn)
            if best is None or key < best[0]:
                best = (key, x, cw)
        (y, top, turn), x, cw = best
        heights[x:x + cw] = top
        xy[k] = x, y
        turned[k] = turn
    return xy, turned, int(heights.max())


def _window_max(table: list[np.ndarray], c: int) -> np.ndarray:
    """Maximum of table[0] over every window of c >= 1 columns: (len(table[0]) - c + 1,).

    table[j] holds the maxima over windows of 2^j columns and is extended here as needed; a
    window of c columns is the union of two windows of the largest 2^j <= c.
    """
    j = c.bit_length() - 1
    while len(table) <= j:
        half = 1 << (len(table) - 1)
        table.append(np.maximum(table[-1][:-half], table[-1][half:]))
    level, n = table[j], len(table[0]) - c + 1
    if c == 1 << j:
        return level
    return np.maximum(level[:n], level[c - (1 << j):c - (1 << j) + n])
