"""Texture preparation for extracted meshes."""

from __future__ import annotations

import numpy as np

# Images up to this many pixels (128 x 128) find their nearest inside pixels by jump flooding,
# larger ones with scipy (nearest_inside): an atlas of 144 charts took 6, 19 and 67 ms at 64, 128
# and 256 px (session 11's host), against scipy's 2.4 ms at 256 plus its import, about 0.65 s
# once per process. Up to 128 px a generation is quicker without scipy even in a long batch job.
JUMP_FLOOD_MAX_PIXELS = 128 * 128


def nearest_inside(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """mask: (H, W) bool with at least one True -> (rows, cols), each (H, W) int64: for every pixel
    a nearest pixel inside the mask (itself inside it).

    Up to JUMP_FLOOD_MAX_PIXELS by jump flooding (Rong and Tan 2006) with one extra pass at step
    1: each pass offers every pixel the picks of its eight neighbours `step` away, steps halving
    from half the image down to 1, (H W log max(H, W)) work in whole-array operations. Its pick is
    exact but in rare configurations, where it is an inside pixel a fraction of a pixel further
    than the nearest (tests/test_texture.py bounds it). At the default model's 64 px it takes 6 ms
    and spares the generation path scipy's import (mesh/labels.py says why); at 768 px it is about
    30 times slower than scipy's exact transform (0.75 s against 0.025 s), which larger images use.
    """
    m = np.asarray(mask, dtype=bool)
    if m.size > JUMP_FLOOD_MAX_PIXELS:
        from scipy import ndimage

        rows, cols = ndimage.distance_transform_edt(~m, return_distances=False, return_indices=True)
        return rows.astype(np.int64), cols.astype(np.int64)
    return _jump_flood(m)


def _jump_flood(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`nearest_inside` for small images (its docstring)."""
    h, w = m.shape
    yy, xx = np.mgrid[0:h, 0:w]
    rows, cols = np.where(m, yy, -1), np.where(m, xx, -1)
    best = np.where(m, 0, np.iinfo(np.int64).max)
    step = 1 << max(int(max(h, w) - 1).bit_length() - 1, 0)
    steps = []
    while step >= 1:
        steps.append(step)
        step //= 2
    for step in steps + [1]:
        for dy in (-step, 0, step):
            for dx in (-step, 0, step):
                if (dy == 0 and dx == 0) or abs(dy) >= h or abs(dx) >= w:
                    continue
                # Pixel (y, x) is offered the pick of (y + dy, x + dx): the overlapping windows.
                to_y, from_y = slice(max(-dy, 0), h - max(dy, 0)), slice(max(dy, 0), h - max(-dy, 0))
                to_x, from_x = slice(max(-dx, 0), w - max(dx, 0)), slice(max(dx, 0), w - max(-dx, 0))
                r, c = rows[from_y, from_x], cols[from_y, from_x]
                d = np.where(r >= 0, (r - yy[to_y, to_x]) ** 2 + (c - xx[to_y, to_x]) ** 2, np.iinfo(np.int64).max)
                better = d < best[to_y, to_x]
                rows[to_y, to_x][better], cols[to_y, to_x][better] = r[better], c[better]
                best[to_y, to_x][better] = d[better]
    return rows, cols


def bleed_texture(albedo: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """albedo: (H, W, 3) uint8, mask: (H, W) bool -> (H, W, 3) uint8 with every pixel outside the
    mask set to the colour of a nearest pixel inside (`nearest_inside`).

    Texture filtering (bilinear, and mipmaps most of all) reads texels beyond a triangle's own; the
    background of a generated atlas is noise and that of a converted one is arbitrary, so without
    this a viewer shows dark or coloured fringes along every chart border. Pixels inside the mask
    are unchanged.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.all() or not mask.any():
        return np.array(albedo, copy=True)
    rows, cols = nearest_inside(mask)
    return albedo[rows, cols]


def sample_texture(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup with repeat wrapping (glTF's default sampler).

    image: (H, W, 3) uint8, row 0 at the top; uv: (N, 2) with v up (v = 1 is the top row).
    Returns (N, 3) float64 in 0..255.
    """
    h, w = image.shape[:2]
    x = uv[:, 0] * w - 0.5
    y = (1.0 - uv[:, 1]) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64) % w, y0.astype(np.int64) % h
    x1, y1 = (x0 + 1) % w, (y0 + 1) % h
    flat = image.reshape(-1, image.shape[2])

    def tap(yy: np.ndarray, xx: np.ndarray) -> np.ndarray:  # gather uint8 texels, then widen
        return np.take(flat, yy * w + xx, axis=0).astype(np.float64)

    return ((tap(y0, x0) * (1 - fx) + tap(y0, x1) * fx) * (1 - fy)
            + (tap(y1, x0) * (1 - fx) + tap(y1, x1) * fx) * fy)
