"""How closely one mesh matches another: the symmetric mean point-to-SURFACE distance that
`gimdiff convert` reports for the mesh it extracts back from a geometry image. Samples of each mesh
are measured against the other's triangles with the true closest point (Ericson, Real-Time
Collision Detection 5.1.5) and an exact nearest-triangle search, so identical meshes read exactly
0 and sub-0.1 % differences are resolved, unlike with a nearest-vertex approximation.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree

# Thin triangles are cut into slices about this many heights long (see _slice_slivers), at most
# _MAX_SLICES each; slices get longer where the pieces would exceed their budget.
_SLICE_ASPECT, _MAX_SLICES = 4.0, 256
# Triangles are grouped by bounding radius in classes this wide, so that the bound of a class (its
# largest radius) stays close to its members' own; ones under 4^-7 of the largest share a class.
_CLASS_RATIO, _MAX_CLASSES = 2.0, 14
# (point, candidate) pairs per search batch: bounds its arrays to about 70 MB.
_ROWS = 1 << 21
# Rows per kernel call: its ~40 temporaries then stay in cache (3x faster than 500k rows at once).
_CHUNK = 1 << 13
# A triangle lower than 1e-8 of its longest edge (|n|^2 < 1e-16 L^4) is degenerate: region tests
# lose all precision there, while its edges lie within that height of all its points.
_SLIVER = 1e-16
# A closest point this many ulps (of the largest coordinate involved) from its query point is the
# point itself: a sample on a triangle can only be stored rounded, a few ulps off its plane.
_SNAP_ULPS = 64


def _mesh(vertices: np.ndarray, faces: np.ndarray, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Validated (V, 3) float64 vertices and (F, 3) intp faces."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{name}: vertices have shape {v.shape}, want (V, 3)")
    if f.size == 0:
        f = f.reshape(0, 3).astype(np.intp)
    if f.ndim != 2 or f.shape[1] != 3 or f.dtype.kind not in "iu":
        raise ValueError(f"{name}: faces have shape {f.shape} and dtype {f.dtype}, want (F, 3) integers")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{name}: faces index vertices {f.min()}..{f.max()}, but there are {len(v)}")
    if not np.isfinite(v).all():
        raise ValueError(f"{name}: {np.count_nonzero(~np.isfinite(v).all(1))} vertices are not finite")
    return v, f.astype(np.intp, copy=False)


def _face_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F,) triangle areas of validated vertices and faces."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """vertices: (V, 3), faces: (F, 3) int -> total triangle area, in squared vertex units."""
    return float(_face_areas(*_mesh(vertices, faces)).sum())


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """(count, 3) float64 points uniformly distributed over the surface (area-weighted face choice,
    uniform barycentrics via the sqrt trick); deterministic for a seed; zero-area faces never chosen."""
    v, f = _mesh(vertices, faces)
    if count < 0:
        raise ValueError(f"sample count is {count}, want >= 0")
    area = _face_areas(v, f)
    live = np.flatnonzero(area > 0)
    if live.size == 0:
        raise ValueError(f"mesh of {len(f)} faces has zero area: there is no surface to sample")
    rng = np.random.default_rng(seed)
    # Inverse-CDF face choice over positive-area faces only: a zero-area face never owns an interval.
    cdf = np.cumsum(area[live])
    pick = np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right")
    face = f[live[np.minimum(pick, live.size - 1)]]
    # sqrt(r1) makes the density along the a -> (b, c) direction grow linearly, i.e. uniform in area.
    s = np.sqrt(rng.random(count))[:, None]
    r2 = rng.random(count)[:, None]
    return (1 - s) * v[face[:, 0]] + s * (1 - r2) * v[face[:, 1]] + s * r2 * v[face[:, 2]]


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Column-wise dot products of two (3, N) arrays -> (N,)."""
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]


