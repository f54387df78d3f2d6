"""Surface colour at sample points, by glTF's rule for baseColor: the factor, times the texture
where the face has UVs, times the vertex colours (COLOR_0) where the mesh has them; OBJ's
map_Kd/Kd and PLY's vertex colours follow the same rule."""

from __future__ import annotations

import numpy as np

from gimdiff_cli.convert.source import SourceMesh, linear_to_srgb, srgb_to_linear
from gimdiff_cli.mesh.texture import sample_texture


def sample_albedo(mesh: SourceMesh, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """face: (N,) source face per sample, bary: (N, 3) barycentric coordinates -> (N, 3) uint8 sRGB.

    Products are taken in linear RGB; vertex colours are interpolated in linear RGB too (glTF's
    COLOR_0 is linear)."""
    out = np.empty((len(face), 3), np.float64)  # linear RGB
    mat = mesh.material[face]
    uv = np.einsum("nk,nkc->nc", bary, mesh.uv[face])
    for m in np.unique(mat):
        sel = np.flatnonzero(mat == m)
        material = mesh.materials[m]
        colour = np.broadcast_to(material.factor[:3], (len(sel), 3)).copy()
        if material.texture is not None:
            textured = np.isfinite(uv[sel, 0])
            colour[textured] *= srgb_to_linear(sample_texture(material.texture, uv[sel[textured]]) / 255.0)
        out[sel] = colour
    if mesh.colors is not None:
        out *= np.einsum("nk,nkc->nc", bary, mesh.colors[face].astype(np.float64))
    return np.round(linear_to_srgb(out) * 255.0).astype(np.uint8)
