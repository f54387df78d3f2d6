"""A polygon budget: quadric decimation of every part in proportion (the paper's future work).

GIM meshes are dense and uniform (one vertex per pixel: ~1.2M triangles at 768 px). `decimate`
shares a face budget among the parts in proportion to their face counts and simplifies each
with quadric error metrics (Garland & Heckbert 1997, via pyfqmr's Fast-Quadric-Mesh-Simplification),
keeping border edges fixed, so chart seams (and a stitched mesh's coincident seams) survive.
Texture coordinates come from the nearest original vertex of the same part: QEM only moves
vertices within their neighbourhood, so the texture keeps mapping.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from gimdiff_cli.mesh.parts import MeshPart, MeshParts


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
    """At most `max_faces` faces in all (module docstring). Parts whose share rounds to under
    4 faces are dropped (too small to keep their shape); normals are cleared (recompute them)."""
    if max_faces < 1:
        raise ValueError(f"max_faces {max_faces} must be at least 1")
    if mesh.num_faces <= max_faces:
        return mesh
    budgets = face_budgets(np.array([len(p.faces) for p in mesh.parts]), max_faces)
    parts = [_simplify(p, int(b)) for p, b in zip(mesh.parts, budgets) if b >= 4]
    return replace(mesh, parts=[p for p in parts if len(p.faces)])


def _simplify(part: MeshPart, target: int) -> MeshPart:
    import pyfqmr
    from scipy.spatial import cKDTree

    if len(part.faces) <= target:
        return replace(part, normals=None)
    v, f = part.vertices.astype(np.float64), part.faces.astype(np.int32)
    goal, keep_border = target, True
    for _ in range(6):  # the library's target is approximate: aim lower until it fits
        s = pyfqmr.Simplify()
        s.setMesh(v, f)
        s.simplify_mesh(target_count=max(goal, 1), aggressiveness=7, preserve_border=keep_border, verbose=False)
        nv, nf, _ = s.getMesh()
        if len(nf) <= target:
            break
        if keep_border and len(nf) > 1.5 * target:
            keep_border, goal = False, target  # a part that is mostly border cannot shrink otherwise
        else:
            goal = max(1, int(goal * target / len(nf) * 0.95))
    else:
        nf = nf[:target]
    uv = None
    if part.uv is not None:
        _, nearest = cKDTree(v).query(nv)
        uv = part.uv[nearest]
    return replace(part, vertices=nv.astype(np.float32), faces=nf.astype(np.int32), uv=uv, normals=None)
