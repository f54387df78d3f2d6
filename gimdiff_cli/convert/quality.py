"""How faithful a conversion is: the source mesh against the mesh extracted from its GIM.

Both live in the GIM's object space (the source normalised to the unit box exactly as `convert`
did it), so no fitting or re-normalisation can hide a shift or a shrink. The measure is the
symmetric mean point-to-surface distance (samples of each surface measured against the other's
triangles, both ways, averaged), as % of the source's bounding-box diagonal, and the area ratio
extracted / source (docs/benchmarks.md).
"""

from __future__ import annotations

import os

import numpy as np

from gimdiff_cli.gim import GeometryImage

SAMPLES = 100_000


def conversion_quality(source: str | os.PathLike, gim: GeometryImage, samples: int = SAMPLES, seed: int = 0) -> dict:
    """-> {"chamfer_pct": symmetric mean distance as % of the bbox diagonal, "area_ratio": ...,
    "p99_pct": the larger one-way 99th percentile as % of the diagonal}."""
    from gimdiff_cli.convert.load import load_mesh
    from gimdiff_cli.convert.metrics import surface_distance
    from gimdiff_cli.mesh import extract_mesh

    src = load_mesh(source)
    src_v = src.corners.reshape(-1, 3)
    src_f = np.arange(len(src_v)).reshape(-1, 3)
    mesh = extract_mesh(gim, merge_parts=True, normals=False)
    if not mesh.parts:
        return {"chamfer_pct": float("inf"), "area_ratio": 0.0, "p99_pct": float("inf")}
    part = mesh.parts[0]
    d = surface_distance(src_v, src_f, part.vertices.astype(np.float64), part.faces, samples=samples, seed=seed)
    return {"chamfer_pct": round(float(d["symmetric_pct_diag"]), 5), "area_ratio": round(float(d["area_ratio"]), 5),
            "p99_pct": round(float(d["max_pct_diag"]), 4)}
