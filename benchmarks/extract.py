"""Mesh extraction speed: GIM -> mesh parts at 256, 512 and 768 pixels, on one core.

    python benchmarks/extract.py [--repeats 5]

Two layouts per resolution: one chart filling the image (the worst case: every pixel a vertex,
2(H-1)(W-1) triangles) and an atlas of 144 square charts with 4-pixel gaps. Columns: triangulation
(vertices, faces, UVs, parts: the target is <= 100 ms at 768), vertex normals, texture bleeding,
and GLB encoding (bytes in memory, no disk).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _common import best_of, machine, table  # noqa: E402

import numpy as np  # noqa: E402

from exporters.glb import glb_bytes  # noqa: E402
from gimdiff_cli.mesh import MeshParts, triangulate_gim  # noqa: E402
from gimdiff_cli.mesh.texture import bleed_texture  # noqa: E402


def layout(res: int, charts_per_side: int):
    i, j = np.mgrid[0:res, 0:res] / (res - 1.0)
    xyz = np.stack([i - 0.5, 0.1 * np.sin(6 * i) * np.cos(4 * j), 0.5 - j], -1).astype(np.float32)
    if charts_per_side == 1:
        chart = np.zeros((res, res), np.int32)
    else:
        cell = res // charts_per_side
        r, c = np.mgrid[0:res, 0:res] // cell
        inside = (np.mgrid[0:res, 0:res] % cell >= 4).all(0) & (r < charts_per_side) & (c < charts_per_side)
        chart = np.where(inside, r * charts_per_side + c, -1).astype(np.int32)
    albedo = np.random.default_rng(0).integers(0, 256, (res, res, 3), dtype=np.uint8)
    return xyz, chart >= 0, chart, albedo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    rows = []
    for res in (256, 512, 768):
        for name, per_side in (("1 chart", 1), ("144 charts", 12)):
            xyz, mask, chart, albedo = layout(res, per_side)
            parts, _ = triangulate_gim(xyz, mask, chart)
            faces = sum(len(p.faces) for p in parts)
            t_tri = best_of(lambda: triangulate_gim(xyz, mask, chart), args.repeats)
            mesh = MeshParts(parts=parts, texture=bleed_texture(albedo, mask))
            t_norm = best_of(lambda: mesh.with_normals(), args.repeats)
            t_bleed = best_of(lambda: bleed_texture(albedo, mask), args.repeats)
            with_normals = mesh.with_normals()
            t_glb = best_of(lambda: glb_bytes(with_normals), max(1, args.repeats // 2))
            rows.append([res, name, f"{int(mask.sum()):,}", f"{faces:,}", f"{t_tri * 1e3:.1f}",
                         f"{t_norm * 1e3:.1f}", f"{t_bleed * 1e3:.1f}", f"{t_glb * 1e3:.0f}"])
    print(f"machine: {machine()}; one thread; best of {args.repeats}\n")
    print(table(["res", "layout", "vertices", "faces", "triangulate ms", "normals ms", "bleed ms", "GLB ms"], rows))


if __name__ == "__main__":
    main()
