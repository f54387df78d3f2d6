"""Texture preparation for extracted meshes."""

from __future__ import annotations

import numpy as np


def bleed_texture(albedo: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """albedo: (H, W, 3) uint8, mask: (H, W) bool -> (H, W, 3) uint8 with every pixel outside the
    mask set to the colour of its nearest pixel inside.

    Texture filtering (bilinear, and mipmaps most of all) reads texels beyond a triangle's own; the
    background of a generated atlas is noise and that of a converted one is arbitrary, so without
    this a viewer shows dark or coloured fringes along every chart border. Pixels inside the mask
    are unchanged.
    """
    from scipy import ndimage

    mask = np.asarray(mask, dtype=bool)
    if mask.all() or not mask.any():
        return np.array(albedo, copy=True)
    idx = ndimage.distance_transform_edt(~mask, return_distances=False, return_indices=True)
    return albedo[idx[0], idx[1]]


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
