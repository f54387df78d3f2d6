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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from gimdiff_cli.errors import InputError

# Relative precision of the scale search: stop once a fitting scale is within this of a failing one.
SCALE_TOLERANCE = 0.005
# Upper limit on packings per call; the search typically needs 4 to 8.
_MAX_PACKINGS = 60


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
    | `too_small`  | (K,)   | bool    | longer side under `min_pixels` pixels: will not survive          |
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
    smallest box (ceil(w s) = 1) and are flagged in `too_small`. Raises InputError (a ValueError)
    when the charts cannot fit even at that smallest size.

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
    shapes = None if triangles is None else _Shapes.build(triangles, chart_of_triangle, sizes)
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
        raise InputError(too_many)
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
            return _pack_shapes(shapes, s, wh, margin, gap, side, order)

        # The box layout is a valid shape layout (footprints lie in their boxes), so the search
        # starts from it and can only gain; the shape packing at the box scale anchors the secant.
        height, shaped = pack_shapes(s)
        start = (s, height, shaped) if height <= side else (s, side, layout)
        s_hi_shape = _scale_bound(sizes, resolution, gap, margin, shapes.areas)
        s, layout = _largest_scale(pack_shapes, max(s_hi_shape, s), s_min, side, too_many, start)
    xy, turned, wh, runs = layout
    if runs is None:  # boxes: each its own footprint
        k = np.repeat(np.arange(num), wh[:, 0])
        runs = np.stack([k, xy[k, 0] + _ramp(wh[:, 0]), xy[k, 1], xy[k, 1] + wh[k, 1]], axis=1)
    return Packing(
        scale=float(s),
        offsets=(xy + margin).astype(np.float64),
        turned=turned,
        boxes=np.concatenate([xy, xy + wh], axis=1),
        too_small=sizes.max(axis=1) * s < min_pixels,
        footprints=runs,
    )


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
                raise InputError(too_many)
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


# Window scans of more (profile column, position) pairs than this are done coarse to fine.
_SCAN_BUDGET = 1 << 18
# Profiles count a pixel centre as reachable when it lies within this many pixels of a triangle:
# the rasteriser snaps corners by at most 2^-(k+1) px (k >= 16 up to 8192 px images) and the
# pipeline's arithmetic differs from ours by ~1e-12 px.
_PROFILE_TOL = 1e-3


@dataclass(frozen=True, eq=False)
class _Shapes:
    """Chart triangles in both orientations o = 0 (as given) and 1 (turned), in chart units, in
    the image frame (x right, y down, origin at the box minimum), corners sorted by x.

    corners[o]: (8, M) rows x0, x1, x2, y0, y1 (corner y2 is not needed) and the slopes dy/dx of
    the edges 0-2, 0-1, 1-2 (0 where vertical; scaling leaves them alone), one contiguous row
    each for fast gathers; chart: (M,) int64; areas: (K,) chart areas in chart units squared.
    """

    corners: tuple[np.ndarray, np.ndarray]
    chart: np.ndarray
    areas: np.ndarray

    @staticmethod
    def build(triangles: np.ndarray, chart_of_triangle: np.ndarray, sizes: np.ndarray) -> _Shapes:
        tri = np.asarray(triangles, dtype=np.float64)
        chart = np.asarray(chart_of_triangle)
        if tri.ndim != 3 or tri.shape[1:] != (3, 2):
            raise ValueError(f"triangles have shape {tri.shape}, want (M, 3, 2)")
        if not np.isfinite(tri).all():
            raise ValueError("triangles contain NaN or infinite values")
        if chart.shape != (len(tri),) or not np.issubdtype(chart.dtype, np.integer):
            raise ValueError(f"chart_of_triangle has shape {chart.shape} and dtype {chart.dtype}, "
                             f"want ({len(tri)},) integer")
        if len(chart) and (chart.min() < 0 or chart.max() >= len(sizes)):
            raise ValueError(f"chart_of_triangle holds ids {chart.min()} .. {chart.max()}, "
                             f"want 0 .. {len(sizes) - 1}")
        chart = chart.astype(np.int64)
        w, h = sizes[chart, 0, None], sizes[chart, 1, None]  # (M, 1) each
        u, v = tri[..., 0], tri[..., 1]
        slack = 1e-9 * max(1.0, float(sizes.max()))  # rounding of the caller's min subtraction
        outside = ((u < -slack) | (u > w + slack) | (v < -slack) | (v > h + slack)).any(axis=1)
        if outside.any():
            i = int(np.argmax(outside))
            raise ValueError(f"triangles: {int(outside.sum())} lie outside their chart's box "
                             f"[0, w] x [0, h], first is {i} of chart {chart[i]}: {tri[i].tolist()}")
        u, v = np.clip(u, 0, w), np.clip(v, 0, h)
        cross = (u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0]) - (v[:, 1] - v[:, 0]) * (u[:, 2] - u[:, 0])
        areas = np.bincount(chart, 0.5 * np.abs(cross), minlength=len(sizes))
        corners = []
        # Rows run down while v runs up (the pipeline's mapping): as given (u, h - v); turned,
        # the quarter turn (u, v) -> (h - v, u) and then the same flip: (h - v, w - u).
        for x, y in ((u, h - v), (h - v, w - u)):
            order = np.argsort(x, axis=1)
            x, y = np.take_along_axis(x, order, axis=1).T, np.take_along_axis(y, order, axis=1).T
            dx, dy = x[[2, 1, 2]] - x[[0, 0, 1]], y[[2, 1, 2]] - y[[0, 0, 1]]
            slope = np.divide(dy, dx, out=np.zeros_like(dy), where=dx > 0)
            corners.append(np.ascontiguousarray(np.concatenate([x, y[:2], slope])))
        return _Shapes(corners=tuple(corners), chart=chart, areas=areas)


