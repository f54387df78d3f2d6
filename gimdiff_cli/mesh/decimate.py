"""A polygon budget: quadric decimation of the whole object at once (the paper's future work).

GIM meshes are dense and uniform (one vertex per pixel: ~1.2M triangles at 768 px). `decimate`
welds the parts where their vertices coincide (a stitched mesh's seams), simplifies the object as
one surface with quadric edge collapse (mesh/qem.py), so the budget goes where the shape needs it
(a flat panel keeps a handful of faces, a curved one many), and splits it back into its parts.
Part seams and open borders are constrained: they simplify only along themselves, both sides of a
seam alike, so stitched seams stay closed and charts keep their outlines. Vertices never leave
their part's chart, so texture coordinates stay exact where a vertex did not move and are
interpolated along the collapsed edge where it did: the texture keeps mapping.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from gimdiff_cli.mesh.parts import MeshPart, MeshParts


# The per-part first pass stops at this multiple of a part's proportional share of the budget,
# leaving the global pass room to move faces between parts.
PREREDUCE = 3.0


def face_budgets(counts: np.ndarray, max_faces: int) -> np.ndarray:
    """Split `max_faces` among parts in proportion to `counts` (largest remainders), never more
    than a part has; the budgets sum to at most max_faces."""
    counts = np.asarray(counts, np.int64)
    total = int(counts.sum())
    if total <= max_faces:
        return counts.copy()
    share = counts * (max_faces / total)
    budget = np.floor(share).astype(np.int64)
    left = max_faces - int(budget.sum())
    order = np.argsort(-(share - budget), kind="stable")
    budget[order[:left]] += 1
    return np.minimum(budget, counts)


def decimate(mesh: MeshParts, max_faces: int) -> MeshParts:
    """At most `max_faces` faces in all (module docstring). Parts keep their names and order; a
    part left without faces (only when the budget is smaller than the parts' outlines allow) is
    dropped; normals are cleared (recompute them)."""
    from gimdiff_cli.mesh.qem import simplify

    if max_faces < 1:
        raise ValueError(f"max_faces {max_faces} must be at least 1")
    if mesh.num_faces <= max_faces:
        return mesh
    # The bulk of the collapses, inside each part with its border held (a compiled QEM, fast),
    # then the whole object at once with the borders free to simplify along themselves.
    shares = face_budgets(np.array([len(p.faces) for p in mesh.parts]), int(PREREDUCE * max_faces))
    parts = [_prereduce(p, max(int(s), 1)) for p, s in zip(mesh.parts, shares)]
    sizes = np.array([len(p.vertices) for p in parts])
    offsets = np.r_[0, np.cumsum(sizes)[:-1]]
    points = np.concatenate([p.vertices for p in parts]).astype(np.float32)
    part_of = np.repeat(np.arange(len(parts)), sizes)
    faces = np.concatenate([p.faces.astype(np.int64) + o for p, o in zip(parts, offsets)])
    labels = np.repeat(np.arange(len(parts)), [len(p.faces) for p in parts])
    # Weld coincident border vertices (stitched seams; a chart meeting itself) into one vertex.
    # Only border vertices: parts that overlap inside (double-sided shells) must not fuse.
    welded = _weld_borders(points, faces)
    nw = int(welded.max()) + 1
    has_uv = all(p.uv is not None for p in parts)
    uv = np.concatenate([p.uv for p in parts]).astype(np.float64) if has_uv else None
    attr = None
    if has_uv:
        attr = np.zeros((nw, 2))
        attr[welded] = uv  # one of the coincident vertices' UVs: exact for the vertices inside a part
    welded_pos = np.zeros((nw, 3))
    welded_pos[welded] = points
    out = simplify(welded_pos, welded[faces], max_faces, labels=labels, attributes=attr)
    # (part, welded vertex) -> the original vertex, for the UV a kept vertex has in that part.
    key = part_of.astype(np.int64) * nw + welded
    order = np.argsort(key, kind="stable")
    key_sorted = key[order]
    result = []
    for k, part in enumerate(parts):
        f = out.faces[out.labels == k]
        if not len(f):
            continue
        used, local = np.unique(f, return_inverse=True)
        new_uv = None
        if has_uv:
            want = k * nw + used
            j = np.clip(np.searchsorted(key_sorted, want), 0, len(key_sorted) - 1)
            found = (key_sorted[j] == want) & ~out.moved[used]
            new_uv = np.where(found[:, None], uv[order[j]], out.attributes[used]).astype(np.float32)
        result.append(replace(part, vertices=out.vertices[used].astype(np.float32),
                              faces=local.reshape(-1, 3).astype(np.int32), uv=new_uv, normals=None))
    return replace(mesh, parts=result)


def _prereduce(part: MeshPart, target: int) -> MeshPart:
    """`part` simplified towards `target` faces by pyfqmr with its border vertices held in place
    (bit for bit, so welding still finds the seams); moved vertices take the UV of the nearest
    original vertex (they move within their neighbourhood, by at most a few pixels)."""
    import pyfqmr
    from scipy.spatial import cKDTree

    if len(part.faces) <= target:
        return part
    s = pyfqmr.Simplify()
    s.setMesh(part.vertices.astype(np.float64), part.faces.astype(np.int32))
    s.simplify_mesh(target_count=target, aggressiveness=7, preserve_border=True, verbose=False)
    nv, nf, _ = s.getMesh()
    uv = None
    if part.uv is not None:
        _, nearest = cKDTree(part.vertices).query(nv.astype(np.float32))
        uv = part.uv[nearest]
    return replace(part, vertices=nv.astype(np.float32), faces=nf.astype(np.int32), uv=uv, normals=None)


def _weld_borders(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,) new vertex ids: border vertices at bit-identical positions share one, every other
    vertex keeps its own."""
    from gimdiff_cli.mesh.stitch import boundary_vertices

    ids = np.arange(len(points))
    border = boundary_vertices(faces, len(points))
    if len(border):
        _, first, inverse = np.unique(points[border], axis=0, return_index=True, return_inverse=True)
        ids[border] = border[first][inverse.ravel()]
    _, compact = np.unique(ids, return_inverse=True)
    return compact.ravel()
