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
    """Where each of K charts goes in the image; the box rule is in the module docstring.

    | field       | shape  | dtype   | meaning                                                         |
    |-------------|--------|---------|-----------------------------------------------------------------|
    | `scale`     | ()     | float   | s, pixels per chart unit, the same for every chart              |
    | `offsets`   | (K, 2) | float64 | pixel (x, y) of the bounding-box minimum, after the turn        |
    | `turned`    | (K,)   | bool    | chart turned a quarter (its (w, h) swapped) before placement    |
    | `boxes`     | (K, 4) | int64   | reserved pixels (x0, y0, x1, y1), half-open, margin included    |
    | `too_small` | (K,)   | bool    | longer side under `min_pixels` pixels: will not survive          |
    """

    scale: float
    offsets: np.ndarray
    turned: np.ndarray
    boxes: np.ndarray
    too_small: np.ndarray

    def place(self, chart: np.ndarray, points: np.ndarray, sizes: np.ndarray) -> np.ndarray:
        """Pixel (x, y) of chart points: chart (N,) int ids, points (N, 2) in chart units relative
        to their chart's bounding-box minimum, sizes (K, 2) as given to `pack_charts` -> (N, 2)."""
        chart = np.asarray(chart, dtype=np.int64)
        p = np.asarray(points, dtype=np.float64)
        turned = self.turned[chart, None]
        height = np.asarray(sizes, dtype=np.float64)[chart, 1]
        p = np.where(turned, np.stack([height - p[:, 1], p[:, 0]], axis=1), p)
        return self.offsets[chart] + self.scale * p


def pack_charts(
    sizes: np.ndarray, resolution: int, gap: int = 2, margin: int = 1, min_pixels: float = 2.0
) -> Packing:
    """sizes: (K, 2) float64 (width, height) of each chart's bounding box in chart units, >= 0.

    Returns the packing at (close to) the largest scale s at which every chart's box, by the
    rule in the module docstring, fits into the resolution x resolution image. The scale is
    within SCALE_TOLERANCE of one at which the packer failed, or is the upper bound itself
    (a single chart fills the image along its longer side). Charts far below a pixel still get
    the smallest box (ceil(w s) = 1) and are flagged in `too_small`. Raises InputError (a
    ValueError) when the charts cannot fit even at that smallest size.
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

    def pack(s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        wh = np.ceil(sizes * s).astype(np.int64) + extra
        return (wh, *_skyline(wh[:, 0] + gap, wh[:, 1] + gap, side, order))

    lo, hi, h_lo, h_hi, best = 0.0, s_hi, 0, 0, None
    s, fails, last_width = s_hi, 0, np.inf
    for _ in range(_MAX_PACKINGS):
        wh, xy, turned, height = pack(s)
        if height <= side:
            lo, h_lo, best = s, height, (s, wh, xy, turned)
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
        raise RuntimeError(f"scale search for {num} charts did not converge")
    s, wh, xy, turned = best
    wh = np.where(turned[:, None], wh[:, ::-1], wh)
    return Packing(
        scale=float(s),
        offsets=(xy + margin).astype(np.float64),
        turned=turned,
        boxes=np.concatenate([xy, xy + wh], axis=1),
        too_small=sizes.max(axis=1) * s < min_pixels,
    )


def _scale_bound(sizes: np.ndarray, resolution: int, gap: int, margin: int) -> float:
    """Largest scale any packing could have: each chart's longer side must fit the image, and
    the gap-grown boxes, each at least (w s + c) x (h s + c) with c = 1 + 2 margin + gap, must
    not cover more than the (R + gap) square. The second bound is the root of
    a s^2 + b s + c0 = 0; it is <= 0 when the charts cannot fit at any scale."""
    c = 1 + 2 * margin + gap
    a = float((sizes[:, 0] * sizes[:, 1]).sum())
    b = c * float(sizes.sum())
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
