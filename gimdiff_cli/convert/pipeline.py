"""`convert_mesh`: one mesh file -> one multi-chart geometry image, with a report.

load + normalise (load.py) -> charts (charts.py) -> rotate each chart to its smallest box and pack
all at the largest common scale (pack.py) -> rasterise every chart triangle into the image and
grow each chart by a boundary ring (raster.py) -> positions by barycentric interpolation, albedo
from the material (albedo.py), chart ids. Injectivity is verified on the raster: a chart that
covers a pixel twice (a UV island overlapping itself) is unwrapped again with xatlas and the
layout redone; pixels are never silently overwritten.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gimdiff_cli.convert.albedo import sample_albedo
from gimdiff_cli.convert.charts import Charts, build_charts
from gimdiff_cli.convert.load import SourceMesh, load_mesh
from gimdiff_cli.convert.pack import Packing, min_area_rotation, pack_charts, rotate
from gimdiff_cli.convert.raster import Raster, extend_boundary, rasterize_triangles
from gimdiff_cli.errors import InputError
from gimdiff_cli.gim import GeometryImage

# Charts are kept this many empty pixels apart, so that no 2x2 block touches two charts, and each
# is grown by this many boundary rings, so that the mesh reaches the chart's true border.
GAP_PIXELS = 2
BOUNDARY_RINGS = 1
# Rounds of "re-unwrap the charts that overlap themselves, lay out again" before giving up.
REUNWRAP_ROUNDS = 4


class Rejected(InputError):
    """The mesh converts, but fails a requested filter (e.g. --min-manual-uv): skipped, not an error."""


@dataclass(frozen=True, eq=False)
class ConvertResult:
    gim: GeometryImage
    report: dict = field(default_factory=dict)


def convert_mesh(path: str | os.PathLike, resolution: int = 768, min_manual_uv: float = 0.0,
                 gap: int = GAP_PIXELS) -> ConvertResult:
    """Convert the mesh at `path` into a resolution x resolution GIM (module docstring).

    gap: empty pixels kept between charts (>= 1; 2 by default). A diffusion model over latents of
    factor f separates charts more easily when they are at least f apart (the default model's data).

    Raises InputError for a file that cannot be converted and Rejected when the hand-unwrapped
    area fraction is below `min_manual_uv`.
    """
    start = time.process_time()
    if resolution < 8:
        raise InputError(f"resolution {resolution} is too small (want at least 8)")
    if gap < 1:
        raise InputError(f"chart gap {gap} is too small (want at least 1, so that no 2x2 block touches two charts)")
    mesh = load_mesh(path)
    charts = build_charts(mesh)
    if not charts.num_charts:
        raise InputError(f"{path}: no face has a non-zero area")
    if charts.hand_area_fraction < min_manual_uv:
        raise Rejected(f"{path}: {charts.hand_area_fraction:.1%} of the surface has hand-made UVs, "
                       f"below --min-manual-uv {min_manual_uv:.0%}")
    packing, tri_px, raster = _layout_and_raster(charts, resolution, gap)
    unwrap = np.zeros(mesh.num_faces, bool)
    reunwrapped = 0
    for _ in range(REUNWRAP_ROUNDS):
        overlapping = np.unique(charts.chart[_overlapping_faces(raster)])
        if not len(overlapping):
            break
        # A chart overlapping itself: hand it to xatlas and lay out again. Whether a slight fold
        # covers a pixel centre depends on the scale, which the new layout changes, so repeat.
        unwrap[charts.face[np.isin(charts.chart, overlapping)]] = True
        reunwrapped += int(len(overlapping))
        charts = build_charts(mesh, unwrap=unwrap)
        packing, tri_px, raster = _layout_and_raster(charts, resolution, gap)
    if reunwrapped and charts.hand_area_fraction < min_manual_uv:  # judged on the UVs the GIM really uses
        raise Rejected(f"{path}: {charts.hand_area_fraction:.1%} of the surface has hand-made UVs once "
                       f"{reunwrapped} self-overlapping charts were unwrapped again, below --min-manual-uv "
                       f"{min_manual_uv:.0%}")
    if (raster.coverage > 1).any():
        raise InputError(f"{path}: UV layout is not injective even after re-unwrapping "
                         f"({int((raster.coverage > 1).sum())} pixels covered twice)")
    raster = extend_boundary(raster, tri_px, charts.chart, rings=BOUNDARY_RINGS)
    gim = _sample(mesh, charts, raster, resolution, path)
    lost = int(packing.too_small.sum())
    report = {
        "source": str(path),
        "faces": mesh.num_faces,
        "charts": int(charts.num_charts),
        "charts_hand": int(charts.hand.sum()),
        "charts_xatlas": int((~charts.hand).sum()),
        "charts_mirrored": int(charts.mirrored.sum()),
        "charts_reunwrapped": reunwrapped,
        "charts_too_small": lost,
        "degenerate_faces": charts.dropped,
        "hand_uv_fraction": round(charts.hand_area_fraction, 4),
        "pixels_per_unit": round(float(packing.scale), 3),
        "coverage": round(gim.valid_pixels / resolution**2, 4),
        "warnings": list(mesh.warnings),
        "cpu_seconds": round(time.process_time() - start, 3),
    }
    if lost:
        report["warnings"].append(f"{path}: {lost} charts are under {gap} pixels at this resolution and may vanish")
    gim = GeometryImage(xyz=gim.xyz, mask=gim.mask, albedo=gim.albedo, chart=gim.chart,
                        meta={**gim.meta, "convert": {k: v for k, v in report.items() if k != "cpu_seconds"}})
    return ConvertResult(gim=gim, report=report)


def _layout_and_raster(charts: Charts, resolution: int, gap: int) -> tuple[Packing, np.ndarray, Raster]:
    """Rotate, pack and rasterise the charts -> (packing, (M, 3, 2) corners in raster pixel
    coordinates, raster)."""
    coords = charts.coords.copy()
    starts = np.flatnonzero(np.r_[True, np.diff(charts.chart) != 0])
    ends = np.r_[starts[1:], len(coords)]
    for s, e in zip(starts, ends):  # each chart turned to its smallest bounding box
        pts = coords[s:e].reshape(-1, 2)
        coords[s:e] = rotate(pts, min_area_rotation(pts)).reshape(-1, 3, 2)
    flat = coords.reshape(-1, 2)
    corner_chart = np.repeat(charts.chart, 3)
    lo = np.stack([np.minimum.reduceat(flat[:, d], starts * 3) for d in range(2)], 1)
    hi = np.stack([np.maximum.reduceat(flat[:, d], starts * 3) for d in range(2)], 1)
    local = flat - lo[corner_chart]
    packing = pack_charts(hi - lo, resolution, gap=gap, margin=BOUNDARY_RINGS,
                          triangles=local.reshape(-1, 3, 2), chart_of_triangle=charts.chart)
    size = (hi - lo)[corner_chart]
    turned = packing.turned[corner_chart]
    # The quarter turn (u, v) -> (h - v, u) keeps the winding; so does v up -> rows down combined
    # with texture space's own v up (extraction reads rows upwards).
    u = np.where(turned, size[:, 1] - local[:, 1], local[:, 0])
    v = np.where(turned, local[:, 0], local[:, 1])
    height = np.where(turned, size[:, 0], size[:, 1])
    s = packing.scale
    x = packing.offsets[corner_chart, 0] + u * s
    y = packing.offsets[corner_chart, 1] + (height - v) * s
    # pack.py puts pixel centres at integer points, raster.py at half-integers.
    tri_px = (np.stack([x, y], 1) + 0.5).reshape(-1, 3, 2)
    return packing, tri_px, rasterize_triangles(tri_px, resolution, resolution)


def _overlapping_faces(raster: Raster) -> np.ndarray:
    """Chart-face indices that cover a pixel another face also covers."""
    return np.unique(raster.face[raster.coverage > 1])


def _sample(mesh: SourceMesh, charts: Charts, raster: Raster, resolution: int, path) -> GeometryImage:
    valid = raster.face >= 0
    cf = raster.face[valid]
    src = charts.face[cf]
    bary = raster.bary[valid].astype(np.float64)
    bary /= bary.sum(axis=1, keepdims=True)
    xyz = np.zeros((resolution, resolution, 3), np.float32)
    xyz[valid] = np.einsum("nk,nkc->nc", bary, mesh.corners[src])
    albedo = np.zeros((resolution, resolution, 3), np.uint8)
    albedo[valid] = sample_albedo(mesh, src, bary)
    chart = np.full((resolution, resolution), -1, np.int32)
    chart[valid] = charts.chart[cf]
    meta = {
        "source": Path(path).name,
        "normalization": {"center": [float(c) for c in mesh.center], "scale": float(mesh.scale)},
    }
    return GeometryImage(xyz=xyz, mask=valid, albedo=albedo, chart=chart, meta=meta)
