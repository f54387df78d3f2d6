"""Closing the cracks between charts (the paper's first limitation): zippering chart seams.

Every chart of a GIM is triangulated on its own, so where two charts meet in 3D their border
vertices sit side by side, sampled independently: a crack. Sander et al. (2003) zipper such
boundaries; here, boundary vertices of different parts that meet in 3D are snapped together:

1. boundary vertices are those on an edge used by one face of their part;
2. pairs of boundary vertices of different parts that are each other's nearest (mutual nearest
   neighbours) within `tolerance` go to their midpoint;
3. every other boundary vertex within `tolerance` of another part's boundary vertex goes to that
   vertex's final position (one hop, so snapping never chains along a seam and never collapses it).

Faces that collapse (two corners snapped onto one point) are dropped; vertices and parts are
otherwise kept, so parts stay separate nodes whose seams now coincide. Closed parts have no
boundary and are never touched, and parts that only come close are joined only where their open
borders lie within `tolerance` of each other, which is tied to the mesh's own vertex spacing.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from gimdiff_cli.mesh.parts import MeshPart, MeshParts

# Two border vertices of one chart are a seam (not neighbours along its border) only when they
# lie this many pixels apart in the image.
SELF_SEAM_PIXELS = 4.0
# Default snapping distance, in median edge lengths (the GIM's pixel spacing on the surface).
TOLERANCE = 1.5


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
    """Snap the seams between parts together (module docstring). tolerance: 3D distance; default
    1.5 x the median edge length. Returns a new MeshParts with normals cleared (recompute them)."""
    from scipy.spatial import cKDTree

    if not mesh.parts or (len(mesh.parts) < 2 and mesh.texture is None):
        return mesh  # one part and no image coordinates: no seam can be told from a border
    tol = TOLERANCE * spacing(mesh) if tolerance is None else float(tolerance)
    if tol <= 0:
        return mesh
    ids = [boundary_vertices(p.faces, len(p.vertices)) for p in mesh.parts]
    owner = np.concatenate([np.full(len(b), k) for k, b in enumerate(ids)])
    points = np.concatenate([p.vertices[b].astype(np.float64) for p, b in zip(mesh.parts, ids)])
    if len(points) < 2:
        return mesh
    # A chart can also meet itself (a cylinder's unwrap seam): vertices of one part pair up too
    # when they lie far apart in the image, so that a border never snaps onto its own next vertex.
    pixel = None
    if mesh.texture is not None and all(p.uv is not None for p in mesh.parts):
        h, w = mesh.texture.shape[:2]
        pixel = np.concatenate([p.uv[b].astype(np.float64) for p, b in zip(mesh.parts, ids)]) * [w, h]
    nearest = _nearest_other(cKDTree(points), points, owner, tol, pixel)
    target = points.copy()
    has = nearest >= 0
    mutual = has & (nearest[np.where(has, nearest, 0)] == np.arange(len(points)))
    target[mutual] = (points[mutual] + points[nearest[mutual]]) / 2.0
    rest = has & ~mutual
    target[rest] = target[nearest[rest]]  # one hop onto the partner's final position
    parts, start = [], 0
    for part, b in zip(mesh.parts, ids):
        v = part.vertices.copy()
        v[b] = target[start:start + len(b)].astype(v.dtype)
        start += len(b)
        parts.append(_drop_collapsed(replace(part, vertices=v, normals=None)))
    return replace(mesh, parts=parts)


def _nearest_other(tree, points: np.ndarray, owner: np.ndarray, tol: float, pixel: np.ndarray | None,
                   k: int = 16) -> np.ndarray:
    """For each point, the index of the nearest point within tol on another part (or on its own
    part but more than SELF_SEAM_PIXELS away in the image), or -1."""
    k = min(k, len(points))
    dist, idx = tree.query(points, k=k, distance_upper_bound=tol)
    idx = np.where(np.isfinite(dist), idx, -1)
    safe = np.clip(idx, 0, len(points) - 1)
    other = owner[safe] != owner[:, None]
    if pixel is not None:
        other |= np.linalg.norm(pixel[safe] - pixel[:, None], axis=2) > SELF_SEAM_PIXELS
    other &= idx >= 0
    other[idx == np.arange(len(points))[:, None]] = False
    first = np.argmax(other, axis=1)  # neighbours come sorted by distance
    found = other[np.arange(len(points)), first]
    return np.where(found, idx[np.arange(len(points)), first], -1)


def _drop_collapsed(part: MeshPart) -> MeshPart:
    f = part.faces
    p = part.vertices[f]
    keep = ~(np.all(p[:, 0] == p[:, 1], axis=1) | np.all(p[:, 1] == p[:, 2], axis=1) | np.all(p[:, 2] == p[:, 0], axis=1))
    return part if keep.all() else replace(part, faces=f[keep])


def open_boundary_length(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Total length of the edges used by one face only, after welding coincident positions
    (exactly equal float32 coordinates) and dropping the faces that welding collapses: how much
    crack and open border a mesh has, independent of how its parts index their vertices."""
    v = np.asarray(vertices, np.float32)
    _, weld = np.unique(v, axis=0, return_inverse=True)
    weld = weld.ravel()
    f = weld[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    if not len(f):
        return 0.0
    n = int(weld.max()) + 1
    edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    key, counts = np.unique(edges[:, 0].astype(np.int64) * n + edges[:, 1], return_counts=True)
    single = key[counts == 1]
    pos = np.zeros((n, 3), np.float64)
    pos[weld] = v
    return float(np.linalg.norm(pos[single // n] - pos[single % n], axis=1).sum())
