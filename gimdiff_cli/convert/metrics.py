"""How closely a mesh matches another one: surface sampling, exact point-to-triangle distance and
the symmetric mean point-to-surface distance `gimdiff convert` reports for the mesh it extracts
back from a geometry image.

Distances are point-to-SURFACE: samples of one mesh against the triangles of the other, both ways,
with the true closest point on each triangle (Ericson, Real-Time Collision Detection, 5.1.5), so
identical meshes read exactly 0 and sub-0.1 % differences are resolved, unlike a nearest-vertex
approximation. The search for the nearest triangle is exact too; see `point_to_surface_distance`.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree

# Thin triangles are cut into slices about this many heights long (see _slice_slivers), into at
# most _MAX_SLICES slices each and _PIECES pieces in all (or twice the faces) before slices grow.
_SLICE_ASPECT = 4.0
_MAX_SLICES = 256
_PIECES = 1 << 21
# Triangles are grouped by bounding radius in classes this wide; the bound of a class uses its
# largest radius, so a single big triangle never inflates the search among many small ones.
_CLASS_RATIO = 4.0
# Triangles smaller than the largest by more than _CLASS_RATIO ** (_MAX_CLASSES - 1) share the last
# class: their radius is negligible there, and the number of tree queries per point stays bounded.
_MAX_CLASSES = 8
# Points queried per KD-tree call: bounds the (points, k) neighbour arrays to about 50 MB.
_ROWS = 1 << 21
# (point, triangle) rows per kernel call: its ~40 temporaries then stay in cache, which makes it
# about 3x faster than on 500k rows at once.
_CHUNK = 1 << 13
# A triangle whose height is below 1e-8 of its longest edge (|n|^2 < 1e-16 L^4) is treated as
# degenerate: its barycentric tests lose all precision there, while its edges are at most that
# height from any of its points, so the edge fallback is then the more accurate answer.
_SLIVER = 1e-16
# A closest point this many ulps (of the largest coordinate involved) from its query point is taken
# to be the point itself: a sample on a triangle can only be stored rounded, a few ulps off it.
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


def _closest_on_segments(p: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    """(3, N) closest points of segments s0 -> s1 to points p, all (3, N); a zero-length segment
    gives s0."""
    d = s1 - s0
    den = _dot(d, d)
    t = np.divide(_dot(p - s0, d), den, out=np.zeros_like(den), where=den > 0)
    return s0 + np.clip(t, 0.0, 1.0) * d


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
        cands = np.stack([_closest_on_segments(pd, s0, s1) for s0, s1 in ((ad, bd), (ad, cd), (bd, cd))])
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


def _slice_slivers(corners: np.ndarray) -> np.ndarray:
    """(3 corners, 3, F) triangles -> (3, 3, P) triangles covering exactly the same points, with each
    thin one (longest edge over height above 2 _SLICE_ASPECT) cut across its length into slices
    about _SLICE_ASPECT heights long. A sliver's bounding sphere is as wide as it is long, so
    uncut, every sliver of a fan or a long strip would be a candidate for every nearby point."""
    a, b, c = corners
    edge2 = np.stack([_dot(b - c, b - c), _dot(c - a, c - a), _dot(a - b, a - b)])  # opposite a, b, c
    normal = np.cross(b - a, c - a, axis=0)
    twice_area = np.sqrt(_dot(normal, normal))
    aspect = _SLICE_ASPECT
    while True:
        thin = np.flatnonzero(edge2.max(axis=0) > 2 * aspect * twice_area)
        if thin.size == 0:
            return corners
        # Halve each thin triangle at the foot of its height onto its longest edge: a flat, obtuse
        # one becomes two needles, which slice well from the apex opposite their shortest edge.
        k = np.argmax(edge2[:, thin], axis=0)
        top, u, v = (corners[(k + s) % 3, :, thin].T for s in range(3))  # (3, T) each
        uv = v - u
        foot = u + np.clip(_dot(top - u, uv) / np.maximum(_dot(uv, uv), 1e-300), 0, 1) * uv
        halves = np.concatenate([np.stack([u, foot, top]), np.stack([foot, v, top])], axis=2)
        step = aspect * twice_area[thin] / np.sqrt(edge2[k, thin])  # slice length: aspect heights
        sides = (halves[1] - halves[2], halves[2] - halves[0], halves[0] - halves[1])
        e2 = np.stack([_dot(d, d) for d in sides])  # (3, 2T) squared edges, opposite each corner
        with np.errstate(divide="ignore", invalid="ignore"):
            m = np.ceil(np.sqrt(e2.max(axis=0)) / np.tile(step, 2))
        m = np.clip(np.nan_to_num(m, nan=1.0, posinf=_MAX_SLICES), 1, _MAX_SLICES).astype(np.intp)
        if len(corners[0, 0]) - thin.size + (2 * m - 1).sum() > max(_PIECES, 2 * len(corners[0, 0])):
            aspect *= 2  # over budget: coarser slices, fewer pieces, the search does more work
            continue
        # Slice from the apex x opposite the shortest edge (y, z): piece j of 2m - 1 lies between
        # the cuts s = j // 2 and s + 1, at x + (s / m)(y - x) .. x + (s / m)(z - x).
        apex = np.argmin(e2, axis=0)
        x, y, z = (np.take_along_axis(halves, ((apex + s) % 3)[None, None], axis=0)[0] for s in range(3))
        owner = np.repeat(np.arange(len(m)), 2 * m - 1)
        j = np.arange(len(owner)) - np.repeat(np.cumsum(2 * m - 1) - (2 * m - 1), 2 * m - 1) + 1
        cut, odd, mm = j // 2, (j % 2).astype(bool), m[owner]
        x, y, z = x[:, owner], y[:, owner], z[:, owner]
        ys, zs = x + cut / mm * (y - x), x + cut / mm * (z - x)
        ye, ze = x + (cut + 1) / mm * (y - x), x + (cut + 1) / mm * (z - x)
        pieces = np.stack([ys, np.where(odd, ye, ze), np.where(odd, ze, zs)])
        keep = np.ones(len(corners[0, 0]), bool)
        keep[thin] = False
        return np.concatenate([corners[:, :, keep], pieces], axis=2)


def _size_classes(radius: np.ndarray) -> list[np.ndarray]:
    """Indices of triangles grouped by bounding radius (classes _CLASS_RATIO wide), most populous first."""
    top = radius.max()
    if top <= 0:
        return [np.arange(len(radius))]
    level = np.log(top / np.maximum(radius, top * 1e-300)) / np.log(_CLASS_RATIO)
    level = np.minimum(np.floor(level).astype(np.intp), _MAX_CLASSES - 1)
    order = np.argsort(level, kind="stable")
    groups = np.split(order, np.cumsum(np.bincount(level))[:-1])
    return sorted((g for g in groups if g.size), key=len, reverse=True)


def _distances(pt: np.ndarray, corners: np.ndarray, points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M,) exact distances from points pt[:, points] to triangles corners[:, :, faces], in chunks."""
    out = np.empty(len(points))
    for lo in range(0, len(points), _CHUNK):
        here = pt[:, points[lo:lo + _CHUNK]]
        gap = here - _closest(here, *corners[:, :, faces[lo:lo + _CHUNK]])
        out[lo:lo + _CHUNK] = np.sqrt(_dot(gap, gap))
    return out


