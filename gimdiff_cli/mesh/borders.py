"""Simplifying chart borders before a polygon budget: border vertices collapse along their border.

A GIM mesh has one vertex per border pixel, so at 512 px a chart's border alone can hold more
vertices than a 5000-face budget has faces. Quadric decimation that keeps borders then cannot
reach the budget, and one that frees them lets border vertices slide within their faces' planes
(no quadric holds a border back across the border), which shrinks flat charts. This pass removes
border vertices the way a careful artist would: a vertex `b` between border neighbours `a` and
`c` goes when the border, with `b` gone, stays within `tolerance` of where it was, measured
conservatively (each removal's deviation is added to the errors its neighbours already carry).
`b` collapses into `a`, so the border becomes the segment a-c and the face on edge a-b goes.

Seams stay shut: a position that several parts share (a stitched seam) is removed from all of
them or from none, so both sides of a seam keep the same vertices. (Stitching can snap two
vertices of one part onto one point; those are welded first, or the pair could never go together.) Each round removes an
independent set (at most one collapsing vertex a face, never a collapse target), collapses that
would flip or flatten a face are refused, and rounds repeat until nothing more can go. Vectorised
over all parts at once.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from gimdiff_cli.mesh.parts import MeshParts

MAX_ROUNDS = 64


def border_vertex_count(mesh: MeshParts) -> int:
    """Vertices on edges used by one face of their part, over all parts."""
    v, f = _merged(mesh)
    return int(len(_border_neighbours(f, len(v))[0]))


def simplify_borders(mesh: MeshParts, tolerance: float, error: np.ndarray | None = None
                     ) -> tuple[MeshParts, np.ndarray]:
    """Remove border vertices while each border stays within `tolerance` (object units) of the
    original (module docstring). Returns the mesh and the error bound each remaining vertex
    carries, (V,) float64 in merged vertex order (pass it back to continue with a larger
    tolerance; it must come from this function, whose output has no coincident vertices within
    a part). UVs and normals are kept for the remaining vertices."""
    if error is None:
        mesh = weld_within_parts(mesh)
    v, f = _merged(mesh)
    err = np.zeros(len(v)) if error is None else np.asarray(error, np.float64).copy()
    alive = np.ones(len(v), bool)
    weld = np.unique(v, axis=0, return_inverse=True)[1].ravel()
    rng = np.random.default_rng(0)  # deterministic: the same mesh always simplifies alike
    for _ in range(MAX_ROUNDS):
        # A fresh order of positions each round: a seam vertex that loses a face conflict on one
        # side (and so stays on both) wins on both sides in some later round.
        rank = rng.permutation(int(weld.max()) + 1)[weld] if len(weld) else weld
        collapse, prev, nxt = _round(v, f, rank, err, tolerance)
        if not collapse.any():
            break
        b = np.flatnonzero(collapse)
        a, c = prev[b], nxt[b]
        dev = _segment_distance(v[b], v[a], v[c]) + err[b]
        np.maximum.at(err, a, dev)
        np.maximum.at(err, c, dev)
        remap = np.arange(len(v))
        remap[b] = a
        f = remap[f]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
        alive[b] = False
    return _split(mesh, f, alive), err[alive]


# -- one round --------------------------------------------------------------------------------


def _round(v, f, weld, err, tolerance):
    # weld: (V,) a rank per position, equal for the coincident vertices of different parts
    """(collapse (V,) bool, prev (V,), next (V,)): the vertices this round removes, and every
    border vertex's neighbours along its border (-1 elsewhere); a removed vertex goes to prev."""
    n = len(v)
    border, b_prev, b_next = _border_neighbours(f, n)
    candidate = np.zeros(n, bool)
    prev, nxt = np.full(n, -1), np.full(n, -1)
    if not len(border):
        return candidate, prev, nxt
    prev[border], nxt[border] = b_prev, b_next
    dev = _segment_distance(v[border], v[b_prev], v[b_next]) + np.maximum(err[border], np.maximum(err[b_prev], err[b_next]))
    candidate[border[(dev <= tolerance) & (b_prev != b_next)]] = True
    # One collapsing vertex a face (the lowest weld id wins; the index breaks ties within a part),
    # then no collapse into a vertex that moves, then none that flips or flattens a face.
    priority = np.where(candidate, weld.astype(np.int64) * n + np.arange(n), np.iinfo(np.int64).max)
    face_min = priority[f].min(axis=1)
    beaten = np.zeros(n, bool)
    np.logical_or.at(beaten, f.ravel(), (priority[f] > face_min[:, None]).ravel() & candidate[f].ravel())
    candidate &= ~beaten
    candidate &= ~np.where(prev >= 0, candidate[np.maximum(prev, 0)], False)
    candidate &= ~_flips(v, f, candidate, prev)
    # A shared position goes from every part or from none (seams stay coincident).
    members = np.bincount(weld, minlength=weld.max() + 1)
    going = np.bincount(weld, weights=candidate, minlength=weld.max() + 1)
    return candidate & (going[weld] == members[weld]), prev, nxt


