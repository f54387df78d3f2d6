"""Quadric edge collapse, vectorised: many independent collapses per round (Garland & Heckbert 1997).

The classic algorithm pops one edge at a time from a heap; in numpy that is a Python loop per
collapse. Here every round scores all edges with their summed quadrics, picks a set of collapses
that do not touch a common face (each is the cheapest edge within its own 2-ring), checks them
(link condition, no flipped or vanishing faces) and applies them all at once. Rounds only look at
the cheapest share of the edges, so the order stays close to the greedy one.

Borders are kept the way a texture needs: an edge is *constrained* when one face uses it (an open
border) or when its two faces carry different labels (the seam between two parts). Constrained
vertices only move along constrained edges, onto one of their constrained neighbours, so borders
are simplified along themselves, both sides of a seam alike, and never drift; only the tip of
a constrained line that stops inside the surface is locked. Constraint quadrics (a plane through
each constrained edge, perpendicular to its face) make straying from a border cost as much as
straying from the surface, so a corner where three parts meet moves only where that is cheap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gimdiff_cli.arrays import group_offsets

# Weight of a border's constraint planes relative to the face planes (both are area-like: edge
# length squared against triangle area).
BORDER_WEIGHT = 4.0
# Share of the cheapest allowed edges a round considers; the rest wait for a later round.
ROUND_SHARE = 0.25
# A collapse may not turn any remaining face by more than this (cosine of the angle: 78 degrees;
# 120 once the normal rules have stalled).
MIN_NORMAL_COS = 0.2
RELAXED_NORMAL_COS = -0.5


@dataclass
class Simplified:
    """The result of `simplify`: positions and faces (vertex ids are the input's, unused ones
    kept), each face's label, and per vertex whether it moved and its attributes."""

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray     # (F', 3) int64 into vertices
    labels: np.ndarray    # (F',) int64
    moved: np.ndarray     # (V,) bool: the vertex left its input position (an interior collapse)
    attributes: np.ndarray | None  # (V, K) interpolated along collapsed edges, or None


# A quadric is stored as its 10 distinct coefficients, for the plane (a, b, c, d):
# aa ab ac ad bb bc bd cc cd dd.
_PAIRS = ((0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3))


