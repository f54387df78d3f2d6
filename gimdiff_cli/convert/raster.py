"""Rasterisation of packed UV triangles: which triangle holds each pixel centre, and where.

Pixel (i, j) (row i, column j) has its centre at (x, y) = (j + 0.5, i + 0.5) in the pixel
coordinates of the triangle corners (x = column, y = row, so y points down the image).

| field      | shape     | dtype   | meaning                                                       |
|------------|-----------|---------|---------------------------------------------------------------|
| `face`     | (H, W)    | int32   | triangle holding the centre (lowest index on overlap), or -1  |
| `bary`     | (H, W, 3) | float32 | barycentrics of the centre in `face`, corner order; 0 at -1   |
| `coverage` | (H, W)    | uint8   | how many triangles hold the centre, saturating at 255         |

Exactness. Corners are snapped to a grid of 2^-k px, k as large as keeps every snapped coordinate
within 2^29 (k = 19 for a 768 px image: corners move by at most 1e-6 px), and edge functions are
evaluated in int64, where they are exact (|2E| < 2^63). The inside test is then a true predicate,
so the fill rule below holds without exceptions, and barycentrics are exact ratios for the snapped
triangle (>= 0 inside, summing to 1).

Fill rule: top-left, as in Direct3D and Vulkan with y down. A centre on an edge belongs to the
triangle on the +x side of the edge, or for a horizontal edge to the one on the +y (lower) side;
that is, a triangle holds p when p + (eps, eps^2) lies strictly inside it, eps -> 0+. Triangles
that tile a region therefore hold every centre of its interior exactly once, even at shared
vertices lying on centres. Either winding is accepted; zero-area triangles hold nothing.

Method: each triangle's bounding-box rows are enumerated (np.repeat over row counts), and each
row's run of held columns is solved from the three edge functions by exact floor division, so only
held pixels are ever expanded; both levels are chunked to bound memory.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from gimdiff_cli.arrays import group_offsets

_COORD_BITS = 29  # snapped |coordinate| <= 2^29 keeps doubled edge functions below 2^63
# Chunk sizes bound the temporaries to ~100-200 MB whatever the triangles (one may cover the image).
_MAX_ROWS = 1 << 19  # (triangle, row) pairs expanded at once
_MAX_HITS = 1 << 21  # (triangle, pixel) hits expanded at once
_UNSET = np.iinfo(np.int32).max
# 8-neighbour offsets (di, dj) for growing charts.
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
_TIE_PX2 = 1e-9  # squared distances closer than this count as equal when charts compete


@dataclass(frozen=True)
class Raster:
    """Per-pixel triangle ids and barycentrics (see the module table)."""

    face: np.ndarray  # (H, W) int32, -1 where no triangle holds the centre
    bary: np.ndarray  # (H, W, 3) float32, sums to 1 where face >= 0, else 0
    coverage: np.ndarray  # (H, W) uint8; > 1 means the map is not injective there


def _chunks(sizes: np.ndarray, limit: int) -> Iterator[tuple[int, int]]:
    """Consecutive (start, stop) runs of `sizes` summing to <= limit (one item if alone larger)."""
    ends = np.cumsum(sizes)
    start = 0
    while start < len(sizes):
        base = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, base + limit, side="right")), start + 1)
        yield start, stop
        start = stop


def _check_triangles(tri_px: np.ndarray) -> np.ndarray:
    """tri_px as (F, 3, 2) float64, or ValueError naming the bad shape or first non-finite face."""
    tri = np.asarray(tri_px, dtype=np.float64)
    if tri.ndim != 3 or tri.shape[1:] != (3, 2):
        raise ValueError(f"tri_px has shape {tri.shape}, want (F, 3, 2)")
    bad = ~np.isfinite(tri).all(axis=(1, 2))
    if bad.any():
        raise ValueError(f"tri_px: {int(bad.sum())} triangles have non-finite corners, "
                         f"first is face {int(np.argmax(bad))}: {tri[np.argmax(bad)].tolist()}")
    return tri


def rasterize_triangles(tri_px: np.ndarray, height: int, width: int) -> Raster:
    """Rasterise triangles onto the centres of an H x W pixel grid with the top-left fill rule.

    tri_px: (F, 3, 2) float64 triangle corners in pixel coordinates (x = column, y = row), either
    winding. Returns a Raster of (height, width); parts of triangles outside the image are clipped.
    """
    tri = _check_triangles(tri_px)
    h, w = int(height), int(width)
    if h <= 0 or w <= 0:
        raise ValueError(f"raster size {height} x {width} must be positive")
    face = np.full(h * w, _UNSET, np.int32)
    count = np.zeros(h * w, np.int32)
    bary = np.zeros((h * w, 3), np.float32)

    # Corners as (3, F) rows per coordinate: reductions and gathers over a length-3 axis are slow.
    x, y = tri.transpose(2, 1, 0)  # (3, F) each
    lo_x, hi_x = np.minimum(np.minimum(x[0], x[1]), x[2]), np.maximum(np.maximum(x[0], x[1]), x[2])
    lo_y, hi_y = np.minimum(np.minimum(y[0], y[1]), y[2]), np.maximum(np.maximum(y[0], y[1]), y[2])
    # Drop triangles that cannot reach a centre before choosing the snap, so distant geometry
    # neither costs time nor coarsens the grid for everything else.
    tid = np.flatnonzero((hi_x >= -1) & (lo_x <= w + 1) & (hi_y >= -1) & (lo_y <= h + 1))
    if len(tid):
        extent = max(-lo_x[tid].min(), hi_x[tid].max(), -lo_y[tid].min(), hi_y[tid].max(),
                     h + 1.0, w + 1.0)
        k = int(np.floor(np.log2((2.0**_COORD_BITS - 1) / extent)))
        if k < 1:
            raise ValueError(f"tri_px has a corner at |coordinate| {extent:.4g} px near the image, "
                             f"beyond the {2 ** (_COORD_BITS - 1)} px the exact edge test supports")
        xs = np.rint(x[:, tid] * 2.0**k).astype(np.int64)  # (3, n) snapped corners
        ys = np.rint(y[:, tid] * 2.0**k).astype(np.int64)
        area2 = (xs[1] - xs[0]) * (ys[2] - ys[0]) - (ys[1] - ys[0]) * (xs[2] - xs[0])
        # Clockwise triangles (mirrored charts) are rasterised as (v0, v2, v1); their
        # barycentrics are swapped back when written.
        flipped = area2 < 0
        xs[1:, flipped] = xs[2:0:-1, flipped]
        ys[1:, flipped] = ys[2:0:-1, flipped]
        area2 = np.abs(area2)
        # Exact bounding box of the snapped triangle in pixel indices, clipped to the image.
        unit = 2.0**-k  # snapped integers times unit are exact float64 pixel coordinates
        col0 = np.ceil(np.minimum(np.minimum(xs[0], xs[1]), xs[2]) * unit - 0.5).astype(np.int64)
        col1 = np.floor(np.maximum(np.maximum(xs[0], xs[1]), xs[2]) * unit - 0.5).astype(np.int64)
        row0 = np.ceil(np.minimum(np.minimum(ys[0], ys[1]), ys[2]) * unit - 0.5).astype(np.int64)
        row1 = np.floor(np.maximum(np.maximum(ys[0], ys[1]), ys[2]) * unit - 0.5).astype(np.int64)
        col0, col1 = np.maximum(col0, 0), np.minimum(col1, w - 1)
        row0, row1 = np.maximum(row0, 0), np.minimum(row1, h - 1)
        keep = np.flatnonzero((area2 > 0) & (col0 <= col1) & (row0 <= row1))
        tid, xs, ys = tid[keep], xs[:, keep], ys[:, keep]
        area2, flipped = area2[keep], flipped[keep]
        col0, row0, col1 = col0[keep], row0[keep], col1[keep]
        n_rows = row1[keep] - row0 + 1

        # Edge m runs from corner m + 1 to corner m + 2, opposite corner m. For the (now
        # counter-clockwise) triangle E_m(p) = gx * px + gy * py + c is area2 at corner m, 0 on the
        # edge, and area2 times barycentric m in general.
        xa, ya = np.roll(xs, -1, axis=0), np.roll(ys, -1, axis=0)
        gx = ya - np.roll(ys, -2, axis=0)
        gy = np.roll(xs, -2, axis=0) - xa
        c = -(gx * xa + gy * ya)
        # Top-left rule: an edge keeps centres lying on it when E grows along +x, or along +y for a
        # horizontal edge. With F = 2E - bias, bias = 1 on the other edges, the test is F >= 0 on
        # every edge (E is an integer), and E = (F + 1) >> 1 comes back exactly.
        bias = (~((gx > 0) | ((gx == 0) & (gy > 0)))).astype(np.int64)
        half = 1 << (k - 1)  # pixel centres lie at odd multiples of half
        corner_f = 2 * (gx * ((2 * col0 + 1) * half) + gy * ((2 * row0 + 1) * half) + c) - bias
        step_x, step_y = 4 * half * gx, 4 * half * gy  # change of F per pixel right / down

        for t0, t1 in _chunks(n_rows, _MAX_ROWS):
            nr = n_rows[t0:t1]
            row_tri = np.repeat(np.arange(t0, t1), nr)  # (R,) index into the kept triangles
            di = group_offsets(nr)
            # F of the row's first bounding-box column: (3, R).
            row_f = np.repeat(corner_f[:, t0:t1], nr, axis=1) + step_y[:, row_tri] * di
            sx = step_x[:, row_tri]
            # Columns dj >= 0 of the row where all F_m + sx_m * dj >= 0, by exact floor division.
            pos, neg = sx > 0, sx < 0
            q = row_f // np.where(sx == 0, 1, np.abs(sx))
            lo = np.where(pos, -q, 0).max(axis=0)
            hi = np.where(neg, q, np.where(pos | (row_f >= 0), _UNSET, -1)).min(axis=0)
            hi = np.minimum(hi, col1[row_tri] - col0[row_tri])
            span = np.maximum(hi - lo + 1, 0)
            row_pix = (row0[row_tri] + di) * w + col0[row_tri]
            for r0, r1 in _chunks(span, _MAX_HITS):
                hit_row = np.repeat(np.arange(r0, r1), span[r0:r1])
                if not len(hit_row):
                    continue
                dj = lo[hit_row] + group_offsets(span[r0:r1])
                # Exact E_0, E_1 (N,) each; one 1-D gather per edge is twice as fast as a 2-D one.
                e0, e1 = ((np.take(row_f[m], hit_row) + np.take(sx[m], hit_row) * dj + 1) >> 1
                          for m in (0, 1))
                _accumulate(face, count, bary, row_pix[hit_row] + dj, row_tri[hit_row], tid,
                            e0, e1, area2, flipped)

    face = np.where(face == _UNSET, -1, face).reshape(h, w)
    bary = bary.reshape(h, w, 3)
    return Raster(face, bary, np.minimum(count, 255).astype(np.uint8).reshape(h, w))


def _accumulate(face: np.ndarray, count: np.ndarray, bary: np.ndarray, pix: np.ndarray,
                t: np.ndarray, tid: np.ndarray, e0: np.ndarray, e1: np.ndarray,
                area2: np.ndarray, flipped: np.ndarray) -> None:
    """Add hits (pixel `pix` (N,), kept triangle `t` (N,), edge functions `e0`, `e1` (N,)) to the
    flat outputs `face` (P,), `count` (P,) and `bary` (P, 3); E_2 = area2 - E_0 - E_1.

    Triangles arrive in increasing index across calls and a (triangle, pixel) pair only once, so
    after np.minimum.at the hit whose id equals `face` is the final lowest-index owner of its pixel.
    """
    p0 = int(pix.min())
    hits = np.bincount(pix - p0)
    count[p0:p0 + len(hits)] += hits.astype(np.int32)
    gid = tid[t].astype(np.int32)
    np.minimum.at(face, pix, gid)
    win = face[pix] == gid
    if not win.all():  # overlaps: only each pixel's owner writes barycentrics
        t, pix, e0, e1 = t[win], pix[win], e0[win], e1[win]
    a2 = area2[t]
    inv = 1.0 / a2
    fl = flipped[t]
    b1, b2 = e1 * inv, (a2 - e0 - e1) * inv
    bary[pix, 0] = e0 * inv
    bary[pix, 1] = np.where(fl, b2, b1)
    bary[pix, 2] = np.where(fl, b1, b2)


def _closest_on_triangle(tri: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest boundary point of each triangle to a point outside it.

    tri: (M, 3, 2) float64 corners; p: (M, 2). Returns (squared distance (M,) in px^2, barycentrics
    (M, 3) >= 0 summing to 1, one of them 0). Points are assumed outside (they are uncovered
    centres), so the answer is the nearest of the three clamped edge projections.
    """
    a, b = tri, np.roll(tri, -1, axis=1)  # edge m runs from corner m to corner m + 1
    d = b - a
    s = np.einsum("mek,mek->me", p[:, None] - a, d) / np.einsum("mek,mek->me", d, d)
    s = np.clip(s, 0.0, 1.0)
    gap = p[:, None] - (a + s[..., None] * d)
    dist2 = np.einsum("mek,mek->me", gap, gap)  # (M, 3)
    edge = np.argmin(dist2, axis=1)
    m = np.arange(len(p))
    s = s[m, edge]
    weights = np.zeros((len(p), 3))
    weights[m, edge] = 1.0 - s
    weights[m, (edge + 1) % 3] = s
    return dist2[m, edge], weights


