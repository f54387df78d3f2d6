"""Read any mesh (glTF through convert/gltf.py, the rest through trimesh) into one flat,
normalised triangle soup with its materials.

The scene graph's transforms are applied (instanced meshes appear once per node; a node with a
negative determinant has its winding reversed, as glTF prescribes, so faces stay front-facing),
every face keeps its corners' positions, texture coordinates and material, and the whole object
goes into the unit box (bounding-box centre at the origin, longest side 1, Y up as the file has it).

No bad data gets past this module (issue 15, item 3); later stages may assume finite corners, at
least one face of non-zero area, and UVs that are finite on every corner of a face or NaN on all
three. For OBJ, PLY and the rest, whatever trimesh raises on garbage becomes one InputError line
naming the file, and what it returns is checked the way convert/gltf.py checks accessors: vertices
(N, 3), face indices in range, positions finite (an error: see gltf.py for why a NaN position is
refused rather than repaired); non-finite or absurd UVs leave their faces without UVs and non-finite
vertex colours become white, with a warning; a texture that cannot be decoded gives a warning and
the flat colour. trimesh's own log lines become warnings instead of stray lines on stderr.
"""

from __future__ import annotations

import logging
import os
import re
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from gimdiff_cli.convert.source import (MAX_FACES, MIN_FACE_AREA, Material, Part, SourceMesh, clean_uv, decode_rgb,
                                        one_line, reason, srgb_to_linear, triangle_areas_3d)
from gimdiff_cli.errors import InputError
from gimdiff_cli.gim.coords import normalize_to_unit_box

# What `gimdiff convert` is documented to read, and what a folder batch picks up. trimesh reads a
# few more (a standalone .drc, archives), which single files may still be.
MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".stl", ".off")


def load_mesh(path: str | os.PathLike, max_faces: int = MAX_FACES) -> SourceMesh:
    """Read `path` (GLB/glTF, OBJ + MTL, PLY, STL, OFF, ...); InputError names the file and the problem.

    glTF goes through gimdiff's own reader (convert/gltf.py: Draco, quantised and sparse
    accessors, texCoord, texture transforms, COLOR_0); everything else through trimesh."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    if path.stat().st_size == 0:  # an interrupted download or copy: say so, not what each parser makes of it
        raise InputError(f"{path}: is empty (0 bytes)")
    _check_format(path)
    if path.suffix.lower() in (".glb", ".gltf"):
        from gimdiff_cli.convert.gltf import read_gltf

        parts, materials, notes = read_gltf(path, max_faces)
    else:
        notes = _missing_textures(path)
        parts, materials = _read_trimesh(path, notes)
    parts = [p for p in parts if len(p.corners)]
    if not parts:
        raise InputError(f"{path}: holds no triangle faces")
    total = sum(len(p.corners) for p in parts)
    if total > max_faces:
        raise InputError(f"{path}: {total:,} faces is over the limit of {max_faces:,}")
    corners = np.concatenate([p.corners for p in parts])
    if not np.isfinite(corners).all():  # the readers refuse these; kept as the contract's last guard
        bad = int((~np.isfinite(corners).all(axis=(1, 2))).sum())
        raise InputError(f"{path}: {bad:,} faces have non-finite (NaN or infinite) vertex positions")
    with np.errstate(over="ignore", invalid="ignore"):  # a box wider than the float range
        flat, center, scale = normalize_to_unit_box(corners.reshape(-1, 3))
    flat = flat.astype(np.float64).reshape(-1, 3, 3)
    if not (np.isfinite(flat).all() and np.isfinite(center).all() and np.isfinite(scale) and scale > 0):
        raise InputError(f"{path}: vertex positions span more than the floating-point range")
    _check_some_area(path, flat)
    uv = np.concatenate([p.uv for p in parts])
    uv[~np.isfinite(uv).all(axis=(1, 2))] = np.nan  # a face has UVs on all three corners or none
    colors = None
    if any(p.colors is not None for p in parts):  # parts without colours are white
        colors = np.concatenate([p.colors if p.colors is not None else np.ones((len(p.corners), 3, 3))
                                 for p in parts]).astype(np.float32)
    return SourceMesh(
        corners=flat,
        uv=uv,
        material=np.concatenate([np.full(len(p.corners), p.material, np.int32) for p in parts]),
        materials=materials,
        colors=colors,
        center=center,
        scale=scale,
        warnings=notes,
    )


def _check_format(path: Path) -> None:
    """InputError for a file type neither reader takes (FBX, Blend, USD, 3DS, ...): one line saying
    what is read, instead of trimesh's NotImplementedError."""
    import trimesh

    name = path.name.lower()
    if any(name.endswith("." + kind) for kind in (*trimesh.available_formats(), "glb", "gltf")):
        return
    kind = path.suffix or "a file without an extension"
    raise InputError(f"{path}: {kind} is not a mesh format gimdiff reads (it reads {', '.join(MESH_SUFFIXES)}; "
                     f"export it as glTF first)")


