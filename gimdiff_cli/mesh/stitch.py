"""Closing the cracks between charts (the paper's first limitation): zippering chart seams.

Every chart of a GIM is triangulated on its own, so where two charts meet in 3D their border
vertices sit side by side, sampled independently: a crack, or (where both borders follow the same
3D curve, as `gimdiff convert` writes them) T-junctions. Sander et al. (2003) zipper such
boundaries; here the border vertices of each side are made vertices of the other:

1. border vertices are those on an edge used by one face of their part; the other side of a
   border vertex is every other part, and its own part where that lies more than
   SELF_SEAM_PIXELS away in the image (a chart wrapped round a cylinder meets itself);
2. every border vertex within the tolerance of a border edge of the other side moves halfway
   towards its closest point there, so that both sides of a crack meet on one line;
3. pairs of border vertices that are then each other's nearest on the other side within MERGE
   spacings go to their midpoint; every other border vertex within the tolerance of the other
   side's border goes onto it: onto an edge's end where its closest point lies within MERGE
   spacings of one (one hop, onto that end's final position, so snapping never chains along a
   seam), else the edge is split there: the face on the edge becomes a fan, and the new vertex
   takes the border vertex's position and the UV interpolated along the edge.

So both sides of a seam end up with the same vertices at the same positions, and welded, every
seam edge is shared by one face of each side. Guards: a move that would turn a face by 90 degrees
or more, or squash it to no area, is taken back (with its partner's), and a fan with such a
triangle is not made; faces that a move collapses onto an edge of their own border are dropped;
where the welded result would have an edge used by more than two faces, the edge keeps two
(those stitching did not change first, then by part) and the moves and fans of the others are
taken back, and the zipper runs again. Vertices that no face uses are then removed. Parts stay
separate nodes whose seams coincide; closed parts are never touched.

The tolerance adapts to the mesh: CRACK_FACTOR times the lower quartile of the distances from
border vertices to the other side's border (those within TOLERANCE spacings), kept between
EXACT and TOLERANCE spacings. A converted GIM's seams are sampled exactly on both sides (quartile
0: the tolerance is EXACT, and only T-junctions are closed); a larger gap in it is a gap in the
surface (a chart too thin for the resolution, separate pieces that only come close), and closing
it costs accuracy. A generated GIM's cracks are 0.4-0.9 spacings wide everywhere (quartile
0.4-0.6: the tolerance is TOLERANCE). docs/mesh.md has the measurements.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from gimdiff_cli.arrays import group_offsets
from gimdiff_cli.mesh.neighbours import pairs_within
from gimdiff_cli.mesh.normals import DEGENERATE_HEIGHT, degenerate_faces, face_normals
from gimdiff_cli.mesh.parts import MeshPart, MeshParts

# Two border vertices of one chart are a seam (not neighbours along its border) only when they
# lie this many pixels apart in the image.
SELF_SEAM_PIXELS = 4.0
# The largest snapping distance, in median edge lengths (the GIM's pixel spacing on the surface).
TOLERANCE = 1.5
# The smallest: seams sampled exactly on both sides need no more (median edge lengths).
EXACT = 0.1
# The adaptive tolerance: this many times the lower quartile of the crack widths.
CRACK_FACTOR = 4.0
# Border vertices this close (median edge lengths, and at most the tolerance) to one another are
# one point: they merge, and a border vertex whose closest point on the other side lies this
# close to an edge's end goes onto that end instead of splitting the edge into a sliver.
MERGE = 0.25


def boundary_vertices(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """(F, 3) faces -> sorted ids of vertices on edges that only one face uses."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    key = edges[:, 0].astype(np.int64) * num_vertices + edges[:, 1]
    uniq, counts = np.unique(key, return_counts=True)
    single = uniq[counts == 1]
    return np.unique(np.concatenate([single // num_vertices, single % num_vertices]))


def spacing(mesh: MeshParts) -> float:
    """Median edge length over all parts: the sampling step of a GIM's surface."""
    lengths = [np.linalg.norm(p.vertices[p.faces[:, 1]] - p.vertices[p.faces[:, 0]], axis=1) for p in mesh.parts if len(p.faces)]
    return float(np.median(np.concatenate(lengths))) if lengths else 0.0


def stitch(mesh: MeshParts, tolerance: float | None = None) -> MeshParts:
    """Zipper the seams between parts (module docstring). tolerance: 3D distance; default
    adaptive (module docstring). Returns a new MeshParts with normals cleared (recompute them);
    parts keep their names, order and chart ids (a part whose every face the zipper took is
    dropped)."""
    if not mesh.parts or (len(mesh.parts) < 2 and mesh.texture is None):
        return mesh  # one part and no image coordinates: no seam can be told from a border
    step = spacing(mesh)
    reach = TOLERANCE * step if tolerance is None else float(tolerance)
    if reach <= 0:
        return mesh
    seams = _Seams(mesh, step)
    ids = seams.borders.vertex
    if len(ids) < 2:
        return mesh
    edge, t = seams.nearest_edges(seams.points, ids, reach)
    ids, edge, t = ids[edge >= 0], edge[edge >= 0], t[edge >= 0]
    if not len(ids):
        return mesh
    closest = seams.on_edge(seams.points, edge, t)
    gap = np.linalg.norm(closest - seams.points[ids], axis=1)
    tol = reach
    if tolerance is None:
        tol = step * float(np.clip(CRACK_FACTOR * np.percentile(gap, 25) / step, EXACT, TOLERANCE))
    near = gap <= tol
    target = seams.points.copy()
    target[ids[near]] = 0.5 * (seams.points[ids[near]] + closest[near])
    keep = np.ones(len(seams.points), bool)  # the vertices that may move
    blocked = np.zeros(len(seams.faces), bool)  # the faces that may not become fans
    moves = _moves(seams, target, tol, keep)
    while True:
        zipped = _fans(seams, *moves, blocked)
        part = seams.part_of[zipped.faces[:, 2]]  # a fan's third vertex is of its face's part
        bad = _crowding_faces(zipped.points, zipped.faces, zipped.changed, part)
        f = zipped.faces[bad]
        undo = np.unique(f[(f < len(keep)) & zipped.moved[np.minimum(f, len(keep) - 1)]])
        fans = np.unique(zipped.origin[bad & zipped.fan])
        if not (keep[undo].any() or (~blocked[fans]).any()):
            break  # clean, or nothing left to take back
        blocked[fans] = True
        if keep[undo].any():  # the moves change: find the partners again
            keep[undo] = False
            moves = _moves(seams, target, tol, keep)
    return replace(mesh, parts=_assemble(mesh, seams, zipped))


@dataclass
class _Borders:
    """The parts' border edges in one index space (parts concatenated).

    edge: (E, 2) vertex ids in their face's winding; face: (E,) the face; opposite: (E,) its third
    vertex; vertex: (B,) the vertices on border edges; pixel: (V, 2) every vertex's image position
    in pixels, or None without UVs."""

    edge: np.ndarray
    face: np.ndarray
    opposite: np.ndarray
    vertex: np.ndarray
    pixel: np.ndarray | None


@dataclass
class _Zipped:
    """One run of the zipper: points (V', 3) (the original vertices, moved, then the new ones),
    faces (F', 3) into them, origin (F',) the face each comes from, fan (F',) whether it is a
    triangle of a fan, changed (F',) whether it is a fan triangle or has a moved corner, moved
    (V,) whether each original vertex moved, and the new vertices' edges and parameters along
    them (for their UVs)."""

    points: np.ndarray
    faces: np.ndarray
    origin: np.ndarray
    fan: np.ndarray
    changed: np.ndarray
    moved: np.ndarray
    new_edge: np.ndarray
    new_t: np.ndarray


def _borders(mesh: MeshParts, faces: np.ndarray, num_vertices: int) -> _Borders:
    """Border edges of the concatenated parts (faces (F, 3) global ids; parts share no vertex)."""
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    _, inverse, counts = np.unique(_edge_keys(directed, num_vertices), return_inverse=True, return_counts=True)
    single = np.flatnonzero(counts[inverse.ravel()] == 1)
    face, slot = np.divmod(single, 3)
    pixel = None
    if mesh.texture is not None and all(p.uv is not None for p in mesh.parts):
        h, w = mesh.texture.shape[:2]
        pixel = np.concatenate([p.uv for p in mesh.parts]).astype(np.float64) * [w, h]
    edge = directed[single]
    return _Borders(edge=edge, face=face, opposite=faces[face, (slot + 2) % 3], vertex=np.unique(edge), pixel=pixel)


def _edge_keys(edges: np.ndarray, num_vertices: int) -> np.ndarray:
    """(E, 2) vertex ids -> (E,) int64 keys equal for the same undirected edge."""
    lo, hi = np.minimum(edges[:, 0], edges[:, 1]), np.maximum(edges[:, 0], edges[:, 1])
    return lo.astype(np.int64) * num_vertices + hi


def _other_side(part_of: np.ndarray, pixel: np.ndarray | None, i: np.ndarray, j: np.ndarray,
                j_pixel: np.ndarray | None = None) -> np.ndarray:
    """(N,) whether points j (vertex ids; at image positions j_pixel if given) lie on the other
    side of a seam from vertices i: another part, or far enough away in their own part's image."""
    other = part_of[i] != part_of[j]
    if pixel is not None:
        pj = pixel[j] if j_pixel is None else j_pixel
        other |= np.linalg.norm(pixel[i] - pj, axis=1) > SELF_SEAM_PIXELS
    return other


def _merge_pairs(points: np.ndarray, part_of: np.ndarray, borders: _Borders, radius: float) -> np.ndarray:
    """(V,) each border vertex's partner: the other-side border vertex within radius that is its
    nearest and of which it is the nearest (mutual), else -1."""
    ids = borders.vertex
    q, p, _ = pairs_within(points[ids], points[ids], radius)  # sorted by query, then distance
    me, nb = ids[q], ids[p]
    ok = nb != me
    ok[ok] = _other_side(part_of, borders.pixel, me[ok], nb[ok])
    me, nb = me[ok], nb[ok]
    first = np.r_[True, me[1:] != me[:-1]] if len(me) else np.zeros(0, bool)
    nearest = np.full(len(points), -1, np.int64)
    nearest[me[first]] = nb[first]
    mutual = (nearest >= 0) & (nearest[np.maximum(nearest, 0)] == np.arange(len(points)))
    return np.where(mutual, nearest, -1)


def _nearest_edges(points: np.ndarray, part_of: np.ndarray, borders: _Borders, query: np.ndarray,
                   tol: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """For border vertices `query` (Q,) at positions points (V, 3): the nearest border edge on
    their other side within tol -> (edge index (Q,) or -1, parameter t (Q,) of the closest point
    along it, 0 at the edge's first vertex).

    Candidates come from samples along every border edge no further than `step` apart, so a point
    within tol of an edge lies within tol + step / 2 of one of its samples."""
    edge_out = np.full(len(query), -1, np.int64)
    t_out = np.zeros(len(query))
    if not len(query) or not len(borders.edge):
        return edge_out, t_out
    p0, p1 = points[borders.edge[:, 0]], points[borders.edge[:, 1]]
    length = np.linalg.norm(p1 - p0, axis=1)
    count = np.minimum(np.maximum(np.ceil(length / max(step, 1e-30)), 1), 1 << 12).astype(np.int64)
    owner = np.repeat(np.arange(len(p0)), count)
    frac = (group_offsets(count) + 0.5) / count[owner]
    samples = p0[owner] + frac[:, None] * (p1 - p0)[owner]
    r, c, _ = pairs_within(points[query], samples, tol + 0.5 * step * 1.001)
    e, qv = owner[c], query[r]
    d = p1[e] - p0[e]
    dd = np.einsum("ij,ij->i", d, d)
    t = np.clip(np.einsum("ij,ij->i", points[qv] - p0[e], d) / np.where(dd > 0, dd, 1), 0.0, 1.0)
    gap = np.linalg.norm(points[qv] - (p0[e] + t[:, None] * d), axis=1)
    near_pixel = None
    if borders.pixel is not None:
        a, b = borders.pixel[borders.edge[e, 0]], borders.pixel[borders.edge[e, 1]]
        near_pixel = a + t[:, None] * (b - a)
    ok = (gap <= tol) & _other_side(part_of, borders.pixel, qv, borders.edge[e, 0], near_pixel)
    r, e, t, gap = r[ok], e[ok], t[ok], gap[ok]
    if not len(r):
        return edge_out, t_out
    order = np.lexsort((e, gap, r))  # the nearest edge of each query (lowest edge id on a tie)
    r, e, t = r[order], e[order], t[order]
    first = np.r_[True, r[1:] != r[:-1]]
    edge_out[r[first]] = e[first]
    t_out[r[first]] = t[first]
    return edge_out, t_out


class _Seams:
    """A mesh's parts in one index space, and what the zipper's steps share: points (V, 3)
    float64 and faces (F, 3) int64 (parts concatenated; parts share no vertex), part_of (V,),
    borders, normals (F, 3) of the faces before stitching, step (the median edge length) and tiny
    (doubled areas at most this are degenerate)."""

    def __init__(self, mesh: MeshParts, step: float):
        sizes = np.array([len(p.vertices) for p in mesh.parts])
        offsets = np.r_[0, np.cumsum(sizes)[:-1]]
        self.part_of = np.repeat(np.arange(len(mesh.parts)), sizes)
        self.points = np.concatenate([p.vertices for p in mesh.parts]).astype(np.float64)
        self.faces = np.concatenate([p.faces.astype(np.int64) + o for p, o in zip(mesh.parts, offsets)])
        self.borders = _borders(mesh, self.faces, len(self.points))
        self.normals = face_normals(self.points, self.faces).astype(np.float64)
        self.step = step
        self.tiny = DEGENERATE_HEIGHT * step * step
        self._border_key = np.sort(_edge_keys(self.borders.edge, len(self.points)))

    def on_edge(self, points: np.ndarray, edge: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(N, 3) the points at parameters t (N,) along border edges `edge` (N,)."""
        p0, p1 = points[self.borders.edge[edge, 0]], points[self.borders.edge[edge, 1]]
        return p0 + t[:, None] * (p1 - p0)

    def nearest_edges(self, points: np.ndarray, query: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
        """_nearest_edges over these borders at vertex positions `points`."""
        return _nearest_edges(points, self.part_of, self.borders, query, tol, self.step)

    def turned(self, points: np.ndarray, faces: np.ndarray, before: np.ndarray) -> np.ndarray:
        """(N,) faces (N, 3) over points that have turned by 90 degrees or more from the normals
        `before` (N, 3), or that are degenerate."""
        after = face_normals(points, faces).astype(np.float64)
        return (np.einsum("ij,ij->i", after, before) <= 0) | (np.linalg.norm(after, axis=1) <= self.tiny)

    def settle(self, propose, dependents, start: np.ndarray | None = None) -> np.ndarray:
        """The positions propose(keep) -> (V, 3) gives, keep (V,) bool marking the vertices whose
        moves stand, with moves taken back until no face has turned from its normal before
        stitching or lost its area (self.turned), except faces collapsed onto an edge of their own
        border (dropped later). dependents(undo (V,) bool) adds the moves that go with those taken
        back; start: the positions moves are measured from (default: the originals). Each round
        takes back at least one move, so this ends."""
        start = self.points if start is None else start
        keep = np.ones(len(self.points), bool)
        while True:
            out = propose(keep)
            moved = np.any(out != start, axis=1)
            touched = np.flatnonzero(moved[self.faces].any(axis=1))
            f = self.faces[touched]
            bad = touched[self.turned(out, f, self.normals[touched]) & ~self._collapsed_on_border(out, f)]
            if not len(bad):
                return out
            undo = np.zeros(len(keep), bool)
            undo[self.faces[bad].ravel()] = True
            keep &= ~dependents(undo & moved & keep)

    def _collapsed_on_border(self, out: np.ndarray, f: np.ndarray) -> np.ndarray:
        """(len(f),) faces two of whose corners now coincide where the edge between them is a border."""
        key = self._border_key
        hit = np.zeros(len(f), bool)
        for a, b in ((0, 1), (1, 2), (2, 0)):
            k = _edge_keys(f[:, [a, b]], len(self.points))
            at = np.minimum(np.searchsorted(key, k), len(key) - 1)
            hit |= np.all(out[f[:, a]] == out[f[:, b]], axis=1) & (key[at] == k)
        return hit


def _moves(seams: _Seams, target: np.ndarray, tol: float, keep: np.ndarray):
    """Steps 2 and 3 of the module docstring up to the fans, with no move for the vertices ~keep
    (V,); target: (V, 3) the halfway positions of step 2 -> (final positions (V, 3), and the
    border vertices src (N,) to go into the edges `edge` (N,) at parameters t (N,))."""
    original = seams.points
    halfway = np.where(keep[:, None], target, original)
    points = seams.settle(lambda k: np.where(k[:, None], halfway, original), lambda undo: undo)
    ids = seams.borders.vertex
    merge = min(MERGE * seams.step, tol)
    pair = _merge_pairs(points, seams.part_of, seams.borders, merge)
    pair[~keep | ~keep[np.maximum(pair, 0)]] = -1
    pair[pair[np.maximum(pair, 0)] < 0] = -1  # both sides of a pair or neither
    single = ids[pair[ids] < 0]
    edge, t = seams.nearest_edges(points, single, tol)
    src, edge, t = single[edge >= 0], edge[edge >= 0], t[edge >= 0]
    ends = seams.borders.edge[edge]
    length = np.linalg.norm(points[ends[:, 1]] - points[ends[:, 0]], axis=1)
    to_end = np.stack([t * length, (1 - t) * length], axis=1)
    snap = to_end.min(axis=1) <= merge
    onto = np.full(len(points), -1, np.int64)
    go = snap & keep[src]
    onto[src[go]] = ends[go, np.argmin(to_end[go], axis=1)]

    def propose(k: np.ndarray) -> np.ndarray:
        out = points.copy()
        m = np.flatnonzero((pair >= 0) & k)
        out[m] = 0.5 * (points[m] + points[pair[m]])
        s = np.flatnonzero((onto >= 0) & k)
        out[s] = out[onto[s]]  # one hop: onto the target's merged position, never its own snap
        return out

    def dependents(undo: np.ndarray) -> np.ndarray:
        # A merge is taken back on both sides, and with it every snap onto either.
        undo = undo.copy()
        undo[pair[undo & (pair >= 0)]] = True
        return undo | ((onto >= 0) & undo[np.maximum(onto, 0)])

    final = seams.settle(propose, dependents, start=points)
    into = ~snap
    return final, src[into], edge[into], t[into]


def _fans(seams: _Seams, points: np.ndarray, src: np.ndarray, edge: np.ndarray, t: np.ndarray,
          blocked: np.ndarray) -> _Zipped:
    """Border edges split where the other side's border vertices src lie on them (at parameters t
    along edges `edge`): the face on a split edge (unless blocked) becomes a fan, made only where
    none of its triangles turns from the face or is degenerate. points: (V, 3) final positions."""
    borders, faces = seams.borders, seams.faces
    if not len(src):
        return _fans_of(seams, points, src, edge, t, blocked)
    # One new vertex per (edge, position): coincident border vertices of one side share it.
    order = np.lexsort((*points[src].T[::-1], edge))
    src, edge, t = src[order], edge[order], t[order]
    distinct = np.r_[True, (edge[1:] != edge[:-1]) | np.any(points[src[1:]] != points[src[:-1]], axis=1)]
    src, edge, t = src[distinct], edge[distinct], t[distinct]
    # A face splits along one border edge only: where several of its edges take vertices, the
    # one that takes most.
    face = borders.face[edge]
    per_edge = np.bincount(edge, minlength=len(borders.edge))
    order = np.lexsort((-per_edge[edge], face))
    first = order[np.r_[True, face[order][1:] != face[order][:-1]]]
    best = np.full(len(faces), -1, np.int64)
    best[face[first]] = edge[first]
    order = np.flatnonzero((best[face] == edge) & ~blocked[face])
    order = order[np.lexsort((t[order], edge[order]))]
    return _fans_of(seams, points, src[order], edge[order], t[order], blocked)


def _fans_of(seams: _Seams, points: np.ndarray, src: np.ndarray, edge: np.ndarray, t: np.ndarray,
             blocked: np.ndarray) -> _Zipped:
    """_fans once the new vertices are chosen: src, edge, t sorted by edge, then by t; at most
    one split edge per face."""
    borders, faces = seams.borders, seams.faces
    face = borders.face[edge]
    # Fans (u, s1, w), (s1, s2, w), ..., (sk, v, w) for the edge u -> v and its face's third vertex w.
    u, v, w = borders.edge[edge, 0], borders.edge[edge, 1], borders.opposite[edge]
    new = len(points) + np.arange(len(src))
    first = np.diff(edge, prepend=-1) != 0  # edge ids are >= 0
    last = np.diff(edge, append=-1) != 0
    fans = np.concatenate([np.stack([np.where(first, u, np.r_[-1, new[:-1]]), new, w], axis=1),
                           np.stack([new[last], v[last], w[last]], axis=1)])
    fan_face = np.concatenate([face, face[last]])
    all_points = np.concatenate([points, points[src]])
    bad = np.zeros(len(faces), bool)
    bad[fan_face[seams.turned(all_points, fans, seams.normals[fan_face])]] = True
    made = ~bad[fan_face]
    split = np.zeros(len(faces), bool)
    split[fan_face[made]] = True
    kept = np.flatnonzero(~split)
    moved = np.any(points != seams.points, axis=1)
    return _Zipped(
        points=all_points, faces=np.concatenate([faces[kept], fans[made]]),
        origin=np.concatenate([kept, fan_face[made]]),
        fan=np.r_[np.zeros(len(kept), bool), np.ones(int(made.sum()), bool)],
        changed=np.r_[moved[faces[kept]].any(axis=1), np.ones(int(made.sum()), bool)], moved=moved,
        new_edge=edge, new_t=t,
    )


def _crowding_faces(points: np.ndarray, faces: np.ndarray, changed: np.ndarray, part: np.ndarray) -> np.ndarray:
    """(F,) the changed faces that crowd an edge: once vertices at exactly equal float32 positions
    are welded, an edge that more than two faces use keeps two of them (unchanged ones first, then
    by part) and the changed ones beyond those are returned. changed, part: (F,)."""
    weld = _weld(points)
    f = weld[faces]
    live = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    # Only an edge with a welded end can be used more than twice: every face on it has that end.
    shared = np.bincount(weld)[weld] > 1
    near = np.flatnonzero(live & shared[faces].any(axis=1))
    out = np.zeros(len(faces), bool)
    if not len(near):
        return out
    key = _edge_keys(f[near][:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), int(weld.max()) + 1)
    face = np.repeat(near, 3)
    order = np.lexsort((part[face], changed[face], key))
    key, face = key[order], face[order]
    start = np.flatnonzero(np.diff(key, prepend=-1) != 0)
    rank = np.arange(len(key)) - np.repeat(start, np.diff(np.r_[start, len(key)]))
    out[face[(rank >= 2) & changed[face]]] = True
    return out


def _assemble(mesh: MeshParts, seams: _Seams, zipped: _Zipped) -> list[MeshPart]:
    """The zipper's result as the mesh's parts again, without degenerate faces, without
    vertices that no face uses and without parts left with no face; a new vertex is of its edge's part, with the UV interpolated
    along the edge."""
    points, faces = zipped.points, zipped.faces
    faces = faces[np.linalg.norm(face_normals(points, faces).astype(np.float64), axis=1) > seams.tiny]
    u, v = seams.borders.edge[zipped.new_edge, 0], seams.borders.edge[zipped.new_edge, 1]
    vertex_part = np.concatenate([seams.part_of, seams.part_of[u]])
    uv = None
    if all(p.uv is not None for p in mesh.parts):
        uv = np.concatenate([p.uv for p in mesh.parts]).astype(np.float64)
        uv = np.concatenate([uv, uv[u] + zipped.new_t[:, None] * (uv[v] - uv[u])])
    used = np.zeros(len(points), bool)
    used[faces.ravel()] = True
    ids = np.flatnonzero(used)
    ids = ids[np.argsort(vertex_part[ids], kind="stable")]
    count = np.bincount(vertex_part[ids], minlength=len(mesh.parts))
    local = np.full(len(points), -1, np.int64)
    local[ids] = group_offsets(count)
    owner = vertex_part[faces[:, 0]]
    fcount = np.bincount(owner, minlength=len(mesh.parts))
    vertex_ids = np.split(ids, np.cumsum(count)[:-1])
    face_ids = np.split(local[faces[np.argsort(owner, kind="stable")]], np.cumsum(fcount)[:-1])
    # A chart of a face or two can lose them all (its vertices merged onto a neighbour's border):
    # an empty part is no part (a GLB accessor needs a vertex).
    return [replace(part, vertices=points[vs].astype(part.vertices.dtype), faces=fs.astype(part.faces.dtype),
                    uv=None if uv is None else uv[vs].astype(part.uv.dtype), normals=None)
            for part, vs, fs in zip(mesh.parts, vertex_ids, face_ids) if len(fs)]


def _weld(points: np.ndarray) -> np.ndarray:
    """(V,) ids of the distinct float32 positions of points (V, 3) (equal ids: equal positions).

    Positions are grouped by a hash of their bit patterns (one sort, several times faster than
    np.unique over rows); a hash collision can only keep two equal positions apart when a
    different one falls between them, never weld two different ones."""
    bits = (np.asarray(points, np.float32) + np.float32(0)).view(np.uint32).reshape(-1, 3).astype(np.uint64)
    mix = bits * np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], np.uint64)
    order = np.argsort(mix[:, 0] ^ (mix[:, 1] >> np.uint64(7)) ^ (mix[:, 2] << np.uint64(5)), kind="stable")
    ranked = bits[order]
    group = np.cumsum(np.r_[True, np.any(ranked[1:] != ranked[:-1], axis=1)]) - 1
    out = np.empty(len(points), np.int64)
    out[order] = group
    return out


def open_boundary_length(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Total length of the edges used by one face only, after welding coincident positions
    (exactly equal float32 coordinates) and dropping the faces that welding collapses: how much
    crack and open border a mesh has, independent of how its parts index their vertices."""
    f, pos = _welded(vertices, faces)
    if not len(f):
        return 0.0
    key, counts = np.unique(_edge_keys(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), len(pos)), return_counts=True)
    single = key[counts == 1]
    return float(np.linalg.norm(pos[single // len(pos)] - pos[single % len(pos)], axis=1).sum())


def _welded(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Faces (F', 3) over welded positions (V', 3) float64: vertices at exactly equal float32
    coordinates become one, faces that welding collapses are dropped."""
    weld = _weld(vertices)
    pos = np.zeros((int(weld.max(initial=-1)) + 1, 3))
    pos[weld] = np.asarray(vertices, np.float32)
    f = weld[faces]
    return f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])], pos


def hygiene(mesh: MeshParts) -> dict[str, int]:
    """What a mesh should never have, counted: "zero_area_faces" (no area to float32 precision:
    a doubled area under a tenth of DEGENERATE_HEIGHT squared median edge lengths, a tenth of
    what extraction and stitching drop), "unused_vertices" (vertices that no face of their part
    uses) and "non_manifold_edges" (edges used by more than two faces once all parts are welded
    at exactly equal positions)."""
    step = spacing(mesh)
    zero = sum(int(degenerate_faces(p.vertices, p.faces, step, 0.1 * DEGENERATE_HEIGHT).sum()) for p in mesh.parts)
    unused = sum(len(p.vertices) - len(np.unique(p.faces)) for p in mesh.parts)
    non_manifold = 0
    if mesh.parts:
        merged = mesh.merged().parts[0]
        f, pos = _welded(merged.vertices, merged.faces)
        if len(f):
            _, counts = np.unique(_edge_keys(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), len(pos)), return_counts=True)
            non_manifold = int((counts > 2).sum())
    return {"zero_area_faces": zero, "unused_vertices": unused, "non_manifold_edges": non_manifold}