def _search_class(pt: np.ndarray, corners: np.ndarray, centre: np.ndarray, members: np.ndarray,
                  reach: float, first_k: int, best: np.ndarray) -> None:
    """Lower best (N,) in place to the distance from each point to its nearest triangle among
    members, wherever that is smaller. pt: (3, N) points; corners: (3 corners, 3, F); centre:
    (F, 3); reach: the largest bounding radius in members (plus slack); first_k: candidates per
    point in the first round."""
    tree = cKDTree(centre[members], balanced_tree=False)
    n, p = len(members), pt.T
    k = min(first_k, n)
    # Round 1: the k nearest centres. Points go in order of best so far, so that each batch's
    # common bound (a centre beyond best + reach cannot hold a winner) is tight for all of it.
    order = np.argsort(best, kind="stable")
    unsure = []
    for lo in range(0, len(p), _ROWS // k):
        idx = order[lo:lo + _ROWS // k]
        dist, j = tree.query(p[idx], k=k, distance_upper_bound=best[idx].max() + reach)
        dist, j = dist.reshape(len(idx), k), j.reshape(len(idx), k)
        # Where there is no best yet, the nearest centre's triangle gives one, so that the filter
        # below (only candidates whose sphere comes closer than the best) skips most of the rest.
        first = np.isinf(best[idx])
        if first.any():
            best[idx[first]] = _distances(pt, corners, idx[first], members[j[first, 0]])
        live = dist < best[idx, None] + reach
        live[first, 0] = False
        rows, cols = np.nonzero(live)
        if rows.size:
            got = np.full(live.shape, np.inf)
            got[rows, cols] = _distances(pt, corners, idx[rows], members[j[rows, cols]])
            best[idx] = np.minimum(best[idx], got.min(axis=1))
        # Members not fetched have centres at least dist[:, -1] away (inf where fewer than k lie
        # within the bound), hence surfaces at least dist[:, -1] - reach away: done if >= best.
        if k < n:
            unsure.append(idx[dist[:, -1] < best[idx] + reach])
    # Round 2, for the rest: every member whose centre lies within best + reach, which includes
    # every member that could come closer than best; batches of about _ROWS candidates.
    rest = np.concatenate(unsure) if unsure else order[:0]
    if rest.size == 0:
        return
    radius = best[rest] + reach
    counts = tree.query_ball_point(p[rest], radius, return_length=True)
    ends = np.searchsorted(np.cumsum(counts), np.arange(_ROWS, counts.sum() + _ROWS, _ROWS), side="right")
    for lo, hi in zip(np.r_[0, ends[:-1]], np.maximum(ends, np.r_[0, ends[:-1]] + 1)):
        if lo >= len(rest):
            break
        found = tree.query_ball_point(p[rest[lo:hi]], radius[lo:hi], return_sorted=False)
        flat = np.fromiter(itertools.chain.from_iterable(found), np.intp, counts[lo:hi].sum())
        owner = np.repeat(rest[lo:hi], counts[lo:hi])
        np.minimum.at(best, owner, _distances(pt, corners, owner, members[flat]))


def point_to_surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) exact unsigned distance from each point to the nearest triangle of the mesh.

    points: (N, 3); vertices: (V, 3); faces: (F, 3) int, F >= 1. Same units as the input.

    Why it is exact: every point of a triangle lies within its bounding sphere (centre = centroid,
    radius r = farthest corner), so its distance to p is at least |p - centre| - r. Triangles are
    split into size classes (and thin ones first cut into slices that cover them exactly). In
    each class, a KD-tree over the centres gives the k nearest, whose exact distances lower the
    best value; all other members have |p - centre| >= d_k (the k-th centre distance) and r <= R
    (the class's largest radius), so none can come closer than best once d_k - R >= best. Points
    not certified so fetch every member with |p - centre| <= best + R, a superset of those that
    could come closer. The result is the minimum over ALL triangles of the exact point-triangle
    distance, whatever the mix of sizes and shapes.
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
    corners = np.ascontiguousarray(_slice_slivers(corners))
    centre = corners.mean(axis=0)
    radius = np.sqrt(((corners - centre) ** 2).sum(axis=1).max(axis=0))
    normal = np.cross(corners[1] - corners[0], corners[2] - corners[0], axis=0)
    area = 0.5 * np.sqrt(_dot(normal, normal))
    # |p - centre| and the radii carry rounding relative to the coordinates, not to the distances.
    slack = 1e-12 * max(np.abs(p).max(), np.abs(corners).max())
    pt, centre = np.ascontiguousarray(p.T), centre.T
    for members in _size_classes(radius):
        reach = float(radius[members].max()) + slack
        # A point on the surface has about pi reach^2 * (centres per unit area) centres within
        # reach, all of which it must fetch to be certified; 1.5x that certifies most in round 1.
        density = len(members) / max(float(area[members].sum()), 1e-300)
        first_k = int(np.clip(np.ceil(1.5 * np.pi * reach**2 * density) + 2, 4, 64))
        _search_class(pt, corners, centre, members, reach, first_k, best)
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