def _check_some_area(path: Path, corners: np.ndarray) -> None:
    """InputError when every face (F, 3, 3) in the unit box is degenerate by charts.py's rule:
    nothing would be left to chart (one vertex far out squashes the rest to a point)."""
    if not (triangle_areas_3d(corners) > MIN_FACE_AREA).any():
        raise InputError(f"{path}: no face has a non-zero area")


@contextmanager
def _trimesh_log(into: list[str], path: Path):
    """trimesh's warnings during a load -> `into` as warnings naming the file, not stderr lines."""
    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            into.append(f"{path}: trimesh: {one_line(record.getMessage())}")

    logger, handler = logging.getLogger("trimesh"), Collect(logging.WARNING)
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)


def _read_trimesh(path: Path, notes: list[str] | None = None) -> tuple[list[Part], list[Material]]:
    """Any format trimesh reads -> placed parts and their materials; problems worth telling the
    user are appended to `notes`."""
    import trimesh

    notes = [] if notes is None else notes

    try:
        with _trimesh_log(notes, path), np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numpy's casts of garbage inside trimesh: no stray stderr lines
            scene = trimesh.load(path, force="scene", process=False)
    except Exception as e:  # trimesh raises many types for a bad file; the message says which
        raise InputError(f"{path}: cannot read as a mesh ({reason(e)})") from None
    parts, materials = [], []
    material_ids: dict[int, int] = {}
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        where = f"{path}: {geom_name}" if len(scene.geometry) > 1 else str(path)
        v, faces = _checked_arrays(where, geom, transform)
        visual = geom.visual
        uv = getattr(visual, "uv", None) if getattr(visual, "kind", None) == "texture" else None
        uv = np.asarray(uv, dtype=np.float64) if uv is not None else None
        if uv is not None and uv.ndim == 2 and uv.shape[1] >= 2 and len(uv) == len(v):
            uv, problem = clean_uv(uv[:, :2], faces)
            if problem:
                notes.append(f"{where}: {problem}")
            uv = uv[faces]
        else:
            uv = np.full((len(faces), 3, 2), np.nan)
        mat = getattr(visual, "material", None)
        key = id(mat)
        if key not in material_ids:
            material_ids[key] = len(materials)
            materials.append(_material(mat, f"material_{len(materials)}", where, notes))
        colors = _vertex_colors(visual, faces, len(v), where, notes)
        parts.append(Part(corners=v[faces], uv=uv, colors=colors, material=material_ids[key]))
    return parts, materials


