"""UVs for faces that have none, from xatlas, surviving xatlas's crashes.

xatlas runs in a forked child (convert/isolate.py). When the child dies (xatlas 0.0.11 segfaults
on some closed smooth surfaces, e.g. an exact icosphere of 81,920 faces), the faces are cut in
two across the longest extent of their centres and each half is unwrapped on its own, up to
MAX_DEPTH times deep (at most 2^MAX_DEPTH pieces). xatlas cuts such a surface into charts
anyway: a cut of ours only adds one seam, and the halves of an open surface are what it
handles well (each half of that icosphere unwraps in 0.1 s). The pieces' UVs overlap in UV
space, which does not matter: charts.py finds charts by UV connectivity, and a cut leaves the
two sides with distinct UVs.
"""

from __future__ import annotations

import numpy as np

from gimdiff_cli.convert.isolate import ChildCrashed, ChildFailed, call_in_child

# Halvings tried after a crash before giving up: 16 pieces.
MAX_DEPTH = 4


class UnwrapFailed(RuntimeError):
    """xatlas could not unwrap the faces, even cut into pieces (the message says how)."""


def face_uvs(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unwrap a welded mesh -> (F, 3, 2) float64 UVs per face corner.

    vertices: (V, 3) float32, unit box; faces: (F, 3) uint32 indices into vertices. Raises
    UnwrapFailed when xatlas fails, or crashes on a piece that MAX_DEPTH halvings leave."""
    try:
        return _unwrap(vertices, faces, 0)
    except ChildFailed as e:
        raise UnwrapFailed(f"xatlas could not unwrap {len(faces)} faces without UVs ({e})") from None
    except ChildCrashed as e:
        raise UnwrapFailed(f"xatlas crashed ({e.how}) unwrapping {len(faces)} faces without UVs, "
                           f"also when cut into {2 ** MAX_DEPTH} pieces") from None


def _unwrap(vertices: np.ndarray, faces: np.ndarray, depth: int) -> np.ndarray:
    try:
        indices, uvs = call_in_child(_parametrize, vertices, faces)
        return uvs.astype(np.float64)[indices]
    except ChildCrashed:
        if depth == MAX_DEPTH or len(faces) < 2:
            raise
    out = np.empty((len(faces), 3, 2))
    for part in _halves(vertices, faces):
        used, local = np.unique(faces[part], return_inverse=True)
        out[part] = _unwrap(vertices[used], local.reshape(-1, 3).astype(np.uint32), depth + 1)
    return out


def _parametrize(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """xatlas's parametrisation -> (indices (F, 3) into uvs, uvs (V', 2) float32 in [0, 1])."""
    import xatlas

    _, indices, uvs = xatlas.parametrize(vertices, faces)
    return indices, uvs


def _halves(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two (F,) bool masks splitting the faces at the median of their centres along the axis
    where the centres spread most (neither empty for two or more faces)."""
    centres = vertices[faces].mean(axis=1)
    axis = int(np.argmax(np.ptp(centres, axis=0)))
    order = np.argsort(centres[:, axis], kind="stable")
    first = np.zeros(len(faces), bool)
    first[order[: len(faces) // 2]] = True
    return first, ~first
