"""Shape-aware chart packing: each chart as per-column occupancy profiles at a trial scale,
placed by a skyline scan over all offsets at once (used by pack.py's `pack_charts` when it is
given the charts' triangles). Pixel and box conventions are pack.py's.

A chart that reaches no pixel centre at all at the trial scale (a sliver, or a chart far under a
pixel) would get an empty footprint and vanish from the image. It is given a seed instead: the
pixel centre nearest to the centroid of its largest triangle, which lies in its box, and the
footprint of that one pixel (grown by the rings as any other), so that the pipeline can place a
pixel of the chart there (pipeline.py, `_seed_empty_charts`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gimdiff_cli.arrays import group_offsets


# Window scans of more (profile column, position) pairs than this are done coarse to fine.
_SCAN_BUDGET = 1 << 18
# Profiles count a pixel centre as reachable when it lies within this many pixels of a triangle:
# the rasteriser snaps corners by at most 2^-(k+1) px (k >= 16 up to 8192 px images) and the
# pipeline's arithmetic differs from ours by ~1e-12 px.
_PROFILE_TOL = 1e-3


@dataclass(frozen=True, eq=False)
class Shapes:
    """Chart triangles in both orientations o = 0 (as given) and 1 (turned), in chart units, in
    the image frame (x right, y down, origin at the box minimum), corners sorted by x.

    corners[o]: (8, M) rows x0, x1, x2, y0, y1 (corner y2 is not needed) and the slopes dy/dx of
    the edges 0-2, 0-1, 1-2 (0 where vertical; scaling leaves them alone), one contiguous row
    each for fast gathers; chart: (M,) int64; areas: (K,) chart areas in chart units squared;
    seeds[o]: (2, K) x, y of the centroid of each chart's largest triangle (ties: the first) in
    the same frame, NaN for a chart without triangles.
    """

    corners: tuple[np.ndarray, np.ndarray]
    chart: np.ndarray
    areas: np.ndarray
    seeds: tuple[np.ndarray, np.ndarray]

    @staticmethod
    def build(triangles: np.ndarray, chart_of_triangle: np.ndarray, sizes: np.ndarray) -> Shapes:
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
        by_size = np.lexsort((-np.abs(cross), chart))  # stable: the first of equal triangles leads
        lead = by_size[np.r_[True, chart[by_size][1:] != chart[by_size][:-1]]] if len(chart) else by_size
        corners, seeds = [], []
        # Rows run down while v runs up (the pipeline's mapping): as given (u, h - v); turned,
        # the quarter turn (u, v) -> (h - v, u) and then the same flip: (h - v, w - u).
        for x, y in ((u, h - v), (h - v, w - u)):
            seed = np.full((2, len(sizes)), np.nan)
            seed[:, chart[lead]] = x[lead].mean(axis=1), y[lead].mean(axis=1)
            seeds.append(seed)
            order = np.argsort(x, axis=1)
            x, y = np.take_along_axis(x, order, axis=1).T, np.take_along_axis(y, order, axis=1).T
            dx, dy = x[[2, 1, 2]] - x[[0, 0, 1]], y[[2, 1, 2]] - y[[0, 0, 1]]
            slope = np.divide(dy, dx, out=np.zeros_like(dy), where=dx > 0)
            corners.append(np.ascontiguousarray(np.concatenate([x, y[:2], slope])))
        return Shapes(corners=tuple(corners), chart=chart, areas=areas, seeds=tuple(seeds))



def _profiles(
    shapes: Shapes, o: int, length: np.ndarray, s: float, margin: int, gap: int, empty: int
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

    A chart with no centre in any column gets its seed centre (module docstring) instead.

    Empty columns keep top within margin + gap of `empty` and bot of -`empty` (so top > bot).
    Returns (foot_top, foot_bot, top, bot).
    """
    tol = _PROFILE_TOL
    corners = shapes.corners[o]
    x0, x1, x2, y0, y1 = margin + s * corners[:5]  # pixel centres at integers, box minimum at 0
    col0 = np.ceil(x0 - tol)
    count = np.maximum(np.floor(x2 + tol) - col0 + 1, 0).astype(np.int64)
    tri = np.repeat(np.arange(len(x0)), count)  # one (triangle, column) pair per entry
    col = np.take(col0, tri) + group_offsets(count)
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
    reached = np.zeros(len(length), bool)
    reached[shapes.chart[np.take(tri, keep)]] = True
    bare = np.flatnonzero(~reached & np.isfinite(shapes.seeds[o][0]))
    if len(bare):  # the seed centre lies within the chart's box, so within its columns
        col_seed, row_seed = np.floor(margin + s * shapes.seeds[o][:, bare] + 0.5).astype(np.int64)
        foot_top[start[bare] + col_seed] = foot_bot[start[bare] + col_seed] = row_seed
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


def pack_profiles(
    shapes: Shapes, s: float, wh: np.ndarray, margin: int, gap: int, side: int, order: np.ndarray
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
        first[last < 0] = -1  # charts without triangles: every other one has a centre or a seed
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
