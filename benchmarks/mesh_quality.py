"""Crack closing and polygon budgets on GIMs converted from the shared meshes.

    python benchmarks/mesh_quality.py [--resolution 512] [--faces 5000] [--samples 30000]

For every mesh: convert it (as `gimdiff convert`), extract the mesh back, and measure
- the open-boundary length beyond the source's own (after welding coincident positions) without
  and with stitching, and its reduction (target: median >= 80 %);
- the Chamfer distance to the source without and with stitching (target: unchanged within 0.05 %);
- with `--max-faces N`: faces and Chamfer to the source (target: faces <= N, Chamfer <= 1 %);
- the time stitching and decimation take.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _common import machine, table  # noqa: E402

import numpy as np  # noqa: E402

from gimdiff_cli.convert.batch import find_meshes  # noqa: E402
from gimdiff_cli.convert.load import load_mesh  # noqa: E402
from gimdiff_cli.convert.metrics import surface_distance  # noqa: E402
from gimdiff_cli.convert.pipeline import convert_mesh  # noqa: E402
from gimdiff_cli.mesh import extract_mesh  # noqa: E402
from gimdiff_cli.mesh.stitch import open_boundary_length  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "meshes"


def merged(mesh):
    m = mesh.merged().parts[0]
    return m.vertices.astype(np.float64), m.faces


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=Path, default=SHARED)
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--faces", type=int, default=5000)
    ap.add_argument("--samples", type=int, default=30000)
    args = ap.parse_args()
    rows, reductions, deltas, dec = [], [], [], []
    for path in find_meshes(args.meshes):
        name = path.relative_to(args.meshes).as_posix()
        try:
            src = load_mesh(path)
            sv = src.corners.reshape(-1, 3)
            sf = np.arange(len(sv)).reshape(-1, 3)
            own = open_boundary_length(sv, sf)
            gim = convert_mesh(path, resolution=args.resolution).gim
            plain = extract_mesh(gim, normals=False)
            t = time.perf_counter()
            stitched = extract_mesh(gim, normals=False, stitch=True)
            t_stitch = time.perf_counter() - t
            t = time.perf_counter()
            small = extract_mesh(gim, normals=False, stitch=True, max_faces=args.faces)
            t_dec = time.perf_counter() - t - t_stitch
        except Exception as e:  # a row per mesh, whatever happens
            rows.append([name] + ["-"] * 9 + [f"error: {e}"])
            continue
        b0 = open_boundary_length(*merged(plain)) - own
        b1 = open_boundary_length(*merged(stitched)) - own
        d0 = surface_distance(sv, sf, *merged(plain), samples=args.samples)["symmetric_pct_diag"]
        d1 = surface_distance(sv, sf, *merged(stitched), samples=args.samples)["symmetric_pct_diag"]
        d2 = surface_distance(sv, sf, *merged(small), samples=args.samples)["symmetric_pct_diag"]
        red = 1 - b1 / b0 if b0 > 0 else float("nan")
        reductions.append(red)
        deltas.append(d1 - d0)
        dec.append(d2)
        rows.append([name, f"{b0:.3f}", f"{b1:.3f}", f"{red:.1%}", f"{d0:.4f}", f"{d1:.4f}", f"{t_stitch:.2f}",
                     f"{small.num_faces:,}", f"{len(small.parts)}/{len(stitched.parts)}", f"{d2:.3f}", f"{t_dec:.2f}"])
    print(f"machine: {machine()}; GIMs at {args.resolution}; budget {args.faces} faces\n")
    print(table(["mesh", "extra open length", "stitched", "reduction", "Chamfer %", "stitched %", "stitch s",
                 f"faces @{args.faces}", "parts kept", "Chamfer %", "decimate s"], rows))
    if reductions:
        print(f"\nmedian reduction {np.nanmedian(reductions):.1%}; largest Chamfer change {max(deltas):+.4f} %; "
              f"worst Chamfer at {args.faces} faces {max(dec):.3f} %")


if __name__ == "__main__":
    main()
