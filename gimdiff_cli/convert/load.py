"""Read any mesh (glTF through convert/gltf.py, the rest through trimesh) into one flat,
normalised triangle soup with its materials.

The scene graph's transforms are applied (instanced meshes appear once per node; a node with a
negative determinant has its winding reversed, as glTF prescribes, so faces stay front-facing),
every face keeps its corners' positions, texture coordinates and material, and the whole object
goes into the unit box (bounding-box centre at the origin, longest side 1, Y up as the file has it).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gimdiff_cli.errors import InputError
from gimdiff_cli.gim.coords import normalize_to_unit_box

# Meshes beyond this are refused: rasterising, charting and welding hold a few arrays of this many
# corners, and no artist-made object worth a geometry image needs more (the GIM itself holds at
# most ~1.2M triangles at 768 px).
MAX_FACES = 2_000_000


@dataclass(frozen=True, eq=False)
class Material:
    """Base colour of a material: texture (H, W, 3) uint8 sRGB or None, times `factor` (4,)
    linear RGBA (glTF's baseColorFactor; the flat colour when there is no texture)."""

    name: str
    texture: np.ndarray | None
    factor: np.ndarray


@dataclass(frozen=True, eq=False)
class SourceMesh:
    """A mesh as faces with per-corner attributes, in the unit box.

    corners: (F, 3, 3) float64 positions; uv: (F, 3, 2) float64 texture coordinates (v up, as
    trimesh gives them; NaN for faces without any); material: (F,) int32 into `materials`;
    colors: (F, 3, 3) float32 linear RGB 0..1 vertex colours or None (1 for faces without); center, scale: the normalisation
    (unit box = (source - center) * scale); warnings: problems worth telling the user.
    """

    corners: np.ndarray
    uv: np.ndarray
    material: np.ndarray
    materials: list[Material]
    colors: np.ndarray | None
    center: np.ndarray
    scale: float
    warnings: list[str] = field(default_factory=list)

    @property
    def num_faces(self) -> int:
        return len(self.corners)


@dataclass(frozen=True, eq=False)
class Part:
    """One primitive placed in the scene, before normalisation: corners (F, 3, 3) float64 in the
    file's units after its node's transform (winding already reversed under a mirroring one);
    uv (F, 3, 2) float64 (v up; NaN without UVs); colors (F, 3, 3) float64 linear RGB 0..1 or
    None; material: index into the materials list it comes with."""

    corners: np.ndarray
    uv: np.ndarray
    colors: np.ndarray | None
    material: int


def load_mesh(path: str | os.PathLike, max_faces: int = MAX_FACES) -> SourceMesh:
    """Read `path` (GLB/glTF, OBJ + MTL, PLY, STL, OFF, ...); InputError names the file and the problem.

    glTF goes through gimdiff's own reader (convert/gltf.py: Draco, quantised and sparse
    accessors, texCoord, texture transforms, COLOR_0); everything else through trimesh."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    if path.suffix.lower() in (".glb", ".gltf"):
        from gimdiff_cli.convert.gltf import read_gltf

        parts, materials, warnings = read_gltf(path)
    else:
        warnings = _missing_textures(path)
        parts, materials = _read_trimesh(path)
    parts = [p for p in parts if len(p.corners)]
    if not parts:
        raise InputError(f"{path}: holds no triangle faces")
    corners = np.concatenate([p.corners for p in parts])
    if len(corners) > max_faces:
        raise InputError(f"{path}: {len(corners):,} faces is over the limit of {max_faces:,}")
    if not np.isfinite(corners).all():
        bad = int((~np.isfinite(corners).all(axis=(1, 2))).sum())
        raise InputError(f"{path}: {bad:,} faces have non-finite (NaN or infinite) vertex positions")
    flat, center, scale = normalize_to_unit_box(corners.reshape(-1, 3))
    colors = None
    if any(p.colors is not None for p in parts):  # parts without colours are white
        colors = np.concatenate([p.colors if p.colors is not None else np.ones((len(p.corners), 3, 3))
                                 for p in parts]).astype(np.float32)
    return SourceMesh(
        corners=flat.astype(np.float64).reshape(-1, 3, 3),
        uv=np.concatenate([p.uv for p in parts]),
        material=np.concatenate([np.full(len(p.corners), p.material, np.int32) for p in parts]),
        materials=materials,
        colors=colors,
        center=center,
        scale=scale,
        warnings=warnings,
    )


def _read_trimesh(path: Path) -> tuple[list[Part], list[Material]]:
    """Any format trimesh reads -> placed parts and their materials."""
    import trimesh

    try:
        scene = trimesh.load(path, force="scene", process=False)
    except Exception as e:  # trimesh raises many types for a bad file; the message says which
        raise InputError(f"{path}: cannot read as a mesh ({type(e).__name__}: {e})") from None
    parts, materials = [], []
    material_ids: dict[int, int] = {}
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        faces = np.asarray(geom.faces, dtype=np.int64)
        if np.linalg.det(transform[:3, :3]) < 0:
            faces = faces[:, ::-1]
        v = np.asarray(geom.vertices, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
        visual = geom.visual
        uv = getattr(visual, "uv", None) if getattr(visual, "kind", None) == "texture" else None
        if uv is not None and len(uv) == len(v):
            uv = np.asarray(uv, dtype=np.float64)[faces]
        else:
            uv = np.full((len(faces), 3, 2), np.nan)
        mat = getattr(visual, "material", None)
        key = id(mat)
        if key not in material_ids:
            material_ids[key] = len(materials)
            materials.append(_material(mat, f"material_{len(materials)}"))
        parts.append(Part(corners=v[faces], uv=uv, colors=_vertex_colors(visual, faces), material=material_ids[key]))
    return parts, materials


def _material(mat, name: str) -> Material:
    """trimesh PBRMaterial / SimpleMaterial / None -> Material (factor in linear RGBA 0..1)."""
    texture, factor = None, np.ones(4)
    if mat is not None:
        image = getattr(mat, "baseColorTexture", None)
        raw = getattr(mat, "baseColorFactor", None)
        if image is None and raw is None:  # OBJ's SimpleMaterial: map_Kd and Kd
            image = getattr(mat, "image", None)
            raw = getattr(mat, "diffuse", None)
            if image is not None:
                raw = None  # trimesh fills Kd in; viewers multiply, but OBJ files often carry a grey Kd
        if raw is not None:
            raw = np.asarray(raw).ravel()
            factor = raw / 255.0 if raw.dtype.kind in "iu" else raw.astype(np.float64)
            factor = np.concatenate([factor, np.ones(4 - len(factor))])[:4]
            if not hasattr(mat, "baseColorFactor"):  # an OBJ Kd is an sRGB-ish colour: linearise
                factor[:3] = srgb_to_linear(factor[:3])
        if image is not None:
            texture = np.asarray(image.convert("RGB"), dtype=np.uint8)
        name = getattr(mat, "name", None) or name
    return Material(name=name, texture=texture, factor=factor)


def _vertex_colors(visual, faces: np.ndarray) -> np.ndarray | None:
    """trimesh's vertex or face colours (uint8 sRGB, as PLY and OBJ hold them) -> (F, 3, 3)
    float64 linear RGB, or None."""
    kind = getattr(visual, "kind", None)
    if kind == "vertex":
        rgb = np.asarray(visual.vertex_colors, dtype=np.uint8)[faces][..., :3]
    elif kind == "face":
        rgb = np.repeat(np.asarray(visual.face_colors, dtype=np.uint8)[:, None, :3], 3, axis=1)
    else:
        return None
    return srgb_to_linear(rgb / 255.0)


def _missing_textures(path: Path) -> list[str]:
    """Texture files an OBJ's MTL names that are not on disk (trimesh drops them silently)."""
    if path.suffix.lower() != ".obj":
        return []
    out = []
    text = path.read_text(errors="replace")
    for mtl_name in re.findall(r"^\s*mtllib\s+(.+?)\s*$", text, re.M):
        mtl = path.parent / mtl_name
        if not mtl.is_file():
            out.append(f"{path}: material library {mtl_name} is missing; using flat colours")
            continue
        for tex in re.findall(r"^\s*map_Kd\s+(?:-\S+\s+\S+\s+)*(.+?)\s*$", mtl.read_text(errors="replace"), re.M):
            if not (mtl.parent / tex).is_file():
                out.append(f"{path}: texture {tex} named by {mtl_name} is missing; using the flat colour")
    return out


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)
