"""Facts about GIM and mesh files, as plain dicts (for `gimdiff info`)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from gimdiff_cli.errors import InputError


def describe_file(path: str | os.PathLike) -> dict:
    """A GIM (.npz) or any mesh trimesh reads -> a JSON-ready dict of what it holds."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    if path.suffix.lower() == ".npz":
        return describe_gim(path)
    return describe_mesh(path)


def describe_gim(path: Path) -> dict:
    from gimdiff_cli.gim import load_gim

    gim = load_gim(path)
    h, w = gim.resolution
    box = gim.bbox()
    return {
        "file": str(path),
        "kind": "geometry image",
        "resolution": f"{h}x{w}",
        "charts": int(len(gim.chart_ids)),
        "valid_pixels": gim.valid_pixels,
        "coverage": round(gim.valid_pixels / (h * w), 4),
        "bbox_min": None if box is None else _floats(box[0]),
        "bbox_max": None if box is None else _floats(box[1]),
        "meta": gim.meta,
    }


def describe_mesh(path: Path) -> dict:
    import trimesh

    try:
        scene = trimesh.load(path, force="scene", process=False)
    except Exception as e:  # trimesh raises many types for a bad file; the message says which
        raise InputError(f"{path}: cannot read as a mesh ({type(e).__name__}: {e})") from None
    parts = []
    for node in scene.graph.nodes_geometry:
        _, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh):
            continue
        parts.append({"name": node, "vertices": len(geom.vertices), "faces": len(geom.faces),
                      "textured": _has_texture(geom)})
    if not parts:
        raise InputError(f"{path}: holds no triangle mesh")
    lo, hi = scene.bounds
    return {
        "file": str(path),
        "kind": "mesh",
        "parts": len(parts),
        "vertices": sum(p["vertices"] for p in parts),
        "faces": sum(p["faces"] for p in parts),
        "textured": any(p["textured"] for p in parts),
        "bbox_min": _floats(lo),
        "bbox_max": _floats(hi),
        "part_list": parts,
    }


def _has_texture(geom) -> bool:
    visual = geom.visual
    if getattr(visual, "kind", None) != "texture" or getattr(visual, "uv", None) is None:
        return False
    material = visual.material
    image = getattr(material, "baseColorTexture", None) or getattr(material, "image", None)
    return image is not None


def _floats(a: np.ndarray) -> list[float]:
    return [round(float(x), 6) for x in a]
