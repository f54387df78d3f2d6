"""A tiny training set the repository makes itself: procedural meshes -> the real `gimdiff convert`.

    python -m gimdiff_cli.train.sample_data OUT [--resolution 64]

writes
    OUT/meshes/*.glb            boxes, cylinders, cones, spheres and vases with hand-made UVs and textures
    OUT/captions.jsonl          two or three captions per object
    OUT/gims/                   `convert` batch output: one .npz per mesh and manifest.jsonl (with captions)
    OUT/tiny_sd/                a tiny random SD-shaped folder (tiny_base.write_tiny_sd) to train from

and prints those paths. configs/tiny.yaml trains on exactly this. Every mesh is built with trimesh
from closed-form surfaces, so nothing is downloaded and the set is the same on every machine.
"""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import numpy as np

# name, shape, size parameters, RGB colour, captions. Varied enough that captions carry information.
OBJECTS = (
    ("red_box", "box", (1.0, 0.6, 0.8), (200, 40, 40), ["a red box", "a red crate", "a small red cuboid"]),
    ("blue_cube", "box", (1.0, 1.0, 1.0), (40, 60, 200), ["a blue cube", "a blue block"]),
    ("green_slab", "box", (1.0, 0.2, 0.7), (40, 170, 60), ["a flat green slab", "a green tile"]),
    ("tall_cylinder", "cylinder", (0.25, 1.0), (220, 180, 40), ["a tall yellow cylinder", "a yellow pillar"]),
    ("wide_cylinder", "cylinder", (0.5, 0.4), (150, 80, 200), ["a wide purple cylinder", "a purple drum"]),
    ("cone", "cone", (0.45, 1.0), (240, 120, 30), ["an orange cone", "an orange traffic cone"]),
    ("ball", "sphere", (0.5,), (230, 230, 230), ["a white ball", "a white sphere", "a snowball"]),
    ("vase", "vase", (0.35, 1.0), (120, 70, 40), ["a brown vase", "a clay pot"]),
)


def checker(rgb, cells: int = 4, size: int = 32) -> np.ndarray:
    """(size, size, 3) uint8: the colour and a darker shade in a cells x cells checkerboard."""
    i, j = np.mgrid[0:size, 0:size] * cells // size
    dark = ((i + j) % 2).astype(bool)
    img = np.tile(np.asarray(rgb, np.float64), (size, size, 1))
    img[dark] *= 0.6
    return img.astype(np.uint8)


def box(extents) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A box as six quads, each its own UV island in a 3 x 2 atlas, faces wound outwards."""
    ext = np.asarray(extents, np.float64) / 2
    verts, faces, uvs = [], [], []
    for axis in range(3):
        for sign in (-1, 1):
            n = np.zeros(3)
            n[axis] = sign
            u_ax = np.zeros(3)
            u_ax[(axis + 1) % 3] = 1
            v_ax = np.cross(n, u_ax)
            k = len(verts)
            verts += [ext * (n + a * u_ax + b * v_ax) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            cell = axis * 2 + (sign > 0)
            cu, cv = (cell % 3) / 3, (cell // 3) / 2
            uvs += [[cu + 0.02 + 0.29 * a, cv + 0.02 + 0.46 * b] for a, b in ((0, 0), (1, 0), (1, 1), (0, 1))]
            faces += [[k, k + 1, k + 2], [k, k + 2, k + 3]]
    return np.array(verts), np.array(faces), np.array(uvs)


def revolve(radius: np.ndarray, height: np.ndarray, segments: int = 24):
    """A surface of revolution about Y from a profile (radius[i], height[i]), bottom to top.

    UVs: u = angle / 2 pi over [0, 1] (the seam column duplicated), v = arc length along the
    profile, so the side is one island; faces wound outwards."""
    rings, cols = len(radius), segments + 1
    angle = np.linspace(0, 2 * np.pi, cols)
    r = np.asarray(radius, np.float64)[:, None]
    y = np.broadcast_to(np.asarray(height, np.float64)[:, None], (rings, cols))
    verts = np.stack([r * np.cos(angle), y, -r * np.sin(angle)], -1).reshape(-1, 3)
    arc = np.concatenate([[0], np.cumsum(np.hypot(np.diff(radius), np.diff(height)))])
    u, v = np.meshgrid(angle / (2 * np.pi), arc / max(arc[-1], 1e-9))
    uvs = np.stack([u, v], -1).reshape(-1, 2)
    i, j = np.mgrid[0:rings - 1, 0:segments]
    a = (i * cols + j).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + cols + 1], 1), np.stack([a, a + cols + 1, a + cols], 1)])
    # Drop triangles collapsed onto the axis (a zero radius at a pole or a tip).
    p = verts[faces]
    keep = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1) > 1e-12
    return verts, faces[keep], uvs


def disc(r: float, y: float, up: bool, segments: int = 24):
    """A flat cap at height y facing +Y (up) or -Y, its own circular UV island."""
    angle = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([r * np.cos(angle), np.full(segments, y), -r * np.sin(angle)], 1)
    verts = np.concatenate([[[0.0, y, 0.0]], ring])
    uvs = np.concatenate([[[0.5, 0.5]], np.stack([0.5 + 0.45 * np.cos(angle), 0.5 + 0.45 * np.sin(angle)], 1)])
    k = np.arange(segments)
    faces = np.stack([np.zeros(segments, int), 1 + k, 1 + (k + 1) % segments], 1)
    if not up:
        faces = faces[:, ::-1]
    return verts, faces, uvs


def shape(kind: str, size) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The parts (vertices, faces, uvs) of one procedural object."""
    if kind == "box":
        return [box(size)]
    if kind == "cylinder":
        r, h = size
        return [revolve(np.full(4, r), np.linspace(-h / 2, h / 2, 4)), disc(r, h / 2, True), disc(r, -h / 2, False)]
    if kind == "cone":
        r, h = size
        return [revolve(np.linspace(r, 0, 8), np.linspace(-h / 2, h / 2, 8)), disc(r, -h / 2, False)]
    if kind == "sphere":
        t = np.linspace(-np.pi / 2, np.pi / 2, 13)
        return [revolve(size[0] * np.cos(t), size[0] * np.sin(t))]
    if kind == "vase":
        r, h = size
        t = np.linspace(0, 1, 12)
        return [revolve(r * (0.6 + 0.4 * np.sin(np.pi * (0.2 + 0.9 * t))), h * (t - 0.5)), disc(r * (0.6 + 0.4 * np.sin(0.2 * np.pi)), -h / 2, False)]
    raise ValueError(f"unknown procedural shape {kind!r}")