def _checked_arrays(where: str, geom, transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A trimesh geometry -> (vertices (V, 3) float64 placed by `transform`, faces (F, 3) int64,
    winding reversed under a mirroring transform); InputError for shapes, indices out of range
    and non-finite positions of used vertices (the rules of convert/gltf.py)."""
    v = np.asarray(geom.vertices, dtype=np.float64)
    faces = np.asarray(geom.faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"{where}: vertices have shape {v.shape}, want (N, 3)")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "iu":
        raise InputError(f"{where}: faces have shape {faces.shape} ({faces.dtype}), want (F, 3) integers")
    faces = faces.astype(np.int64)
    outside = (faces < 0) | (faces >= len(v))
    if outside.any():
        k = int(np.flatnonzero(outside.any(axis=1))[0])
        raise InputError(f"{where}: face {k} refers to vertex {int(faces[k][outside[k]][0])}, "
                         f"out of range for {len(v)} vertices")
    used = np.unique(faces)
    bad = used[~np.isfinite(v[used]).all(axis=1)]
    if len(bad):
        raise InputError(f"{where}: {len(bad)} vertices used by faces are non-finite (NaN or infinite), "
                         f"the first is vertex {int(bad[0])}")
    if not np.isfinite(transform).all():
        raise InputError(f"{where}: its scene transform is not finite")
    with np.errstate(all="ignore"):
        if np.linalg.det(transform[:3, :3]) < 0:
            faces = faces[:, ::-1]
        v = v @ transform[:3, :3].T + transform[:3, 3]
    if not np.isfinite(v[used]).all():
        raise InputError(f"{where}: its scene transform places it beyond the floating-point range")
    return v, faces


def _material(mat, name: str, where: str, notes: list[str]) -> Material:
    """trimesh PBRMaterial / SimpleMaterial / None -> Material (factor in linear RGBA 0..1). A
    texture that cannot be decoded, or a colour that is not numbers, gives a warning in `notes`."""
    texture, factor = None, np.ones(4)
    if mat is not None:
        image = getattr(mat, "baseColorTexture", None)
        raw = getattr(mat, "baseColorFactor", None)
        if image is None and raw is None:  # OBJ's SimpleMaterial: map_Kd and Kd
            image = getattr(mat, "image", None)
            raw = getattr(mat, "diffuse", None)
            if image is not None:
                raw = None  # trimesh fills Kd in; viewers multiply, but OBJ files often carry a grey Kd
        name = getattr(mat, "name", None) or name
        if raw is not None:
            raw = np.asarray(raw).ravel()
            if raw.dtype.kind in "iuf" and 1 <= len(raw) <= 4 and np.isfinite(raw).all():
                factor = raw / 255.0 if raw.dtype.kind in "iu" else raw.astype(np.float64)
                factor = np.concatenate([factor, np.ones(4 - len(factor))])[:4]
                if not hasattr(mat, "baseColorFactor"):  # an OBJ Kd is an sRGB-ish colour: linearise
                    factor[:3] = srgb_to_linear(factor[:3])
            else:
                notes.append(f"{where}: material {name}: colour {raw[:4].tolist()} is not 1 to 4 finite numbers; "
                             "using white")
        if image is not None:
            try:
                texture = decode_rgb(image)
            except ValueError as e:
                notes.append(f"{where}: material {name}: its texture cannot be decoded ({e}); using the flat colour")
    return Material(name=name, texture=texture, factor=factor)


def _vertex_colors(visual, faces: np.ndarray, vertices: int, where: str, notes: list[str]) -> np.ndarray | None:
    """trimesh's vertex or face colours (uint8 sRGB, as PLY and OBJ hold them) -> (F, 3, 3)
    float64 linear RGB, or None (with a warning where there is one colour per something else)."""
    kind = getattr(visual, "kind", None)
    if kind not in ("vertex", "face"):
        return None
    try:
        rgb = np.asarray(visual.vertex_colors if kind == "vertex" else visual.face_colors, dtype=np.uint8)
    except Exception as e:  # trimesh converts colours lazily and raises its own types on junk
        notes.append(f"{where}: vertex colours cannot be read ({one_line(type(e).__name__)}); ignoring them")
        return None
    want = vertices if kind == "vertex" else len(faces)
    if rgb.ndim != 2 or rgb.shape[1] < 3 or len(rgb) != want:
        notes.append(f"{where}: {len(rgb)} {kind} colours for {want} {kind}s; ignoring them")
        return None
    rgb = rgb[faces][..., :3] if kind == "vertex" else np.repeat(rgb[:, None, :3], 3, axis=1)
    return srgb_to_linear(rgb / 255.0)


def _missing_textures(path: Path) -> list[str]:
    """Texture files an OBJ's MTL names that are not on disk or not images (trimesh drops both
    silently; a texture that is cut short is caught where it is decoded, in _material)."""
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
            elif (problem := _not_an_image(mtl.parent / tex)) is not None:
                out.append(f"{path}: texture {tex} named by {mtl_name} cannot be decoded ({problem}); "
                           "using the flat colour")
    return out


def _not_an_image(file: Path) -> str | None:
    """Why pillow cannot open `file` (its header only: cheap), or None."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)  # as decode_rgb does
            with Image.open(file):
                return None
    except Image.UnidentifiedImageError:
        return "not an image format pillow knows"
    except Exception as e:  # pillow raises many types for a corrupt header
        return reason(e)