def _closest(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The kernel of `closest_point_on_triangles` on (3, N) coordinate-major arrays, whose rows are
    contiguous: the arithmetic then runs on flat (N,) arrays, several times faster than on (N, 3)."""
    ab, ac, bc = b - a, c - a, c - b
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    ab2, ac2, bc2 = _dot(ab, ab), _dot(ac, ac), _dot(bc, bc)
    n = np.cross(ab, ac, axis=0)
    nn = _dot(n, n)
    degenerate = nn <= _SLIVER * np.maximum(np.maximum(ab2, ac2), bc2) ** 2  # also every nn == 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab, t_ac, t_bc = (np.clip(x, 0.0, 1.0) for x in (d1 / ab2, d2 / ac2, _dot(bp, bc) / bc2))
        # Ericson's tests in his order, first hit wins (np.select): vertex A, B, edge AB, vertex C,
        # edges AC, BC. The answer is a + s ab + t ac; edges use the clamped segment projection.
        regions = [(d1 <= 0) & (d2 <= 0), (d3 >= 0) & (d4 <= d3), (vc <= 0) & (d1 >= 0) & (d3 <= 0),
                   (d6 >= 0) & (d5 <= d6), (vb <= 0) & (d2 >= 0) & (d6 <= 0),
                   (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)]
        s = np.select(regions, [0.0, 1.0, t_ab, 0.0, 0.0, 1.0 - t_bc])
        t = np.select(regions, [0.0, 0.0, 0.0, 1.0, t_ac, t_bc])
        # Inside the face, project along the normal: Ericson's barycentric ratios va/(va+vb+vc)...
        # cancel catastrophically on thin triangles, the projection does not.
        face = ~np.logical_or.reduce(regions)
        q = np.where(face, p - n * (_dot(n, ap) / nn), a + s * ab + t * ac)
    if degenerate.any():
        # A degenerate triangle is (up to its tiny height) the union of its edges: take the nearest
        # edge point (the longest edge when collinear, a vertex when the corners coincide).
        pd, ad, bd, cd = p[:, degenerate], a[:, degenerate], b[:, degenerate], c[:, degenerate]
        cands = []
        for s0, s1 in ((ad, bd), (ad, cd), (bd, cd)):  # clamped projections; a zero edge gives s0
            d = s1 - s0
            t = np.divide(_dot(pd - s0, d), _dot(d, d), out=np.zeros(pd.shape[1]), where=_dot(d, d) > 0)
            cands.append(s0 + np.clip(t, 0.0, 1.0) * d)
        cands = np.stack(cands)  # (3 edges, 3, D)
        gap = ((cands - pd) ** 2).sum(axis=1)  # (3 edges, D)
        q[:, degenerate] = cands[np.argmin(gap, axis=0), :, np.arange(pd.shape[1])].T
    # The query point is its own closest point when it lies on the triangle up to rounding: this is
    # what makes a mesh read exactly 0 against itself.
    scale = np.abs(np.concatenate([p, a, b, c])).max(axis=0, initial=0.0)
    diff = p - q
    on = _dot(diff, diff) <= (_SNAP_ULPS * np.finfo(np.float64).eps * scale) ** 2
    return np.where(on, p, q)


def closest_point_on_triangles(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """points (N, 3), triangles (N, 3, 3) paired row by row -> (N, 3) the exact closest point of each
    triangle to its point (Ericson's region tests, vectorised; degenerate triangles handled: fall back
    to the closest point on their longest edge / a vertex).

    Ericson's tests (Real-Time Collision Detection 5.1.5) pick the Voronoi region (3 vertices, 3
    edges, the face); the point is then computed the stable way for its region (clamped segment
    projection, or projection along the normal). A triangle whose height is under 1e-8 of its
    longest edge counts as degenerate and gets the nearest point of its three edges, which for
    collinear corners is the point on the longest edge, and for coincident corners the vertex.
    A point within 64 ulps of its closest point is returned unchanged.
    """
    p = np.asarray(points, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or tri.shape != (len(p), 3, 3):
        raise ValueError(f"points have shape {p.shape} and triangles {tri.shape}, want (N, 3) and (N, 3, 3)")
    out = np.empty_like(p)
    for lo in range(0, len(p), _CHUNK):
        a, b, c = tri[lo:lo + _CHUNK].transpose(1, 2, 0)
        out[lo:lo + _CHUNK] = _closest(p[lo:lo + _CHUNK].T, a, b, c).T
    return out


def _piece_chunks(count: np.ndarray):
    """Yield (owner, j) for chunks of about 2^18 pieces (bounding the temporaries of building them):
    the item each piece comes from, of len(count), and its index 0 .. count[owner] - 1 there."""
    ends = np.cumsum(count)
    starts, lo = ends - count, 0
    while lo < len(count):
        hi = max(lo + 1, int(np.searchsorted(ends, starts[lo] + (1 << 18), side="right")))
        owner = np.repeat(np.arange(lo, hi), count[lo:hi])
        yield owner, np.arange(starts[lo], ends[hi - 1]) - starts[owner]
        lo = hi


def _slice_slivers(corners: np.ndarray, budget: int) -> np.ndarray:
    """(3 corners, 3, F) triangles -> (3, 3, P) triangles covering the same points, each thin one
    (longest edge over height above 2 _SLICE_ASPECT) cut across its length into slices about
    _SLICE_ASPECT heights long. A sliver's bounding sphere is as wide as the sliver is long, so
    uncut, every sliver of a fan or a long strip would be a candidate for every point nearby."""
    n_in = corners.shape[2]
    a, b, c = corners
    edge2 = np.stack([_dot(b - c, b - c), _dot(c - a, c - a), _dot(a - b, a - b)])  # opposite a, b, c
    normal = np.cross(b - a, c - a, axis=0)
    twice_area = np.sqrt(_dot(normal, normal))
    aspect = _SLICE_ASPECT
    while True:
        # Zero-area triangles stay whole: no height to slice along (every cut would be one too).
        thin = np.flatnonzero((edge2.max(axis=0) > 2 * aspect * twice_area) & (twice_area > 0))
        if thin.size == 0:
            return corners
        # Halve each at the foot of its height onto its longest edge: a flat, obtuse triangle
        # becomes two needles, and needles slice well from the apex opposite their shortest edge.
        k = np.argmax(edge2[:, thin], axis=0)
        top, u, v = (corners[(k + s) % 3, :, thin].T for s in range(3))  # (3, T) each
        uv = v - u
        foot = u + np.clip(_dot(top - u, uv) / np.maximum(_dot(uv, uv), 1e-300), 0, 1) * uv
        halves = np.concatenate([np.stack([u, foot, top]), np.stack([foot, v, top])], axis=2)
        e2 = np.stack([_dot(d, d) for d in (halves[1] - halves[2], halves[2] - halves[0], halves[0] - halves[1])])
        step = np.tile(aspect * twice_area[thin] / np.sqrt(edge2[k, thin]), 2)  # aspect heights
        with np.errstate(divide="ignore", invalid="ignore"):
            m = np.nan_to_num(np.ceil(np.sqrt(e2.max(axis=0)) / step), nan=1.0, posinf=_MAX_SLICES)
        count = 2 * np.clip(m, 1, _MAX_SLICES).astype(np.intp) - 1  # pieces per half
        if n_in - thin.size + count.sum() <= budget:
            break
        aspect *= 2  # over budget: coarser slices, fewer pieces, more work for the search
    # Piece j (0 .. 2m - 2) of a half lies between the cuts s = (j + 1) // 2 and s + 1 across it,
    # at x + (s / m)(y - x) and x + (s / m)(z - x), with x the apex opposite the shortest edge (y, z).
    apex = np.argmin(e2, axis=0)
    x, y, z = (np.take_along_axis(halves, ((apex + s) % 3)[None, None], axis=0)[0] for s in range(3))
    m = (count + 1) // 2
    out = [np.delete(corners, thin, axis=2)]
    for owner, j in _piece_chunks(count):
        t0, t1, odd = (j + 1) // 2 / m[owner], ((j + 1) // 2 + 1) / m[owner], j % 2 == 0
        xo = x[:, owner]
        dy, dz = y[:, owner] - xo, z[:, owner] - xo
        ys, ye, zs, ze = xo + t0 * dy, xo + t1 * dy, xo + t0 * dz, xo + t1 * dz
        out.append(np.stack([ys, np.where(odd, ye, ze), np.where(odd, ze, zs)]))
    return np.concatenate(out, axis=2)


def _split_large(corners: np.ndarray, budget: int) -> np.ndarray:
    """(3 corners, 3, F) -> (3, 3, P) triangles covering the same points, each one with a bounding
    radius over twice the median cut into m x m similar pieces (m = radius / 2 medians, rounded
    up): most of the surface then falls in one size class, which makes one tree serve most points."""
    centre = corners.mean(axis=0)
    radius = np.sqrt(((corners - centre) ** 2).sum(axis=1).max(axis=0))
    target = 2 * np.median(radius)
    while True:
        big = np.flatnonzero(radius > target)
        m = np.ceil(radius[big] / target).astype(np.intp)
        if big.size == 0 or corners.shape[2] - big.size + (m * m).sum() <= budget:
            break
        target *= 1.5  # over budget: bigger pieces
    if big.size == 0:
        return corners
    # Piece q of m^2 lies in row i = floor(sqrt(q)) from corner a, which holds 2i + 1 pieces,
    # alternately pointing up (even t = q - i^2) and down, between the grid points
    # P(i, j) = a + (i / m)(b - a) + (j / m)(c - b), 0 <= j <= i <= m.
    out = [np.delete(corners, big, axis=2)]
    for owner, q in _piece_chunks(m * m):
        i = np.floor(np.sqrt(q)).astype(np.intp)
        i -= i * i > q  # should sqrt round up
        u, up = (q - i * i) // 2, (q - i * i) % 2 == 0
        a, b, c = (corners[s][:, big[owner]] for s in range(3))
        ab, bc = (b - a) / m[owner], (c - b) / m[owner]
        grid = lambda i, j: a + i * ab + j * bc  # noqa: E731
        out.append(np.stack([grid(i, u), np.where(up, grid(i + 1, u), grid(i + 1, u + 1)),
                             np.where(up, grid(i + 1, u + 1), grid(i, u + 1))]))
    return np.concatenate(out, axis=2)


def _size_classes(radius: np.ndarray, area: np.ndarray) -> list[np.ndarray]:
    """Indices of triangles grouped by bounding radius (classes _CLASS_RATIO wide), largest total
    area first: samples are spread by area, so that class holds the nearest triangle of most."""
    top = radius.max()
    if top <= 0:
        return [np.arange(len(radius))]
    level = np.log(top / np.maximum(radius, top * 1e-300)) / np.log(_CLASS_RATIO)
    level = np.minimum(np.floor(level).astype(np.intp), _MAX_CLASSES - 1)
    groups = [g for g in np.split(np.argsort(level, kind="stable"), np.cumsum(np.bincount(level))[:-1]) if g.size]
    return sorted(groups, key=lambda g: -area[g].sum())


def _distances(pt: np.ndarray, corners: np.ndarray, points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M,) exact distances from points pt[:, points] to triangles corners[:, :, faces], in chunks."""
    out = np.empty(len(points))
    for lo in range(0, len(points), _CHUNK):
        here = pt[:, points[lo:lo + _CHUNK]]
        gap = here - _closest(here, *corners[:, :, faces[lo:lo + _CHUNK]])
        out[lo:lo + _CHUNK] = np.sqrt(_dot(gap, gap))
    return out


