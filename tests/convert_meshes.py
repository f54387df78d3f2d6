"""Small meshes with known answers for the convert tests, written as real files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image


def textured(vertices, faces, uv, image=None, color=None) -> trimesh.Trimesh:
    material = trimesh.visual.material.PBRMaterial(
        baseColorTexture=image, baseColorFactor=color if color is not None else [255, 255, 255, 255])
    visual = trimesh.visual.TextureVisuals(uv=np.asarray(uv, float), material=material)
    return trimesh.Trimesh(vertices=np.asarray(vertices, float), faces=np.asarray(faces), visual=visual, process=False)


def cube_six_islands() -> trimesh.Trimesh:
    """A unit cube whose six faces are six separate UV islands in a 3x2 atlas, wound outwards
    (the training sample generator's box), with a flat red texture."""
    from gimdiff_cli.train.sample_data import box

    verts, faces, uvs = box([1.0, 1.0, 1.0])
    image = Image.fromarray(np.tile(np.array([[200, 40, 40]], np.uint8), (64, 64, 1)))
    return textured(verts, faces, uvs, image=image)


def quad(uv_mirrored: bool = False, offset=(0.0, 0.0, 0.0), image=None, color=None) -> trimesh.Trimesh:
    """A unit square in the XY plane facing +Z, CCW from +Z; its UVs optionally mirrored."""
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float) + offset
    uv = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]])
    if uv_mirrored:
        uv[:, 0] = 1.0 - uv[:, 0]
    return textured(v, [[0, 1, 2], [0, 2, 3]], uv, image=image, color=color)


def grid_sheet(n: int = 8, uv_of=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An n x n grid of quads over [0,1]^2 (positions z = 0), faces CCW from +Z, uv = positions."""
    i, j = np.mgrid[0:n + 1, 0:n + 1]
    v = np.stack([j / n, i / n, np.zeros_like(i, float)], -1).reshape(-1, 3)
    idx = (i * (n + 1) + j)[:-1, :-1].ravel()
    faces = np.concatenate([np.stack([idx, idx + 1, idx + n + 2], 1), np.stack([idx, idx + n + 2, idx + n + 1], 1)])
    uv = v[:, :2].copy() if uv_of is None else uv_of(v)
    return v, faces, uv


def helix_strip(turns: float = 1.6, segments: int = 96) -> trimesh.Trimesh:
    """A strip that climbs a helix in 3D (never touching itself) but whose UVs run round an
    annulus more than once: locally injective, globally overlapping."""
    t = np.linspace(0, turns * 2 * np.pi, segments + 1)
    inner = np.stack([np.cos(t), t * 0.1, np.sin(t)], 1)
    outer = np.stack([1.3 * np.cos(t), t * 0.1, 1.3 * np.sin(t)], 1)
    v = np.concatenate([inner, outer])
    uv = np.concatenate([np.stack([0.5 + 0.3 * np.cos(t), 0.5 + 0.3 * np.sin(t)], 1),
                         np.stack([0.5 + 0.45 * np.cos(t), 0.5 + 0.45 * np.sin(t)], 1)])
    k = np.arange(segments)
    m = segments + 1
    faces = np.concatenate([np.stack([k, k + m, k + m + 1], 1), np.stack([k, k + m + 1, k + 1], 1)])
    return textured(v, faces, uv, color=[30, 200, 60, 255])


def save(mesh_or_scene, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh_or_scene.export(path)
    return path
