"""A small vectorised z-buffer rasteriser for pictures of meshes on any CPU, headless.

Triangles are projected orthographically, every pixel centre inside a triangle's screen bounding
box is a candidate (enumerated with np.repeat, in chunks that bound memory), candidates inside
the triangle (either winding: charts' back faces show through cracks) are depth-sorted per pixel
in one integer sort, and the nearest wins. Returns per-pixel face ids and barycentrics, so the
caller shades as it likes. About a second for 1M triangles at 512 x 512 on one core.
"""

from __future__ import annotations

import numpy as np

from gimdiff_cli.arrays import group_offsets

_MAX_CANDIDATES = 1 << 22


def rasterize_depth(screen: np.ndarray, depth: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """screen: (F, 3, 2) float pixel coordinates (x = column, y = row; centres at +0.5);
    depth: (F, 3) float, larger is nearer the camera.
    Returns face (H, W) int64 (-1 for background) and bary (H, W, 3) float32."""
    face = np.full(height * width, -1, np.int64)
    bary = np.zeros((height * width, 3), np.float32)
    best = np.full(height * width, -np.inf)
    lo = np.floor(screen.min(axis=1) - 0.5).astype(np.int64) + 1  # first centre at or after the min
    hi = np.floor(screen.max(axis=1) - 0.5).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [width - 1, height - 1])
    size = np.maximum(hi - lo + 1, 0)
    count = size[:, 0] * size[:, 1]
    faces = np.flatnonzero(count > 0)
    if not len(faces):
        return face.reshape(height, width), bary.reshape(height, width, 3)
    ends = np.cumsum(count[faces])
    start = 0
    while start < len(faces):
        base = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, base + _MAX_CANDIDATES, side="right")), start + 1)
        _draw(faces[start:stop], screen, depth, lo, size, count, width, face, bary, best)
        start = stop
    return face.reshape(height, width), bary.reshape(height, width, 3)


def _draw(fid, screen, depth, lo, size, count, width, face, bary, best) -> None:
    n = count[fid]
    f = np.repeat(fid, n)
    k = group_offsets(n)
    w = size[f, 0]
    px = lo[f, 0] + k % w
    py = lo[f, 1] + k // w
    p = np.stack([px + 0.5, py + 0.5], axis=1)
    a, b, c = screen[f, 0], screen[f, 1], screen[f, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    w0 = (b[:, 0] - p[:, 0]) * (c[:, 1] - p[:, 1]) - (b[:, 1] - p[:, 1]) * (c[:, 0] - p[:, 0])
    w1 = (c[:, 0] - p[:, 0]) * (a[:, 1] - p[:, 1]) - (c[:, 1] - p[:, 1]) * (a[:, 0] - p[:, 0])
    ok = np.abs(area) > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):  # degenerate faces are masked by `ok`
        l0, l1 = w0 / area, w1 / area
        l2 = 1.0 - l0 - l1
    inside = ok & (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
    if not inside.any():  # only slivers, needles or sub-pixel faces in this chunk
        return
    f, l0, l1, l2 = f[inside], l0[inside], l1[inside], l2[inside]
    pix = py[inside] * width + px[inside]
    z = l0 * depth[f, 0] + l1 * depth[f, 1] + l2 * depth[f, 2]
    # Nearest first within each pixel, then keep each pixel's first candidate if it beats the buffer.
    order = np.lexsort((-z, pix))
    pix, z = pix[order], z[order]
    first = np.r_[True, pix[1:] != pix[:-1]]
    sel = order[first]
    pix, z = pix[first], z[first]
    win = z > best[pix]
    pix, sel = pix[win], sel[win]
    best[pix] = z[win]
    face[pix] = f[sel]
    bary[pix] = np.stack([l0[sel], l1[sel], l2[sel]], axis=1)
