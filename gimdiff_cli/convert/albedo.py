"""Surface colour at sample points: base-colour texture times its factor, else vertex colours,
else the flat material colour (glTF's rules for baseColor, which OBJ's map_Kd/Kd follow too)."""

from __future__ import annotations

import numpy as np

from gimdiff_cli.convert.load import SourceMesh, linear_to_srgb, srgb_to_linear
from gimdiff_cli.mesh.texture import sample_texture


def sample_albedo(mesh: SourceMesh, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """face: (N,) source face per sample, bary: (N, 3) barycentric coordinates -> (N, 3) uint8 sRGB."""
    out = np.empty((len(face), 3), np.float64)  # linear RGB
    mat = mesh.material[face]
    uv = np.einsum("nk,nkc->nc", bary, mesh.uv[face])
    for m in np.unique(mat):
        sel = mat == m
        material = mesh.materials[m]
        colour = np.broadcast_to(material.factor[:3], (int(sel.sum()), 3)).copy()
        textured = sel & np.isfinite(uv[:, 0]) if material.texture is not None else np.zeros_like(sel)
        if textured.any():
            tex = sample_texture(material.texture, uv[textured])
            colour[textured[sel]] *= srgb_to_linear(tex / 255.0)
        elif mesh.colors is not None:
            rgb = np.einsum("nk,nkc->nc", bary[sel], mesh.colors[face[sel]].astype(np.float64))
            colour *= srgb_to_linear(rgb / 255.0)
        out[sel] = colour
    return np.round(linear_to_srgb(out) * 255.0).astype(np.uint8)
