"""Camera, shading and layouts for mesh pictures (see render/raster.py for the rasteriser)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from gimdiff_cli.render.raster import rasterize_depth

BACKGROUND = np.array([245, 245, 245], np.uint8)
CLAY = np.array([200, 196, 188], np.float64)
_LIGHT = np.array([-0.35, 0.6, 0.72]) / np.linalg.norm([-0.35, 0.6, 0.72])


@dataclass(frozen=True, eq=False)
class Soup:
    """What a render needs: corners (F, 3, 3) object space (Y up), corner normals (F, 3, 3) or None
    (flat shading), part (F,) int, and albedo(face (N,), bary (N, 3)) -> (N, 3) uint8 or None."""

    corners: np.ndarray
    normals: np.ndarray | None
    part: np.ndarray
    albedo: Callable[[np.ndarray, np.ndarray], np.ndarray] | None


def soup_from_mesh_parts(mesh) -> Soup:
    """A MeshParts (extracted from a GIM) with its texture and smooth normals."""
    from gimdiff_cli.mesh.texture import sample_texture

    mesh = mesh.with_normals()
    corners = np.concatenate([p.vertices[p.faces] for p in mesh.parts]).astype(np.float64)
    normals = np.concatenate([p.normals[p.faces] for p in mesh.parts]).astype(np.float64)
    part = np.concatenate([np.full(len(p.faces), k) for k, p in enumerate(mesh.parts)])
    albedo = None
    if mesh.texture is not None and all(p.uv is not None for p in mesh.parts):
        uv = np.concatenate([p.uv[p.faces] for p in mesh.parts]).astype(np.float64)
        texture = mesh.texture

        def albedo(face: np.ndarray, bary: np.ndarray) -> np.ndarray:
            st = np.einsum("nk,nkc->nc", bary, uv[face])
            return np.clip(sample_texture(texture, st), 0, 255).astype(np.uint8)

    return Soup(corners=corners, normals=normals, part=part, albedo=albedo)


def soup_from_source(mesh) -> Soup:
    """A SourceMesh (any mesh file, convert/load.py): flat shading, its materials' colours."""
    from gimdiff_cli.convert.albedo import sample_albedo

    return Soup(corners=mesh.corners, normals=None, part=mesh.material.astype(np.int64),
                albedo=lambda face, bary: sample_albedo(mesh, face, bary))


def render(soup: Soup, size: int = 512, azimuth: float = 35.0, elevation: float = 20.0,
           textured: bool = True, explode: float = 0.0) -> np.ndarray:
    """-> (size, size, 3) uint8: an orthographic view from (azimuth, elevation) degrees, the object
    fitted to the frame; `textured` False gives the clay (untextured) look; `explode` > 0 moves
    every part away from the object's centre by that multiple of its offset."""
    corners = soup.corners
    if explode > 0:
        corners = _exploded(corners, soup.part, explode)
    flat = corners.reshape(-1, 3)
    centre = (flat.min(0) + flat.max(0)) / 2
    rot = _rotation(azimuth, elevation)
    cam = (corners - centre) @ rot.T  # x right, y up, z towards the camera
    radius = max(float(np.linalg.norm(cam.reshape(-1, 3), axis=1).max()), 1e-12)
    scale = 0.46 * size / radius
    screen = np.stack([size / 2 + scale * cam[..., 0], size / 2 - scale * cam[..., 1]], axis=-1)
    face, bary = rasterize_depth(screen, cam[..., 2], size, size)
    image = np.empty((size, size, 3), np.uint8)
    image[:] = BACKGROUND
    hit = face >= 0
    f, b = face[hit], bary[hit].astype(np.float64)
    if soup.normals is not None:
        n = np.einsum("nk,nkc->nc", b, soup.normals[f]) @ rot.T
    else:
        e1, e2 = cam[f, 1] - cam[f, 0], cam[f, 2] - cam[f, 0]
        n = np.cross(e1, e2)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    n[n[:, 2] < 0] *= -1  # two-sided: a back face seen through a crack is lit like a front face
    shade = (0.3 + 0.7 * np.clip(n @ _LIGHT, 0, 1))[:, None]
    base = soup.albedo(f, b).astype(np.float64) if (textured and soup.albedo is not None) else CLAY
    image[hit] = np.clip(base * shade, 0, 255).astype(np.uint8)
    return image


def figure_row(atlas: np.ndarray | None, soup: Soup, size: int = 384, explode: float = 0.0,
               azimuth: float = 35.0, elevation: float = 20.0) -> np.ndarray:
    """The paper's figure row: albedo atlas (when given) | textured render | clay render, and an
    exploded textured view when `explode` > 0; panels size x size, white gaps between them."""
    panels = []
    if atlas is not None:
        from PIL import Image

        panels.append(np.asarray(Image.fromarray(atlas).resize((size, size), Image.NEAREST)))
    panels.append(render(soup, size, azimuth, elevation, textured=True))
    panels.append(render(soup, size, azimuth, elevation, textured=False))
    if explode > 0:
        panels.append(render(soup, size, azimuth, elevation, textured=True, explode=explode))
    gap = np.full((size, 6, 3), 255, np.uint8)
    out = [panels[0]]
    for p in panels[1:]:
        out += [gap, p]
    return np.concatenate(out, axis=1)


def _rotation(azimuth: float, elevation: float) -> np.ndarray:
    a, e = np.radians(azimuth), np.radians(elevation)
    ry = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    rx = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    return rx @ ry


def _exploded(corners: np.ndarray, part: np.ndarray, factor: float) -> np.ndarray:
    centroid = corners.mean(axis=1)
    n = int(part.max()) + 1
    counts = np.maximum(np.bincount(part, minlength=n), 1)[:, None]
    part_centre = np.stack([np.bincount(part, weights=centroid[:, d], minlength=n) for d in range(3)], 1) / counts
    centre = (corners.reshape(-1, 3).min(0) + corners.reshape(-1, 3).max(0)) / 2
    return corners + (factor * (part_centre - centre))[part][:, None, :]