def _open_edges(tri: np.ndarray, chart: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(face, m) of every edge (corner m to corner m + 1) that is not shared by exactly two
    triangles of its chart, corners matching exactly: the chart's outline, plus any edge whose
    corners happen to differ by rounding (a superset does no harm, it only costs time).

    Edges are sorted by a hash of (chart, corners) and neighbours compared in full, so a hash
    collision can only split a pair (adding its edges), never join two different edges."""
    a = tri.reshape(-1, 2)
    b = np.roll(tri, -1, axis=1).reshape(-1, 2)
    swap = (a[:, 0] > b[:, 0]) | ((a[:, 0] == b[:, 0]) & (a[:, 1] > b[:, 1]))
    # (n, 5) int64: chart and the bit patterns of the ordered corners (+ 0.0 turns -0.0 into 0.0).
    key = np.empty((len(a), 5), np.int64)
    key[:, 0] = np.repeat(chart, 3)
    key[:, 1:3] = (np.where(swap[:, None], b, a) + 0.0).view(np.int64)
    key[:, 3:5] = (np.where(swap[:, None], a, b) + 0.0).view(np.int64)
    mix = key.view(np.uint64) * np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9,
                                          0x27D4EB2F165667C5, 0x94D049BB133111EB], np.uint64)
    h = mix[:, 0] ^ mix[:, 1] ^ (mix[:, 2] >> np.uint64(7)) ^ (mix[:, 3] << np.uint64(5)) ^ (mix[:, 4] >> np.uint64(13))
    order = np.argsort(h)
    key = key[order]
    same = (key[1:] == key[:-1]).all(axis=1)
    group = np.cumsum(np.r_[True, ~same]) - 1
    edge = order[np.bincount(group)[group] != 2]
    return edge // 3, edge % 3


def _edge_band(p: np.ndarray, q: np.ndarray, reach: float, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """(edge index, flat pixel index) pairs covering every pixel of the h x w grid whose centre
    lies within `reach` of the segment p-q (p, q: (E, 2) pixel coordinates), and a few more.

    Walks the segment along its major axis: each pixel line across it gets the run of pixels
    within `reach` of the segment's part that lies within `reach` of the line's centre, so the
    work is about (length + 2 reach)(6 reach + 1) pixels per edge, whatever its direction."""
    major_y = np.abs(q[:, 1] - p[:, 1]) > np.abs(q[:, 0] - p[:, 0])
    pu, qu = np.where(major_y, p[:, 1], p[:, 0]), np.where(major_y, q[:, 1], q[:, 0])
    pv, qv = np.where(major_y, p[:, 0], p[:, 1]), np.where(major_y, q[:, 0], q[:, 1])
    u_lo, u_hi = np.minimum(pu, qu), np.maximum(pu, qu)
    n_u, n_v = np.where(major_y, h, w), np.where(major_y, w, h)  # pixel lines along u, across v
    k0 = np.maximum(np.ceil(u_lo - reach - 0.5), 0).astype(np.int64)
    k1 = np.minimum(np.floor(u_hi + reach - 0.5), n_u - 1).astype(np.int64)
    count = np.maximum(k1 - k0 + 1, 0)
    e = np.repeat(np.arange(len(p)), count)
    k = k0[e] + group_offsets(count)
    du = qu - pu
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.where(du != 0, (qv - pv) / du, 0.0)[e]
    uc = k + 0.5
    ua = np.clip(uc - reach, u_lo[e], u_hi[e])
    ub = np.clip(uc + reach, u_lo[e], u_hi[e])
    va, vb = pv[e] + slope * (ua - pu[e]), pv[e] + slope * (ub - pu[e])
    l0 = np.maximum(np.ceil(np.minimum(va, vb) - reach - 0.5), 0).astype(np.int64)
    l1 = np.minimum(np.floor(np.maximum(va, vb) + reach - 0.5), n_v[e] - 1).astype(np.int64)
    span = np.maximum(l1 - l0 + 1, 0)
    row = np.repeat(np.arange(len(e)), span)
    line = l0[row] + group_offsets(span)
    e, k, my = e[row], k[row], major_y[e[row]]
    return e, np.where(my, k * w + line, line * w + k)


def extend_boundary(
    raster: Raster, tri_px: np.ndarray, chart_of_face: np.ndarray, rings: int = 1
) -> Raster:
    """Grow every chart by `rings` 8-connected pixel rings that sample the chart's boundary.

    An uncovered pixel with covered 8-neighbours joins the chart, among those neighbours' charts,
    whose closest point to its centre is nearest, and takes that closest point (ties within
    1e-9 px^2 go to the lowest chart id, then the lowest face id): the barycentrics of the point
    on its triangle (clamped: >= 0, sum 1, one of them 0) and coverage 1. The closest point is
    over the chart's whole outline, not only the neighbours' own triangles: where a chart's
    border is made of triangles too thin to hold a pixel centre (slivers, a fine mesh at a
    coarse resolution), those triangles' closest points lie inside the chart, and a ring made of
    them would cut its border short. Each ring grows from the previous one; ring n lies within
    n sqrt(2) px of its chart, so the outline is searched that far out.
    tri_px: (F, 3, 2) corners as given to rasterize_triangles; chart_of_face: (F,) int.
    """
    tri = _check_triangles(tri_px)
    chart = np.asarray(chart_of_face)
    if not np.issubdtype(chart.dtype, np.integer):
        raise ValueError(f"chart_of_face has dtype {chart.dtype}, want integer chart ids")
    if chart.shape != (len(tri),):
        raise ValueError(f"chart_of_face has shape {chart.shape}, want ({len(tri)},) "
                         f"to match tri_px")
    if int(rings) != rings or rings < 0:
        raise ValueError(f"rings is {rings!r}, want an integer >= 0")
    face, bary, cov = raster.face.copy(), raster.bary.copy(), raster.coverage.copy()
    h, w = face.shape
    if bary.shape != (h, w, 3) or cov.shape != (h, w):
        raise ValueError(f"raster has face {face.shape}, bary {bary.shape}, coverage {cov.shape}; "
                         f"want (H, W), (H, W, 3), (H, W)")
    if face.size and face.max() >= len(tri):
        raise ValueError(f"raster.face holds triangle {int(face.max())}, but tri_px has {len(tri)}")
    if not int(rings) or not len(tri):
        return Raster(face, bary, cov)

    chart64 = chart.astype(np.int64)
    c_lo = int(chart64.min())
    c_span = int(chart64.max()) - c_lo + 1
    edge_face, edge_m = _open_edges(tri, chart64)
    edge_p, edge_q = tri[edge_face, edge_m], tri[edge_face, (edge_m + 1) % 3]
    ring_of_pixel = np.full(h * w, -1, np.int64)
    for ring in range(1, int(rings) + 1):
        padded = np.pad(face, 1, constant_values=-1)
        covered = padded >= 0
        grown = np.zeros((h, w), bool)
        for di, dj in _NEIGHBOURS:
            grown |= covered[1 + di:1 + di + h, 1 + dj:1 + dj + w]
        ii, jj = np.nonzero(grown & (face < 0))
        if not len(ii):
            break
        centre = np.stack([jj + 0.5, ii + 0.5], axis=1)
        # Candidates 1: the neighbours' own triangles, (N, 8) -1 where a neighbour is uncovered.
        cand = np.stack([padded[ii + 1 + di, jj + 1 + dj] for di, dj in _NEIGHBOURS], axis=1)
        pix, slot = np.nonzero(cand >= 0)
        f1 = cand[pix, slot].astype(np.int64)
        d1, w1 = _closest_on_triangle(tri[f1], centre[pix])
        # Candidates 2: the outline edges of the neighbours' charts within reach.
        allowed = np.unique(pix * c_span + (chart64[f1] - c_lo))
        flat = ii * w + jj
        ring_of_pixel[flat] = np.arange(len(ii))
        e, band = _edge_band(edge_p, edge_q, ring * np.sqrt(2.0) + 1e-6, h, w)
        n2 = ring_of_pixel[band]
        keep = n2 >= 0
        e, n2 = e[keep], n2[keep]
        key = n2 * c_span + (chart64[edge_face[e]] - c_lo)
        at = np.minimum(np.searchsorted(allowed, key), len(allowed) - 1)
        keep = allowed[at] == key
        e, n2 = e[keep], n2[keep]
        ring_of_pixel[flat] = -1
        a, d = edge_p[e], edge_q[e] - edge_p[e]
        dd = np.einsum("nk,nk->n", d, d)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(dd > 0, np.einsum("nk,nk->n", centre[n2] - a, d) / dd, 0.0)
        s = np.clip(s, 0.0, 1.0)
        gap = centre[n2] - (a + s[:, None] * d)
        d2 = np.einsum("nk,nk->n", gap, gap)
        w2 = np.zeros((len(e), 3))
        m = edge_m[e]
        w2[np.arange(len(e)), m] = 1.0 - s
        w2[np.arange(len(e)), (m + 1) % 3] = s
        # All candidates of every pixel; lexicographic choice (distance with a tolerance, chart
        # id, face id).
        owner = np.concatenate([pix, n2])
        fc = np.concatenate([f1, edge_face[e]])
        dist = np.concatenate([d1, d2])
        wts = np.concatenate([w1, w2])
        best = np.full(len(ii), np.inf)
        np.minimum.at(best, owner, dist)
        near = np.flatnonzero(dist <= best[owner] + _TIE_PX2)
        order = near[np.lexsort((fc[near], chart64[fc[near]], owner[near]))]
        first = order[np.r_[True, owner[order][1:] != owner[order][:-1]]]
        n = owner[first]
        face[ii[n], jj[n]] = fc[first]
        bary[ii[n], jj[n]] = wts[first]
        cov[ii[n], jj[n]] = 1
    return Raster(face, bary, cov)