def mesh_glb(kind: str, size, rgb) -> bytes:
    """One object as GLB bytes: its parts with UVs and a checker texture in the given colour."""
    import trimesh
    from PIL import Image

    image = Image.fromarray(checker(rgb))
    scene = trimesh.Scene()
    for n, (v, f, uv) in enumerate(shape(kind, size)):
        material = trimesh.visual.material.PBRMaterial(baseColorTexture=image)
        visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
        scene.add_geometry(trimesh.Trimesh(vertices=v, faces=f, visual=visual, process=False), geom_name=f"part{n}")
    buf = io.BytesIO()
    scene.export(buf, file_type="glb")
    return buf.getvalue()


def write_meshes(folder: Path) -> Path:
    """OBJECTS as folder/meshes/NAME.glb and folder/captions.jsonl; returns the captions file."""
    meshes = Path(folder) / "meshes"
    meshes.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, kind, size, rgb, captions in OBJECTS:
        (meshes / f"{name}.glb").write_bytes(mesh_glb(kind, size, rgb))
        rows.append(json.dumps({"id": name, "captions": captions}))
    captions_path = Path(folder) / "captions.jsonl"
    captions_path.write_text("\n".join(rows) + "\n")
    return captions_path


def make_sample_data(folder: str | Path, resolution: int = 64, workers: int = 1) -> dict[str, Path]:
    """Meshes, captions, their GIMs (through the real converter) and a tiny SD folder under `folder`.

    Returns {"meshes", "captions", "gims", "tiny_sd"}. Raises RuntimeError when a mesh fails to convert.
    """
    from gimdiff_cli.convert.batch import run_batch
    from gimdiff_cli.train.tiny_base import write_tiny_sd

    folder = Path(folder)
    captions = write_meshes(folder)
    summary = run_batch(folder / "meshes", folder / "gims", resolution=resolution, workers=workers, captions=captions)
    bad = [r for r in summary.rows if r["status"] != "ok"]
    if bad:
        raise RuntimeError(f"sample mesh {bad[0]['source']} did not convert: {bad[0].get('reason')}")
    sd = write_tiny_sd(folder / "tiny_sd")
    return {"meshes": folder / "meshes", "captions": captions, "gims": folder / "gims", "tiny_sd": sd}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--resolution", type=int, default=64, help="GIM size the meshes are converted at")
    args = ap.parse_args(argv)
    for path in make_sample_data(args.out, args.resolution).values():
        print(path)


if __name__ == "__main__":
    main()
