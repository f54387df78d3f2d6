"""Output of `gimdiff synth`: one GLB per object and one captions.jsonl per run.

GLBs go through trimesh: a Scene with one node and one mesh per part, each with its own
metallic-roughness material (metallic 0, roughness 1: the texture is plain albedo) and an
embedded PNG base-colour texture. The project's own exporters/glb.py writes a single shared
material (the layout of a GIM's atlas), which does not fit per-part textures. Every file is
written atomically (exporters.atomic): a temporary name, then a rename.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from gimdiff_cli.synth.categories import CATEGORIES, SynthObject, build_object

CAPTIONS_FILE = "captions.jsonl"


def glb_bytes(obj: SynthObject) -> bytes:
    """The GLB of `obj`: byte-identical for identical objects (no timestamps, fixed order)."""
    import trimesh
    from PIL import Image
    from trimesh.visual import TextureVisuals
    from trimesh.visual.material import PBRMaterial

    scene = trimesh.Scene()
    for part in obj.parts:
        material = PBRMaterial(name=part.name, baseColorTexture=Image.fromarray(part.texture, "RGB"),
                               metallicFactor=0.0, roughnessFactor=1.0)
        mesh = trimesh.Trimesh(part.vertices, part.faces, visual=TextureVisuals(uv=part.uv, material=material),
                               process=False)
        scene.add_geometry(mesh, node_name=part.name, geom_name=part.name)
    return scene.export(file_type="glb")


def caption_line(obj: SynthObject) -> str:
    """One captions.jsonl row, newline-terminated."""
    return json.dumps(obj.record(), separators=(", ", ": ")) + "\n"


def plan(category: str, count: int) -> list[tuple[str, int]]:
    """(category, index) pairs of a run: `count` of `category`, or of each category for 'all'."""
    if category != "all" and category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r} (known: all, {', '.join(CATEGORIES)})")
    if count < 1:
        raise ValueError(f"count {count} must be at least 1")
    names = CATEGORIES if category == "all" else (category,)
    return [(c, k) for c in names for k in range(count)]


def write_dataset(jobs: Iterable[tuple[str, int]], outdir: str | os.PathLike, seed: int = 0,
                  include_held_out: bool = False, progress: Callable[[SynthObject], None] | None = None) -> list[Path]:
    """Build and write each (category, index) of `jobs` as OUTDIR/<id>.glb, then
    OUTDIR/captions.jsonl with exactly these objects (an existing one is replaced). Returns the
    written paths, captions.jsonl last; `progress` is called after each object."""
    from exporters import atomic_write_bytes

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    paths, lines = [], []
    for category, index in jobs:
        obj = build_object(category, index, seed=seed, include_held_out=include_held_out)
        paths.append(atomic_write_bytes(outdir / f"{obj.id}.glb", glb_bytes(obj)))
        lines.append(caption_line(obj))
        if progress is not None:
            progress(obj)
    paths.append(atomic_write_bytes(outdir / CAPTIONS_FILE, "".join(lines).encode("utf-8")))
    return paths


def read_glb_parts(data: bytes) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Part name -> (vertices, faces, uv, texture) of a GLB written by `glb_bytes` (for checks)."""
    import trimesh

    scene = trimesh.load(io.BytesIO(data), file_type="glb", process=False)
    out = {}
    for name, geom in scene.geometry.items():
        texture = np.asarray(geom.visual.material.baseColorTexture.convert("RGB"))
        out[name] = (np.asarray(geom.vertices), np.asarray(geom.faces), np.asarray(geom.visual.uv), texture)
    return out
