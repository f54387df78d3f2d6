"""Facts about GIM files, mesh files and model bundles, as plain dicts, and their text form (for
`gimdiff info`)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from gimdiff_cli.errors import InputError


def describe_file(path: str | os.PathLike | None = None) -> dict:
    """A GIM (.npz), any mesh trimesh reads, or a bundle folder (None: the embedded default model)
    -> a JSON-ready dict of what it holds."""
    if path is None:
        from gimdiff_cli.models.default import default_model

        return describe_bundle(default_model())
    path = Path(path)
    if path.is_dir():
        return describe_bundle(path)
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


def describe_bundle(path: Path) -> dict:
    """A gimdiff bundle folder -> its backend, generation defaults, text encoder and model card
    (the card's JSON, or None when it has none)."""
    from gimdiff_cli.bundle_index import read_index
    from gimdiff_cli.model_card import read_card
    from gimdiff_cli.text.sentence import folder_kind

    index = read_index(path)
    card = read_card(path)
    return {
        "file": str(path),
        "kind": "gimdiff bundle",
        "backend": index.get("backend", "torch"),
        "trained": bool(index.get("trained", False)),
        "text_encoder": folder_kind(path / index["components"]["text_encoder"]),
        "defaults": index.get("defaults", {}),
        "model_card": None if card is None else card.to_json(),
    }


def text_lines(facts: dict) -> list[str]:
    """`describe_file`'s dict -> the lines `gimdiff info` prints: `key: value`, rows of a list of
    dicts indented below their key, a dict as `k v, k v`, a model card as its own lines."""
    from gimdiff_cli.model_card import card_lines

    lines = []
    for key, value in facts.items():
        if key == "model_card":
            lines += ([f"model_card: {value['file']}"] + ["  " + line for line in card_lines(value)] if value
                      else ["model_card: none (this bundle carries no model_card.json; docs/bundle.md)"])
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            lines += [f"{key}:"] + ["  " + ", ".join(f"{k} {v}" for k, v in row.items()) for row in value]
        elif isinstance(value, dict) and key != "meta":
            lines.append(f"{key}: " + ", ".join(f"{k} {v}" for k, v in value.items()))
        else:
            lines.append(f"{key}: {value}")
    return lines


def _has_texture(geom) -> bool:
    visual = geom.visual
    if getattr(visual, "kind", None) != "texture" or getattr(visual, "uv", None) is None:
        return False
    material = visual.material
    image = getattr(material, "baseColorTexture", None) or getattr(material, "image", None)
    return image is not None


def _floats(a: np.ndarray) -> list[float]:
    return [round(float(x), 6) for x in a]