def plane_quadrics(normals: np.ndarray, points: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals, (N, 3) points on the planes, (N,) weights -> (N, 10) quadrics."""
    plane = np.concatenate([normals, -(normals * points).sum(1, keepdims=True)], 1)
    return np.stack([weights * plane[:, i] * plane[:, j] for i, j in _PAIRS], 1)


def quadric_cost(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(N, 10) quadrics at (N, 3) positions -> (N,) weighted squared distances, >= 0."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    c = (q[:, 0] * x * x + q[:, 4] * y * y + q[:, 7] * z * z + q[:, 9]
         + 2 * (q[:, 1] * x * y + q[:, 2] * x * z + q[:, 5] * y * z + q[:, 3] * x + q[:, 6] * y + q[:, 8] * z))
    return np.maximum(c, 0.0)


def quadric_optimum(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 10) -> (N, 3) the positions minimising each quadric and (N,) whether that is well
    posed (the 3 x 3 system is not near singular: a flat or straight neighbourhood has no single
    optimum). Cramer's rule, vectorised."""
    a, b, c, d, e, f, g, h, i = q[:, 0], q[:, 1], q[:, 2], q[:, 4], q[:, 5], q[:, 7], q[:, 3], q[:, 6], q[:, 8]
    # A = [[a, b, c], [b, d, e], [c, e, f]], rhs = -(g, h, i)
    co0, co1, co2 = d * f - e * e, c * e - b * f, b * e - c * d
    det = a * co0 + b * co1 + c * co2
    scale = (np.abs(a) + np.abs(d) + np.abs(f)) ** 3 + 1e-300
    good = np.abs(det) > 1e-9 * scale
    inv = np.where(good, 1.0 / np.where(good, det, 1.0), 0.0)
    co4, co5, co8 = a * f - c * c, b * c - a * e, a * d - b * b
    x = -(co0 * g + co1 * h + co2 * i) * inv
    y = -(co1 * g + co4 * h + co5 * i) * inv
    z = -(co2 * g + co5 * h + co8 * i) * inv
    return np.stack([x, y, z], 1), good


def _scatter_add(n: int, index: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(n, K): rows of `values` summed by `index` (bincount per column: far faster than add.at)."""
    return np.stack([np.bincount(index, weights=values[:, k], minlength=n) for k in range(values.shape[1])], 1)


@dataclass
class _Topology:
    """Edges of the current faces and what constrains them."""

    edges: np.ndarray        # (E, 2) int64, a < b
    face_count: np.ndarray   # (E,) faces using the edge
    constrained: np.ndarray  # (E,) bool: border or seam between labels (or over-used)
    vertex_state: np.ndarray  # (V,) 0 free, 1 on a constrained line, 2 locked


def _topology(faces: np.ndarray, labels: np.ndarray, n: int) -> _Topology:
    he = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    lo, hi = he.min(1), he.max(1)
    key = lo * n + hi
    order = np.argsort(key, kind="stable")
    key_s = key[order]
    start = np.flatnonzero(np.r_[True, key_s[1:] != key_s[:-1]])
    count = np.diff(np.r_[start, len(key_s)])
    edges = np.stack([key_s[start] // n, key_s[start] % n], 1)
    face_of = order // 3
    lab = labels[face_of]
    # Two faces with different labels: the first and last label of each run differ.
    last = np.r_[start[1:], len(key_s)] - 1
    seam = lab[start] != lab[last]
    constrained = (count != 2) | seam
    state = np.zeros(n, np.int64)
    degree = np.bincount(edges[constrained].ravel(), minlength=n)
    state[degree > 0] = 1
    # Locked: the end of a constrained line that stops inside the surface (a slit's tip). Where
    # three or more lines meet (a corner of three parts, sheets meeting along one edge) the
    # vertex may still slide along one of them: its constraint quadrics price what that does to
    # the others, and the link condition keeps the topology.
    state[degree == 1] = 2
    return _Topology(edges, count, constrained, state)


def initial_quadrics(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray,
                     border_weight: float = BORDER_WEIGHT) -> np.ndarray:
    """(V, 10): the area-weighted planes of each vertex's faces, plus constraint planes through
    its constrained edges (perpendicular to the face, weighted by the edge's squared length)."""
    n = len(vertices)
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    normal = cross / np.maximum(double_area, 1e-300)[:, None]
    fq = plane_quadrics(normal, tri[:, 0], 0.5 * double_area)
    q = _scatter_add(n, faces.ravel(), np.repeat(fq, 3, 0))
    # Constraint planes: every half-edge on a constrained edge, with its own face's normal.
    topo = _topology(faces, labels, n)
    he = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    key = he.min(1) * n + he.max(1)
    ekey = topo.edges[:, 0] * n + topo.edges[:, 1]
    on = topo.constrained[np.searchsorted(ekey, key)]
    if on.any():
        a, b = vertices[he[on, 0]], vertices[he[on, 1]]
        d = b - a
        m = np.cross(d, np.repeat(normal, 3, 0)[on])
        length = np.linalg.norm(m, axis=1)
        ok = length > 1e-300
        eq = plane_quadrics(m[ok] / length[ok, None], a[ok], border_weight * (d[ok] ** 2).sum(1))
        q += _scatter_add(n, he[on][ok].ravel(), np.repeat(eq, 2, 0))
    return q


def _candidates(vertices, q, topo: _Topology, relax: bool):
    """Allowed collapses of this round: (edge ids, survivor, removed vertex, position, t, cost)."""
    a, b = topo.edges[:, 0], topo.edges[:, 1]
    sa, sb = topo.vertex_state[a], topo.vertex_state[b]
    if relax:  # stalled on locked vertices: let them slide along their borders too
        sa, sb = np.minimum(sa, 1), np.minimum(sb, 1)
    free = (sa == 0) & (sb == 0)
    one = (sa == 0) != (sb == 0)
    along = (sa > 0) & (sb > 0) & ~((sa == 2) & (sb == 2)) & topo.constrained
    ok = free | one | along
    e = np.flatnonzero(ok)
    a, b, sa, sb = a[e], b[e], sa[e], sb[e]
    qs = q[a] + q[b]
    pa, pb = vertices[a], vertices[b]
    cost_a, cost_b = quadric_cost(qs, pa), quadric_cost(qs, pb)
    # Survivor b (moving a onto it) unless a must stay: a constrained against a free b, or a locked.
    keep_a = (sa > sb) | ((sa == sb) & (sa > 0) & (cost_a < cost_b))
    pos = np.where(keep_a[:, None], pa, pb)
    t = np.where(keep_a, 0.0, 1.0)
    cost = np.where(keep_a, cost_a, cost_b)
    # Free edges may move to the quadric's optimum (or the midpoint), kept near the edge.
    fr = free[e]
    if fr.any():
        qf = qs[fr]
        mid = 0.5 * (pa[fr] + pb[fr])
        cost_mid = quadric_cost(qf, mid)
        best_p, best_c = np.where((cost_mid < cost[fr])[:, None], mid, pos[fr]), np.minimum(cost_mid, cost[fr])
        best_t = np.where(cost_mid < cost[fr], 0.5, t[fr])
        opt, good = quadric_optimum(qf)
        if good.any():
            opt = opt[good]
            d = pb[fr][good] - pa[fr][good]
            tt = ((opt - pa[fr][good]) * d).sum(1) / np.maximum((d * d).sum(1), 1e-300)
            near = np.linalg.norm(opt - mid[good], axis=1) <= np.linalg.norm(d, axis=1)
            c_opt = quadric_cost(qf[good], opt)
            better = near & (c_opt < best_c[good])
            g = np.flatnonzero(good)[better]
            best_p[g], best_c[g], best_t[g] = opt[better], c_opt[better], np.clip(tt[better], 0.0, 1.0)
        pos[fr], cost[fr], t[fr] = best_p, best_c, best_t
    survivor = np.where(keep_a, a, b)
    removed = np.where(keep_a, b, a)
    return e, survivor, removed, pos, t, cost


def _incidence(faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex -> faces as CSR (start (V + 1,), face ids)."""
    v = faces.ravel()
    order = np.argsort(v, kind="stable")
    start = np.searchsorted(v[order], np.arange(n + 1))
    return start, order // 3


def _gather(start: np.ndarray, items: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR rows `keys` -> (row index into keys, item) pairs."""
    lo, hi = start[keys], start[keys + 1]
    counts = hi - lo
    owner = np.repeat(np.arange(len(keys)), counts)
    offsets = group_offsets(counts)
    return owner, items[np.repeat(lo, counts) + offsets]


def _select(faces, n, survivor, removed, cost, rng, passes: int = 3) -> np.ndarray:
    """Indices into the candidates: collapses no two of which touch one face. Each pass takes the edges that are the cheapest within their 2-ring, then rules out
    every edge that reaches a face they touch; later passes fill the gaps (Luby-style). Ties (a
    flat region costs nothing everywhere) are broken at random: in vertex order, only one edge of
    a tied region would be a minimum."""
    big = np.iinfo(np.int64).max
    order = np.lexsort((rng.random(len(cost)), cost))
    rank = np.arange(len(order))
    su, re = survivor[order], removed[order]
    dirty = np.zeros(n, bool)
    picked = []
    for _ in range(passes):
        live = ~(dirty[su] | dirty[re])
        if not live.any():
            break
        m1 = np.full(n, big)
        np.minimum.at(m1, su[live], rank[live])
        np.minimum.at(m1, re[live], rank[live])
        fm = m1[faces].min(1)
        m2 = np.full(n, big)
        for k in range(3):
            np.minimum.at(m2, faces[:, k], fm)
        win = live & (m2[su] == rank) & (m2[re] == rank)
        if not win.any():
            break
        picked.append(order[win])
        touched = np.zeros(n, bool)
        touched[su[win]] = touched[re[win]] = True
        dirty[faces[touched[faces].any(1)].ravel()] = True
    return np.concatenate(picked) if picked else np.zeros(0, np.int64)


def _valid(vertices, faces, topo: _Topology, survivor, removed, pos, min_cos: float = MIN_NORMAL_COS) -> np.ndarray:
    """(K,) bool for the chosen collapses: link condition, no isolated triangle vanishing, no
    remaining face flipped or squashed."""
    n = len(vertices)
    k = len(survivor)
    # Neighbours from the edge list, as CSR.
    ends = np.concatenate([topo.edges, topo.edges[:, ::-1]])
    order = np.argsort(ends[:, 0], kind="stable")
    nb_start = np.searchsorted(ends[order, 0], np.arange(n + 1))
    nb = ends[order, 1]
    oa, na = _gather(nb_start, nb, survivor)
    ob, nbb = _gather(nb_start, nb, removed)
    owner = np.concatenate([oa, ob])
    other = np.concatenate([na, nbb])
    key = owner * n + other
    uk, cnt = np.unique(key, return_counts=True)
    common = np.bincount(uk[cnt == 2] // n, minlength=k)
    ekey = topo.edges[:, 0] * n + topo.edges[:, 1]
    lo, hi = np.minimum(survivor, removed), np.maximum(survivor, removed)
    eidx = np.searchsorted(ekey, lo * n + hi)
    ok = common <= topo.face_count[eidx]
    # Faces around either end.
    f_start, f_of = _incidence(faces, n)
    fo_a, fa = _gather(f_start, f_of, survivor)
    fo_b, fb = _gather(f_start, f_of, removed)
    fo = np.concatenate([fo_a, fo_b])
    ff = np.concatenate([fa, fb])
    tri = faces[ff]
    s, r = survivor[fo], removed[fo]
    has_s = (tri == s[:, None]).any(1)
    has_r = (tri == r[:, None]).any(1)
    dying = has_s & has_r
    # A dying face whose other two edges are both constrained would leave a dangling edge.
    dtri, ds, dr, dfo = tri[dying], s[dying], r[dying], fo[dying]
    if len(dtri):
        c = np.where((dtri != ds[:, None]) & (dtri != dr[:, None]), dtri, -1).max(1)
        def constrained_edge(u, v):
            kk = np.minimum(u, v) * n + np.maximum(u, v)
            j = np.clip(np.searchsorted(ekey, kk), 0, len(ekey) - 1)
            return (ekey[j] == kk) & topo.constrained[j]
        ear = constrained_edge(ds, c) & constrained_edge(dr, c)
        ok[np.unique(dfo[ear])] = False
    live = ~dying
    # Each face is seen once per end it touches: keep one copy.
    lf, lfo, ltri = ff[live], fo[live], tri[live]
    _, first = np.unique(lfo * len(faces) + lf, return_index=True)
    lfo, ltri = lfo[first], ltri[first]
    old = vertices[ltri]
    moved = (ltri == survivor[lfo][:, None]) | (ltri == removed[lfo][:, None])
    new = np.where(moved[:, :, None], pos[lfo][:, None, :], old)
    n_old = np.cross(old[:, 1] - old[:, 0], old[:, 2] - old[:, 0])
    n_new = np.cross(new[:, 1] - new[:, 0], new[:, 2] - new[:, 0])
    len_old, len_new = np.linalg.norm(n_old, axis=1), np.linalg.norm(n_new, axis=1)
    dot = (n_old * n_new).sum(1)
    degenerate_before = len_old <= 1e-12 * max(float(len_old.max(initial=0.0)), 1e-300)
    bad = ~degenerate_before & ((dot <= min_cos * len_old * len_new) | (len_new <= 1e-3 * len_old))
    ok[np.unique(lfo[bad])] = False
    return ok


def simplify(vertices: np.ndarray, faces: np.ndarray, target_faces: int, labels: np.ndarray | None = None,
             attributes: np.ndarray | None = None, border_weight: float = BORDER_WEIGHT) -> Simplified:
    """Collapse edges until at most `target_faces` faces remain (module docstring).

    vertices: (V, 3); faces: (F, 3) ids; labels: (F,) ints (faces with different labels meet at a
    seam that is kept like a border), default all 0; attributes: (V, K) floats interpolated along
    free collapses (texture coordinates). If every allowed collapse is used up first, locked
    vertices are released and faces may turn further (RELAXED_NORMAL_COS), and as a last resort
    the smallest-area labels are dropped whole, so the face count always ends within the budget.
    """
    v = np.asarray(vertices, np.float64).copy()
    f = np.asarray(faces, np.int64)
    n = len(v)
    lab = np.zeros(len(f), np.int64) if labels is None else np.asarray(labels, np.int64)
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f, lab = f[keep], lab[keep]
    attr = None if attributes is None else np.asarray(attributes, np.float64).copy()
    moved = np.zeros(n, bool)
    q = initial_quadrics(v, f, lab, border_weight)
    relax = False
    rng = np.random.default_rng(0)
    while len(f) > target_faces:
        topo = _topology(f, lab, n)
        e, survivor, removed, pos, t, cost = _candidates(v, q, topo, relax)
        min_cos = RELAXED_NORMAL_COS if relax else MIN_NORMAL_COS
        # Check every candidate of the cheapest share (each against the current mesh: chosen
        # collapses share no face, so one's validity does not depend on another's), then choose
        # among the valid ones.
        by_cost = np.argsort(cost, kind="stable")
        share = by_cost[: max(1, int(np.ceil(ROUND_SHARE * len(cost))))]
        if len(share):
            share = share[_valid(v, f, topo, survivor[share], removed[share], pos[share], min_cos)]
        if not len(share) and len(by_cost):  # the cheapest are all blocked: look at the rest
            share = by_cost[_valid(v, f, topo, survivor[by_cost], removed[by_cost], pos[by_cost], min_cos)]
        chosen = share[_select(f, n, survivor[share], removed[share], cost[share], rng)] if len(share) else share
        if len(chosen):
            chosen = chosen[np.argsort(cost[chosen], kind="stable")]
            gone = np.cumsum(topo.face_count[e[chosen]])
            need = len(f) - target_faces
            chosen = chosen[: int(np.searchsorted(gone, need)) + 1]
        if not len(chosen):
            if not relax:
                relax = True  # stalled on locked vertices: let them slide along their lines too
                continue
            f, lab = _drop_smallest_labels(v, f, lab, target_faces)
            break
        relax = False
        s, r = survivor[chosen], removed[chosen]
        q[s] += q[r]
        shift = np.any(v[s] != pos[chosen], axis=1)
        moved[s] |= shift
        if attr is not None:
            tt = t[chosen][:, None]
            a_end = np.where((s < r)[:, None], attr[s], attr[r])  # t runs from the edge's low id to its high id
            b_end = np.where((s < r)[:, None], attr[r], attr[s])
            attr[s] = np.where(shift[:, None], (1 - tt) * a_end + tt * b_end, attr[s])
        v[s] = pos[chosen]
        remap = np.arange(n)
        remap[r] = s
        f = remap[f]
        keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        f, lab = f[keep], lab[keep]
    return Simplified(vertices=v, faces=f, labels=lab, moved=moved, attributes=attr)


def _drop_smallest_labels(v, f, lab, target_faces):
    """Remove whole labels, smallest total area first, until the budget holds."""
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    ids, inv = np.unique(lab, return_inverse=True)
    by_area = np.bincount(inv, weights=area)
    count = np.bincount(inv)
    drop = np.zeros(len(ids), bool)
    total = len(f)
    for j in np.argsort(by_area):
        if total <= target_faces:
            break
        drop[j], total = True, total - count[j]
    keep = ~drop[inv]
    return f[keep], lab[keep]
