"""A polygon budget: quadric decimation of every part in proportion (the paper's future work).

GIM meshes are dense and uniform (one vertex per pixel: ~1.2M triangles at 768 px). `decimate`
first coarsens the chart borders (mesh/borders.py: border vertices collapse along their border
while it stays within a tolerance, the same on both sides of a seam), from 0.05 % of the bounding
box diagonal, doubling up to BORDER_TOLERANCE_MAX until the borders hold at most a third of the
budget; then it shares the budget among the parts in proportion to their face counts and
simplifies each with quadric error metrics (Garland & Heckbert 1997, via pyfqmr's
Fast-Quadric-Mesh-Simplification), keeping border edges fixed, so chart seams (and a stitched
mesh's coincident seams) survive. Without the first step most of a small budget went to border
vertices, and parts that are mostly border had to free theirs, which lets them slide within their
faces' planes and shrinks flat charts.
Texture coordinates come from the nearest original vertex of the same part: QEM only moves
vertices within their neighbourhood, so the texture keeps mapping.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from gimdiff_cli.mesh.borders import border_vertex_count, simplify_borders
from gimdiff_cli.mesh.parts import MeshPart, MeshParts

BORDER_TOLERANCE_START = 5e-4  # of the bounding-box diagonal
BORDER_TOLERANCE_MAX = 1e-2  # a border this far off moves the mean surface distance far less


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
    mesh = coarser_borders(mesh, max_faces)
    budgets = face_budgets(np.array([len(p.faces) for p in mesh.parts]), max_faces)
    parts = [_simplify(p, int(b)) for p, b in zip(mesh.parts, budgets) if b >= 4]
    return replace(mesh, parts=[p for p in parts if len(p.faces)])


def coarser_borders(mesh: MeshParts, max_faces: int) -> MeshParts:
    """Borders simplified until they hold at most max_faces / 3 vertices, or the tolerance
    reaches BORDER_TOLERANCE_MAX of the bounding-box diagonal (module docstring)."""
    points = np.concatenate([p.vertices for p in mesh.parts])
    diagonal = float(np.linalg.norm(points.max(0) - points.min(0)))
    tolerance, error = BORDER_TOLERANCE_START * diagonal, None
    while border_vertex_count(mesh) > max_faces // 3:
        mesh, error = simplify_borders(mesh, tolerance, error)
        if tolerance >= BORDER_TOLERANCE_MAX * diagonal:
            break
        tolerance *= 2
    return mesh


def _simplify(part: MeshPart, target: int) -> MeshPart:
    import pyfqmr
    from scipy.spatial import cKDTree

    if len(part.faces) <= target:
        return replace(part, normals=None)
    v, f = part.vertices.astype(np.float64), part.faces.astype(np.int32)
    goal, keep_border, low, high, best = target, True, 0, None, None
    for _ in range(8):  # the library's target is approximate: search for the goal that fits best
        s = pyfqmr.Simplify()
        s.setMesh(v, f)
        s.simplify_mesh(target_count=max(goal, 1), aggressiveness=7, preserve_border=keep_border, verbose=False)
        nv, nf, _ = s.getMesh()
        if len(nf) <= target:
            if best is None or len(nf) > len(best[1]):
                best = (nv, nf)
            if len(nf) >= 0.95 * target:
                break
            low = goal
        elif keep_border and len(nf) > 1.5 * target:
            keep_border, goal = False, target  # a part that is mostly border cannot shrink otherwise
            continue
        else:
            high = goal
        goal = (low + high) // 2 if high is not None else max(goal + 1, int(goal * target / max(len(nf), 1)))
        if high is not None and high - low <= 1:
            break
    if best is None:
        best = (nv, nf[:target])
    nv, nf = best
    uv = None
    if part.uv is not None:
        _, nearest = cKDTree(v).query(nv)
        uv = part.uv[nearest]
    return replace(part, vertices=nv.astype(np.float32), faces=nf.astype(np.int32), uv=uv, normals=None)
