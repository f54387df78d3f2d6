"""Surface colour at sample points: base-colour texture times its factor, else vertex colours,
else the flat material colour (glTF's rules for baseColor, which OBJ's map_Kd/Kd follow too)."""

from __future__ import annotations

import numpy as np

from gimdiff_cli.convert.load import SourceMesh, linear_to_srgb, srgb_to_linear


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
