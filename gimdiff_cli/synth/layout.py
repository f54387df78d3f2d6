"""UV layout of one part: every island scaled to its surface area, shelf-packed into [0, 1]^2.

Equal-area islands give every region of a part the same texel density, so a pattern drawn in
texture space at a frequency in cycles per unit length (textures.py) has that frequency on the
surface too. Islands keep their orientation (no quarter turns), so a lathe's stripes stay rings.
"""

from __future__ import annotations

import numpy as np

from gimdiff_cli.synth.shapes import Surface

# Target row widths tried by the shelf packer, as multiples of sqrt(total island area).
_ROW_WIDTHS = (0.9, 1.0, 1.15, 1.3, 1.6, 2.0)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) areas of triangles: vertices (V, 3) or (V, 2), faces (F, 3); signed for 2D
    (positive counter-clockwise)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    e1, e2 = b - a, c - a
    if vertices.shape[1] == 2:
        return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)


def pack_islands(surface: Surface, gap: float = 0.02) -> tuple[np.ndarray, float]:
    """Lay out `surface`'s islands in the unit square.

    Returns (uv (V, 2) float64 in [0, 1], scale): scale is UV units per unit of surface length,
    the same for every island. Islands are at least about `gap` (UV units) apart and from the
    border.
    """
    island, faces = surface.island, surface.faces
    k = surface.num_islands
    of_face = island[faces[:, 0]]
    area3 = np.bincount(of_face, face_areas(surface.vertices, faces), minlength=k)
    area2 = np.bincount(of_face, face_areas(surface.uv, faces), minlength=k)
    if (area2 <= 0).any():
        raise ValueError("an island has no positive UV area (clockwise or degenerate raw UVs)")
    uv = surface.uv * np.sqrt(area3 / area2)[island][:, None]
    lo = np.full((k, 2), np.inf)
    hi = np.full((k, 2), -np.inf)
    np.minimum.at(lo, island, uv)
    np.maximum.at(hi, island, uv)
    size = hi - lo
    # The gap is fixed in final UV units; the scale it needs is known only after packing.
    _, extent = _best_shelves(size, 0.0)
    spacing = gap * extent
    offsets, extent = _best_shelves(size, spacing)
    scale = (1.0 - gap) / (extent + spacing)
    uv = (uv - lo[island] + offsets[island] + 0.5 * spacing) * scale + 0.5 * gap
    return np.clip(uv, 0.0, 1.0), float(scale)


def _best_shelves(size: np.ndarray, spacing: float) -> tuple[np.ndarray, float]:
    """Shelf packings of (K, 2) boxes at several row widths -> (offsets (K, 2), extent) of the
    one whose longer side (the extent) is shortest."""
    side = np.sqrt((size + spacing).prod(axis=1).sum())
    widths = [max(f * side, size[:, 0].max()) for f in _ROW_WIDTHS]
    return min((_shelves(size, spacing, w) for w in widths), key=lambda t: t[1])


def _shelves(size: np.ndarray, spacing: float, width: float) -> tuple[np.ndarray, float]:
    """Tallest first, left to right, a new row when `width` is reached. A loop over islands (a
    part has a handful)."""
    order = np.argsort(-size[:, 1], kind="stable")
    offsets = np.zeros_like(size)
    x = y = row = used = 0.0
    for i in order:
        w, h = size[i]
        if x > 0 and x + w > width:
            x, y, row = 0.0, y + row + spacing, 0.0
        offsets[i] = (x, y)
        used = max(used, x + w)
        x += w + spacing
        row = max(row, h)
    return offsets, max(used, y + row)
