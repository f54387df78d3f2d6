"""Conversion quality and speed on the real meshes in ../shared/meshes (or a folder you name).

    python benchmarks/convert.py [--meshes DIR] [--quality-res 512] [--speed-res 768] [--samples 100000]

For every mesh: charts (mirrored / from xatlas), the hand-unwrapped area fraction, the symmetric
mean point-to-surface distance between the source and the mesh extracted from its GIM at the
quality resolution (% of the bbox diagonal, docs/benchmarks.md says exactly how), the area
ratio, and the CPU seconds of `convert_mesh` at the speed resolution (process time: loading,
charting, packing, rasterisation and sampling, not the metric). One thread.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _common import machine, table  # noqa: E402

import numpy as np  # noqa: E402

from gimdiff_cli.convert.batch import find_meshes  # noqa: E402
from gimdiff_cli.convert.isolate import cpu_seconds  # noqa: E402
from gimdiff_cli.convert.pipeline import convert_mesh  # noqa: E402
from gimdiff_cli.convert.quality import conversion_quality  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "meshes"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=Path, default=SHARED)
    ap.add_argument("--quality-res", type=int, default=512)
    ap.add_argument("--speed-res", type=int, default=768)
    ap.add_argument("--samples", type=int, default=100_000)
    args = ap.parse_args()
    rows, chamfers, ratios, cpu_uv = [], [], [], []
    convert_mesh(find_meshes(args.meshes)[0], resolution=64)  # warm imports
    for path in find_meshes(args.meshes):
        name = path.relative_to(args.meshes).as_posix()
        try:
            t = cpu_seconds()
            convert_mesh(path, resolution=args.speed_res)
            cpu = cpu_seconds() - t
            res = convert_mesh(path, resolution=args.quality_res)
            q = conversion_quality(path, res.gim, samples=args.samples)
        except Exception as e:  # report and go on: a benchmark row per mesh
            rows.append([name, "-", "-", "-", "-", "-", "-", f"error: {e}"])
            continue
        r = res.report
        chamfers.append(q["chamfer_pct"])
        ratios.append(q["area_ratio"])
        if r["hand_uv_fraction"] >= 0.999 and r["faces"] <= 100_000:
            cpu_uv.append(cpu)
        rows.append([name, f"{r['faces']:,}", f"{r['charts']} ({r['charts_mirrored']} / {r['charts_xatlas']})",
                     f"{r['hand_uv_fraction']:.2f}", f"{q['chamfer_pct']:.4f}", f"{q['p99_pct']:.3f}",
                     f"{q['area_ratio']:.4f}", f"{cpu:.2f}"])
    print(f"machine: {machine()}; one thread; quality at {args.quality_res}, speed at {args.speed_res}\n")
    print(table(["mesh", "faces", "charts (mirrored / xatlas)", "hand UV", "Chamfer %", "p99 %",
                 "area ratio", f"CPU s @{args.speed_res}"], rows))
    if chamfers:
        print(f"\nChamfer % of diagonal: median {np.median(chamfers):.4f}, worst {max(chamfers):.4f}; "
              f"area ratio {min(ratios):.4f} .. {max(ratios):.4f}; "
              f"median CPU s (hand-UV meshes <= 100k faces) {np.median(cpu_uv):.2f}")


if __name__ == "__main__":
    main()
