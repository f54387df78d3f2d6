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
