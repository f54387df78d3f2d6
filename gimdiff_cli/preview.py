"""Pictures of a GIM: the figure row (albedo | textured | clay renders) and the raw channels."""

from __future__ import annotations

import numpy as np

from gimdiff_cli.gim import GeometryImage

BACKGROUND = np.array([40, 40, 40], np.uint8)


def gim_panels(gim: GeometryImage) -> np.ndarray:
    """-> (H, 3 W + 2 pad, 3) uint8: the albedo atlas, positions as colours (unit box x, y, z ->
    r, g, b), and chart ids in distinct colours; background dark grey."""
    h, w = gim.resolution
    albedo = np.where(gim.mask[..., None], gim.albedo, BACKGROUND)
    pos = np.clip((gim.xyz + 0.5) * 255.0, 0, 255).astype(np.uint8)
    pos = np.where(gim.mask[..., None], pos, BACKGROUND)
    # A fixed hash of the chart id gives each chart a stable, well-spread colour.
    ids = gim.chart.astype(np.uint64)
    hashed = (ids * np.uint64(2654435761)) % np.uint64(2**24)
    colour = np.stack([(hashed >> np.uint64(s)) & np.uint64(255) for s in (16, 8, 0)], -1).astype(np.uint8)
    colour = (colour // 2 + 96).astype(np.uint8)
    charts = np.where(gim.mask[..., None], colour, BACKGROUND)
    pad = np.full((h, 4, 3), 255, np.uint8)
    return np.concatenate([albedo, pad, pos, pad, charts], axis=1)


def gim_figure(gim: GeometryImage, size: int = 384, explode: float = 0.0, mesh=None) -> np.ndarray:
    """The paper's figure row for a GIM: its albedo atlas | textured render | clay render, and an
    exploded view of the parts when `explode` > 0. `mesh` is what to render (the exported mesh,
    stitched or decimated); by default the GIM's plain extraction. No surface: the atlas alone."""
    from gimdiff_cli.mesh import extract_mesh
    from gimdiff_cli.render import figure_row, soup_from_mesh_parts

    mesh = extract_mesh(gim) if mesh is None else mesh
    if not mesh.parts:
        from PIL import Image

        return np.asarray(Image.fromarray(atlas_image(gim)).resize((size, size), Image.NEAREST))
    return figure_row(atlas_image(gim), soup_from_mesh_parts(mesh), size, explode=explode)


def atlas_image(gim: GeometryImage) -> np.ndarray:
    """(H, W, 3) uint8: the albedo inside the charts, black outside. What a generated atlas holds
    outside them is whatever the decoder paints (the default model's is trained to bleed the charts
    outward), never part of the object: the figure shows the charts as the mask cuts them."""
    return np.where(gim.mask[..., None], gim.albedo, 0).astype(np.uint8)
