"""Vertex normals."""

from __future__ import annotations

import numpy as np

# Vertices that no face touches have no normal of their own; glTF wants unit normals everywhere,
# so they get +Y (extraction and stitching leave no such vertex; other callers may).
FALLBACK_NORMAL = np.array([0.0, 1.0, 0.0], np.float32)
# A face no higher than this many pixel spacings over a base of one spacing (doubled area at most
# DEGENERATE_HEIGHT spacing^2) is degenerate. Converted meshes have two clusters: collinear or
# coincident boundary-ring pixels under 1e-5 (float32 rounding) and real faces, almost all above
# 1e-3; dropping a face this low moves no surface point visibly.
DEGENERATE_HEIGHT = 1e-4


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """vertices: (V, 3), faces: (F, 3) -> (F, 3) float32 cross products (b - a) x (c - a): normals
    scaled by twice the face area, pointing outwards for counter-clockwise faces."""
    v = np.asarray(vertices, dtype=np.float32)
    a, b, c = (np.take(v, faces[:, k], axis=0) for k in range(3))
    return np.cross(b - a, c - a)


def degenerate_faces(vertices: np.ndarray, faces: np.ndarray, spacing: float,
                     height: float = DEGENERATE_HEIGHT) -> np.ndarray:
    """vertices: (V, 3), faces: (F, 3), spacing: the mesh's pixel spacing (3D units) -> (F,) bool,
    the faces whose doubled area is at most height * spacing^2 (module constant)."""
    n = face_normals(vertices, faces).astype(np.float64)
    return np.sqrt(np.einsum("ij,ij->i", n, n)) <= height * spacing * spacing


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """vertices: (V, 3), faces: (F, 3) -> (V, 3) float32 unit normals, the area-weighted mean of
    the normals of the faces around each vertex."""
    n_v = len(vertices)
    # Each face's (area-weighted) normal summed onto its three corners: one bincount per axis, no
    # sort, and no scipy on the generation path (mesh/labels.py says why).
    corner_normals = np.repeat(face_normals(vertices, faces).astype(np.float64), 3, axis=0)
    corners = np.asarray(faces).ravel()
    acc = np.stack([np.bincount(corners, weights=corner_normals[:, k], minlength=n_v) for k in range(3)], axis=1)
    length = np.linalg.norm(acc, axis=1)
    ok = length > 0
    out = np.empty((n_v, 3), np.float32)
    out[ok] = acc[ok] / length[ok, None]
    out[~ok] = FALLBACK_NORMAL
    return out


def split_creases(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray,
                  angle_deg: float = 60.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep creases sharp: a face corner whose face normal is more than `angle_deg` from the
    smooth vertex normal gets its own copy of the vertex with the face's normal.

    vertices (V, 3), faces (F, 3), normals (V, 3) smooth unit normals -> (faces (F, 3) into the
    grown vertex list, source (V',) index of each vertex's original (so UVs and positions copy
    exactly), normals (V', 3)). Flat regions and gentle curvature keep one vertex per position.
    """
    fn = face_normals(vertices, faces).astype(np.float64)
    length = np.linalg.norm(fn, axis=1, keepdims=True)
    fn /= np.maximum(length, 1e-30)
    corner_n = normals[faces].astype(np.float64)  # (F, 3, 3)
    cos = np.einsum("fkc,fc->fk", corner_n, fn)
    # Zero-area faces have no direction of their own: they keep the smooth normals.
    sharp = (cos < np.cos(np.radians(angle_deg))) & (length > 0)
    if not sharp.any():
        return faces, np.arange(len(vertices)), normals
    f_idx, k_idx = np.nonzero(sharp)
    # One new vertex per (original vertex, face) corner that breaks away from the smooth normal.
    new_ids = len(vertices) + np.arange(len(f_idx))
    out_faces = faces.copy()
    source = np.concatenate([np.arange(len(vertices)), faces[f_idx, k_idx]])
    out_faces[f_idx, k_idx] = new_ids
    out_normals = np.concatenate([normals, fn[f_idx].astype(np.float32)])
    return out_faces, source, out_normals