def _ramp(counts: np.ndarray) -> np.ndarray:
    """0, 1, ..., n - 1 for every n in counts, concatenated: (sum(counts),) int64."""
    return np.arange(int(counts.sum()), dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)


def _profiles(
    shapes: _Shapes, o: int, length: np.ndarray, s: float, margin: int, gap: int, empty: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-column row ranges of every chart in orientation o at scale s.

    length: (K,) profile columns per chart, its box width plus gap. Column c of chart k is entry
    start[k] + c, start = cumsum(length) - length, of the flat (sum(length),) int64 outputs, rows
    in pixels relative to the box minimum:

    * foot_top, foot_bot: the rows the chart may reach in the column (its footprint, inclusive):
      centres within _PROFILE_TOL of a triangle on the column's centre line, grown by `margin`
      rings along x and y (a ring reaches the 8-neighbours of the pixels before it);
    * top, bot: the footprint grown by `gap` on the far sides (columns to the right, rows below),
      which the skyline keeps disjoint: then any two footprints are more than gap apart.

    Empty columns keep top within margin + gap of `empty` and bot of -`empty` (so top > bot).
    Returns (foot_top, foot_bot, top, bot).
    """
    tol = _PROFILE_TOL
    corners = shapes.corners[o]
    x0, x1, x2, y0, y1 = margin + s * corners[:5]  # pixel centres at integers, box minimum at 0
    col0 = np.ceil(x0 - tol)
    count = np.maximum(np.floor(x2 + tol) - col0 + 1, 0).astype(np.int64)
    tri = np.repeat(np.arange(len(x0)), count)  # one (triangle, column) pair per entry
    col = np.take(col0, tri) + _ramp(count)
    x0, x1, x2, y0, y1 = (np.take(a, tri) for a in (x0, x1, x2, y0, y1))
    s02, s01, s12 = (np.take(a, tri) for a in corners[5:])
    # The triangle's rows over the strip |x - col| <= tol: its extremes lie where the strip's
    # sides cut the two chains from the leftmost to the rightmost corner (the long edge 0-2 and
    # the edges 0-1, 1-2), or at the middle corner when that lies inside the strip.
    y_min = y_max = None
    for side_x in (col - tol, col + tol):
        at = np.minimum(np.maximum(side_x, x0), x2)
        long = y0 + (at - x0) * s02
        chain = np.where(at <= x1, y0 + (at - x0) * s01, y1 + (at - x1) * s12)
        low, high = np.minimum(long, chain), np.maximum(long, chain)
        y_min = low if y_min is None else np.minimum(y_min, low, out=y_min)
        y_max = high if y_max is None else np.maximum(y_max, high, out=y_max)
    middle = np.abs(x1 - col) <= tol
    y_min[middle] = np.minimum(y_min[middle], y1[middle])
    y_max[middle] = np.maximum(y_max[middle], y1[middle])
    row0, row1 = np.ceil(y_min - tol), np.floor(y_max + tol)
    keep = np.flatnonzero(row0 <= row1)  # pairs whose strip holds no pixel centre add nothing
    start = np.cumsum(length) - length
    flat = np.take(start[shapes.chart], np.take(tri, keep)) + np.take(col, keep).astype(np.int64)
    foot_top = np.full(int(length.sum()), empty, dtype=np.int64)
    foot_bot = np.full(int(length.sum()), -empty, dtype=np.int64)
    np.minimum.at(foot_top, flat, np.take(row0, keep).astype(np.int64))
    np.maximum.at(foot_bot, flat, np.take(row1, keep).astype(np.int64))
    # Rings: centres are in columns margin .. width - 1 - margin of the box, so the sideways
    # growth stays inside each chart's own columns; empty columns stay far beyond any row.
    foot_top = _shifted(foot_top, range(-margin, margin + 1), np.minimum) - margin
    foot_bot = _shifted(foot_bot, range(-margin, margin + 1), np.maximum) + margin
    # The gap growth reaches into the chart's last `gap` columns, which the footprint never uses.
    top = _shifted(foot_top, range(0, gap + 1), np.minimum)
    bot = _shifted(foot_bot, range(0, gap + 1), np.maximum) + gap
    return foot_top, foot_bot, top, bot


def _shifted(a: np.ndarray, shifts: range, op) -> np.ndarray:
    """op over a[i - d] for every d in shifts (missing entries ignored): (len(a),) like a."""
    out = a.copy()
    for d in shifts:
        if 0 < d < len(a):
            out[d:] = op(out[d:], a[:-d])
        elif 0 < -d < len(a):
            out[:d] = op(out[:d], a[-d:])
    return out


def _pack_shapes(
    shapes: _Shapes, s: float, wh: np.ndarray, margin: int, gap: int, side: int, order: np.ndarray
) -> tuple[int, tuple]:
    """Skyline packing of the charts' shapes at scale s; wh: (K, 2) box sides (unturned) in px.

    The skyline holds, per column of the (side)-wide strip, the first row not yet taken. A chart
    in a given orientation, with gap-grown profile rows top[c] .. bot[c] (relative to its box),
    may rest at x0 where y0 = max(0, max_c(skyline[x0 + c] - top[c])); it goes to the lowest such
    y0 of either orientation (ties: the lowest highest row, then unturned, then leftmost), and the
    skyline becomes y0 + bot[c] + 1 in its columns. Space under a chart's top profile is given
    up, as is the space under a box in the box skyline. All candidate x0 are scanned at once on
    a strided view (`_lowest`). Returns (height, layout): height = lowest box bottom plus the
    gap (so that it fits when <= side, with every box inside the image), layout (xy, turned,
    box sides after the turn, footprint runs) as `pack_charts` uses it.
    """
    # Small integers make the window scans below 3x faster than int64. Rows stay below `cap`
    # (a failed packing saturates there, far above side) so that nothing overflows.
    dtype = np.int16 if 2 * side < 2**13 else np.int32
    empty = int(np.iinfo(dtype).max) // 2
    cap = empty - 1
    num = len(wh)
    profiles, meta = [], []
    for o in (0, 1):
        length = wh[:, o] + gap  # box width in this orientation, plus the gap
        foot_top, foot_bot, top, bot = _profiles(shapes, o, length, s, margin, gap, empty)
        start = np.cumsum(length) - length
        # The occupied columns of every chart, [first, last), so that windows skip the rest.
        idx = np.flatnonzero(top <= bot)  # empty columns keep top near +empty, bot near -empty
        k = np.repeat(np.arange(num), length)[idx]
        first, last, peak = np.full(num, side), np.full(num, -1), np.full(num, -1)
        np.minimum.at(first, k, idx - start[k])
        np.maximum.at(last, k, idx - start[k] + 1)
        np.maximum.at(peak, k, bot[idx])
        first[last < 0] = -1  # charts with no pixel centre at all
        profiles.append((top.astype(dtype), bot.astype(dtype), foot_top, foot_bot, start, length))
        # Python ints per chart: numpy scalars are slow in the loop below.
        meta.append(np.stack([side - length + 1, first, last, start + first, peak], axis=1).tolist())
    # The skyline is the first `side` entries of a longer buffer, so that one strided view
    # holds every window: row c of `rows` is skyline[c:], and rows[a:b, :n] lists the rows
    # under columns a .. b - 1 of a chart for all n candidate x0 at once (reads stay < side).
    buffer = np.zeros(2 * side, dtype=dtype)
    skyline = buffer[:side]
    rows = np.lib.stride_tricks.as_strided(buffer, (side, side), (buffer.itemsize,) * 2, writeable=False)
    xy = np.zeros((num, 2), dtype=np.int64)
    turned = np.zeros(num, dtype=bool)
    height = 0
    for k in order.tolist():
        best = None
        for o in (0, 1):
            n, a, b, at, peak = meta[o][k]  # candidates, occupied columns [a, b), flat index of a
            if n <= 0:
                continue
            if a < 0:  # nothing to reserve: any place will do
                key, x = (0, 0, o), 0
            else:
                x, y = _lowest(rows[a:b], profiles[o][0][at:at + b - a, None], n)
                key = (y, y + peak, o)
            if best is None or key < best[0]:
                best = (key, x)
        if best is None:
            return np.iinfo(np.int64).max, ()
        (y, _, o), x = best
        n, a, b, at, _ = meta[o][k]
        if a >= 0:
            cols = skyline[x + a:x + b]
            np.maximum(cols, profiles[o][1][at:at + b - a] + dtype(min(y, cap) + 1), out=cols)
            np.minimum(cols, cap, out=cols)
        xy[k] = x, y
        turned[k] = bool(o)
        height = max(height, y + int(wh[k, 1 - o]))
    # Footprint runs (chart, x, y0, y1) of the chosen orientations, for `Packing.footprints`.
    runs = []
    for o, (_, _, foot_top, foot_bot, start, length) in enumerate(profiles):
        k = np.repeat(np.arange(num), length)
        pick = np.flatnonzero((turned[k] == bool(o)) & (foot_top <= foot_bot))
        k = k[pick]
        runs.append(np.stack([k, xy[k, 0] + pick - start[k], xy[k, 1] + foot_top[pick],
                              xy[k, 1] + foot_bot[pick] + 1], axis=1))
    runs = np.concatenate(runs)
    runs = runs[np.lexsort((runs[:, 1], runs[:, 0]))]
    return height + gap, (xy, turned, np.where(turned[:, None], wh[:, ::-1], wh), runs)


def _lowest(rows: np.ndarray, top: np.ndarray, n: int) -> tuple[int, int]:
    """Lowest resting place of a profile: rows (L, >= n) view, rows[c, x] = skyline[x + c] for the
    profile's columns; top (L, 1) -> (x0, y0), the leftmost x0 < n of the lowest
    y0 = max(0, max_c(rows[c, x0] - top[c])).

    A scan costs L n; beyond _SCAN_BUDGET (large charts in large images) every d-th x0 is scanned
    and then the 2 d - 1 around the best, so that a chart may miss a lower place by < d columns.
    """
    step = -(-top.size * n // _SCAN_BUDGET)  # ceil
    lo, hi = 0, n
    if step > 1:
        coarse = (rows[:, :n:step] - top).max(axis=0)
        np.maximum(coarse, 0, out=coarse)
        best = int(coarse.argmin()) * step
        lo, hi = max(best - step + 1, 0), min(best + step, n)
    ground = (rows[:, lo:hi] - top).max(axis=0)
    np.maximum(ground, 0, out=ground)  # so that argmin is the leftmost lowest
    x = int(ground.argmin())
    return lo + x, int(ground[x])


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