def _border_neighbours(f: np.ndarray, n: int):
    """Border vertices with exactly two border edges, and their neighbours along the border:
    (border ids, previous ids, next ids), following the faces' winding."""
    directed = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    und = np.sort(directed, axis=1)
    key = und[:, 0].astype(np.int64) * n + und[:, 1]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    edges = directed[counts[inv.ravel()] == 1]  # each border edge once, in its face's direction
    out_deg = np.bincount(edges[:, 0], minlength=n)
    in_deg = np.bincount(edges[:, 1], minlength=n)
    simple = (out_deg == 1) & (in_deg == 1)
    nxt = np.full(n, -1)
    prv = np.full(n, -1)
    nxt[edges[:, 0]] = edges[:, 1]
    prv[edges[:, 1]] = edges[:, 0]
    border = np.flatnonzero(simple & (nxt >= 0) & (prv >= 0))
    return border, prv[border], nxt[border]


def _segment_distance(p: np.ndarray, a: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(N, 3) points -> their distances to the segments a-c."""
    d = c - a
    t = np.clip(np.einsum("ij,ij->i", p - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-30), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * d), axis=1)


def _flips(v, f, candidate, target) -> np.ndarray:
    """(V,) bool: candidates whose collapse would turn a surviving face over or flatten it."""
    bad = np.zeros(len(v), bool)
    moving = candidate[f]
    rows = np.flatnonzero(moving.any(axis=1))
    if not len(rows):
        return bad
    faces = f[rows]
    new = np.where(moving[rows], target[faces], faces)
    survives = (new[:, 0] != new[:, 1]) & (new[:, 1] != new[:, 2]) & (new[:, 2] != new[:, 0])
    before = _normals(v, faces)
    after = _normals(v, new)
    area_before = np.linalg.norm(before, axis=1)
    area_after = np.linalg.norm(after, axis=1)
    cos = np.einsum("ij,ij->i", before, after) / np.maximum(area_before * area_after, 1e-30)
    wrong = survives & ((cos < 0.5) | (area_after < 1e-3 * area_before))
    np.logical_or.at(bad, faces[wrong].ravel(), moving[rows][wrong].ravel())
    return bad


def _normals(v, f):
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


# -- parts <-> one index space ------------------------------------------------------------------


def weld_within_parts(mesh: MeshParts) -> MeshParts:
    """Merge each part's vertices at exactly equal positions (the first keeps its UV and
    normal) and drop the faces that collapse."""
    parts = []
    for part in mesh.parts:
        _, first, inverse = np.unique(part.vertices, axis=0, return_index=True, return_inverse=True)
        if len(first) == len(part.vertices):
            parts.append(part)
            continue
        order = np.sort(first)  # keep the original vertex order
        new_of_unique = np.empty(len(first), np.int64)
        new_of_unique[np.argsort(first)] = np.arange(len(first))
        f = new_of_unique[inverse.ravel()][part.faces]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
        parts.append(replace(part, vertices=part.vertices[order], faces=f.astype(part.faces.dtype),
                             uv=None if part.uv is None else part.uv[order],
                             normals=None if part.normals is None else part.normals[order]))
    return replace(mesh, parts=parts)


def _merged(mesh: MeshParts):
    """All parts' vertices (V, 3) float64 and faces (F, 3) in that one index space (a part's
    faces keep to its own index range, so no edge joins two parts)."""
    if not mesh.parts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    offsets = np.cumsum([0] + [len(p.vertices) for p in mesh.parts])
    v = np.concatenate([p.vertices for p in mesh.parts]).astype(np.float64)
    f = np.concatenate([p.faces.astype(np.int64) + o for p, o in zip(mesh.parts, offsets)])
    return v, f


def _split(mesh: MeshParts, f, alive) -> MeshParts:
    """Back to parts: each keeps its surviving vertices (in order, never moved) and its faces."""
    offsets = np.cumsum([0] + [len(p.vertices) for p in mesh.parts])
    parts = []
    for k, part in enumerate(mesh.parts):
        keep = alive[offsets[k]:offsets[k + 1]]
        new_index = np.cumsum(keep) - 1
        faces = new_index[f[owner_of(f, offsets, k)] - offsets[k]]
        parts.append(replace(part, vertices=part.vertices[keep], faces=faces.astype(part.faces.dtype),
                             uv=None if part.uv is None else part.uv[keep],
                             normals=None if part.normals is None else part.normals[keep]))
    return replace(mesh, parts=parts)


def owner_of(f: np.ndarray, offsets: np.ndarray, k: int) -> np.ndarray:
    """(F,) bool: the faces of part k (faces never mix parts: indices stay in the part's range)."""
    return (f[:, 0] >= offsets[k]) & (f[:, 0] < offsets[k + 1])