def _nearest_round(tree: cKDTree, k: int, members: np.ndarray, rad: np.ndarray, reach: float,
                   pt: np.ndarray, corners: np.ndarray, best: np.ndarray) -> np.ndarray:
    """Lower best (N,) with the k members of a class nearest to each point (by centre) that could
    come closer; returns the points not yet certified for the class. tree: over the members'
    centres; rad: (n + 1,) their radii, 0 appended for 'none found'; reach: the largest."""
    p, n, unsure = pt.T, len(members), []
    # Points go in order of best, so that each batch's common bound (a centre beyond best + reach
    # cannot hold a winner) is tight for all of it.
    order = np.argsort(best, kind="stable")
    if np.isfinite(best).all():
        # Points whose nearest centre lies beyond best + reach are done: most, for a class that
        # is not around them. One nearest neighbour each says so cheaply.
        near, _ = tree.query(p[order], k=1, distance_upper_bound=best.max() + reach)
        order = order[near - reach < best[order]]
    for lo in range(0, len(order), _ROWS // k):
        idx = order[lo:lo + _ROWS // k]
        dist, j = tree.query(p[idx], k=k, distance_upper_bound=best[idx].max() + reach)
        dist, j = dist.reshape(len(idx), k), j.reshape(len(idx), k)
        lower = dist - rad[j]  # no point of member j is closer than this
        # The lowest bound first: the best it gives lets the filter skip most of the others.
        row, first = np.arange(len(idx)), np.argmin(lower, axis=1)
        go = np.flatnonzero(lower[row, first] < best[idx])
        best[idx[go]] = np.minimum(best[idx[go]], _distances(pt, corners, idx[go], members[j[go, first[go]]]))
        live = lower < best[idx, None]
        live[row, first] = False
        rows, cols = np.nonzero(live)
        got = np.full(live.shape, np.inf)
        got[rows, cols] = _distances(pt, corners, idx[rows], members[j[rows, cols]])
        best[idx] = np.minimum(best[idx], got.min(axis=1))
        # Members not fetched have centres at least dist[:, -1] away (inf where fewer than k lie
        # within the bound), hence surfaces at least dist[:, -1] - reach away: done if >= best.
        if k < n:
            unsure.append(idx[dist[:, -1] - reach < best[idx]])
    return np.concatenate(unsure) if unsure else order[:0]


def _ball_round(tree: cKDTree, members: np.ndarray, rad: np.ndarray, reach: float, rest: np.ndarray,
                pt: np.ndarray, corners: np.ndarray, centre: np.ndarray, best: np.ndarray) -> None:
    """Lower best for points rest with every member whose centre lies within best + reach: a
    superset of the members that could come closer than best. Batches of about _ROWS candidates."""
    p = pt.T
    ball = best[rest] + reach
    counts = tree.query_ball_point(p[rest], ball, return_length=True)
    rest, ball, counts = rest[counts > 0], ball[counts > 0], counts[counts > 0]
    ends, lo = np.cumsum(counts), 0
    while lo < len(rest):
        hi = max(lo + 1, int(np.searchsorted(ends, ends[lo] - counts[lo] + _ROWS, side="right")))
        found = tree.query_ball_point(p[rest[lo:hi]], ball[lo:hi], return_sorted=False)
        flat = np.fromiter(itertools.chain.from_iterable(found), np.intp, counts[lo:hi].sum())
        owner = np.repeat(rest[lo:hi], counts[lo:hi])
        gap = p[owner] - centre[members[flat]]
        go = np.sqrt(np.einsum("ij,ij->i", gap, gap)) - rad[flat] < best[owner]
        np.minimum.at(best, owner[go], _distances(pt, corners, owner[go], members[flat[go]]))
        lo = hi


def point_to_surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) exact unsigned distance from each point to the nearest triangle of the mesh.

    points: (N, 3); vertices: (V, 3); faces: (F, 3) int, F >= 1. Same units as the input.

    Why it is exact: every point of a triangle lies within its bounding sphere (centre = centroid,
    radius r = farthest corner), so its distance to p is at least |p - centre| - r. Thin triangles
    are first cut into slices and large ones into similar pieces, which cover them (up to an ulp of
    rounding of the new corners), so that the spheres fit; then all go into size classes. In each
    class, a KD-tree over the centres gives the k nearest, whose exact distances lower the best
    value; all other members have |p - centre| >= d_k (the k-th centre distance) and r <= R (the
    class's largest radius), so none can come closer than best once d_k - R >= best. Points not
    certified so then fetch every member with |p - centre| <= best + R, a superset of those that
    could come closer. So the result is the minimum over ALL triangles of the exact distance.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points have shape {p.shape}, want (N, 3)")
    v, f = _mesh(vertices, faces)
    if len(f) == 0:
        raise ValueError("mesh has no faces: the distance to its surface is undefined")
    if not np.isfinite(p).all():
        raise ValueError(f"{np.count_nonzero(~np.isfinite(p).all(1))} points are not finite")
    best = np.full(len(p), np.inf)
    if len(p) == 0:
        return best
    corners = np.ascontiguousarray(np.ascontiguousarray(v.T)[:, f.T].transpose(1, 0, 2))  # (3, 3, F)
    # Pieces cost time to build and save candidates per point: up to 2 per face + 4 per point, and
    # 2M for slivers, whose uncut spheres can make every sliver a candidate for every point.
    budget = 2 * len(f) + 4 * len(p)
    corners = np.ascontiguousarray(_split_large(_slice_slivers(corners, max(budget, 1 << 21)), budget))
    centre = corners.mean(axis=0)
    radius = np.sqrt(((corners - centre) ** 2).sum(axis=1).max(axis=0))
    normal = np.cross(corners[1] - corners[0], corners[2] - corners[0], axis=0)
    area = 0.5 * np.sqrt(_dot(normal, normal))
    # |p - centre| and the radii carry rounding relative to the coordinates, not to the distances.
    radius += 1e-12 * max(np.abs(p).max(), np.abs(corners).max())
    pt, centre = np.ascontiguousarray(p.T), np.ascontiguousarray(centre.T)
    # All classes' nearest rounds run before any ball round, so that a point gets its best from
    # every class before it fetches whole balls, whose size grows with that best.
    classes = []
    for members in _size_classes(radius, area):
        tree = cKDTree(centre[members], balanced_tree=False)
        rad, reach = np.append(radius[members], 0.0), float(radius[members].max())
        # A point on the surface has about pi R^2 * (centres per unit area) centres within R, all
        # of which it must fetch to be certified; 2.5x that certifies most in the nearest round
        # (measured: fewer leave more points to the slower ball round, more cost every point).
        density = len(members) / max(float(area[members].sum()), 1e-300)
        k = min(len(members), int(np.clip(np.ceil(2.5 * np.pi * reach**2 * density) + 2, 4, 64)))
        rest = _nearest_round(tree, k, members, rad, reach, pt, corners, best)
        classes.append((tree, members, rad, reach, rest))
    for tree, members, rad, reach, rest in classes:
        if rest.size:
            _ball_round(tree, members, rad, reach, rest, pt, corners, centre, best)
    return best


def surface_distance(src_vertices: np.ndarray, src_faces: np.ndarray, dst_vertices: np.ndarray,
                     dst_faces: np.ndarray, samples: int = 100_000, seed: int = 0) -> dict:
    """Symmetric mean point-to-surface distance between two meshes given in the same space.

    `samples` points are drawn uniformly on each surface (src with `seed`, dst with `seed + 1`) and
    measured against the other mesh's triangles. Returns floats: "src_to_dst" and "dst_to_src"
    (mean distances, mesh units), "symmetric" ((a + b) / 2), "symmetric_pct_diag" (symmetric as % of
    the diagonal of the bounding box of the src vertices that faces use), "max_pct_diag" (the larger
    of the two 99th-percentile distances, same %), "area_ratio" (area(dst) / area(src)).
    """
    sv, sf = _mesh(src_vertices, src_faces, "src")
    dv, df = _mesh(dst_vertices, dst_faces, "dst")
    if samples < 1:
        raise ValueError(f"samples is {samples}, want >= 1")
    if len(sf) == 0 or len(df) == 0:
        raise ValueError(f"src has {len(sf)} faces and dst {len(df)}: both need at least one")
    used = sv[sf.ravel()]
    diag = float(np.linalg.norm(used.max(axis=0) - used.min(axis=0)))
    if diag == 0:
        raise ValueError("src: all face vertices coincide, its bounding-box diagonal is 0")
    a = point_to_surface_distance(sample_surface(sv, sf, samples, seed), dv, df)
    b = point_to_surface_distance(sample_surface(dv, df, samples, seed + 1), sv, sf)
    symmetric = (a.mean() + b.mean()) / 2
    return {
        "src_to_dst": float(a.mean()),
        "dst_to_src": float(b.mean()),
        "symmetric": float(symmetric),
        "symmetric_pct_diag": float(100 * symmetric / diag),
        "max_pct_diag": float(100 * max(np.percentile(a, 99), np.percentile(b, 99)) / diag),
        "area_ratio": float(_face_areas(dv, df).sum() / _face_areas(sv, sf).sum()),
    }
