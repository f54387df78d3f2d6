"""`convert_mesh`: one mesh file -> one multi-chart geometry image, with a report.

load + normalise (load.py) -> charts (charts.py) -> rotate each chart to its smallest box and pack
all at the largest common scale (pack.py) -> rasterise every chart triangle into the image and
grow each chart by a boundary ring (raster.py) -> positions by barycentric interpolation, albedo
from the material (albedo.py), chart ids. Injectivity is verified on the raster: a chart that
covers a pixel twice (a UV island overlapping itself) is unwrapped again with xatlas and the
layout redone; pixels are never silently overwritten.

Small islands. An island whose area at the layout's scale is under one pixel and its boundary
ring, MIN_CHART_PIXELS = (1 + 2 rings)^2 pixels, pays its gap and rings for next to no surface,
and thousands of them cannot fit at all. Such islands that touch other small islands or xatlas
charts in 3D (charts.island_clusters) are unwrapped together with xatlas, which charts every
connected cluster anew; a cluster stays merged only where xatlas's charts cost less room than the
charts it took (`_merge_islands`), and the layout is redone. Larger islands keep their UVs. When
the charts cannot fit at any scale, the scale is foreseen instead (pack.affordable_scale: what
the charts that would hold MIN_CHART_PIXELS can afford once the smaller ones are out of the way)
and the islands small at that scale are merged. Rounds repeat, deterministically, until nothing
is left to merge. Only if the charts still cannot fit (separate little parts by the thousand,
which no unwrap can join) are the smallest left out, by the same rule, and the report and a
warning say how many and how much area. `area_covered` (see `_surface_charts`) is the share of
the surface that the GIM holds.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from gimdiff_cli.convert.albedo import sample_albedo
from gimdiff_cli.convert.charts import Charts, build_charts, island_clusters, signed_uv_areas, usable_uvs
from gimdiff_cli.convert.isolate import cpu_seconds
from gimdiff_cli.convert.load import load_mesh
from gimdiff_cli.convert.source import SourceMesh, triangle_areas_3d
from gimdiff_cli.convert.pack import (PACKING_EFFICIENCY, Packing, PackingError, affordable_scale,
                                      min_area_rotation, pack_charts, rotate)
from gimdiff_cli.convert.raster import Raster, extend_boundary, rasterize_triangles
from gimdiff_cli.convert.unwrap import UnwrapFailed
from gimdiff_cli.errors import InputError
from gimdiff_cli.gim import GeometryImage

# Charts are kept this many empty pixels apart, so that no 2x2 block touches two charts, and each
# is grown by this many boundary rings, so that the mesh reaches the chart's true border.
GAP_PIXELS = 2
BOUNDARY_RINGS = 1
# Rounds of "re-unwrap the charts that overlap themselves, lay out again" before giving up.
REUNWRAP_ROUNDS = 4
# An island with less area than one pixel and its boundary rings (pixels at the layout's scale)
# is folded into a cluster where it can be (module docstring).
MIN_CHART_PIXELS = float((1 + 2 * BOUNDARY_RINGS) ** 2)
# Rounds of "merge the small islands, lay out again": a round merges every island that is small
# at the current scale, so one or two suffice unless the clusters come out small again.
MERGE_ROUNDS = 4
# When the charts cannot fit with everything mergeable merged, the packing efficiency assumed in
# choosing which to leave out shrinks by this factor after each failed try.
_DROP_BACKOFF = 0.8


# Faces without UVs beyond which xatlas takes long enough to announce: 30 s for a noisy sphere
# of 81,920 faces here, 114 s for one of 327,680.
SLOW_UNWRAP_FACES = 50_000


class Rejected(InputError):
    """The mesh converts, but fails a requested filter (e.g. --min-manual-uv): skipped, not an error."""


@dataclass(frozen=True, eq=False)
class ConvertResult:
    gim: GeometryImage
    report: dict = field(default_factory=dict)


def convert_mesh(path: str | os.PathLike, resolution: int = 768, min_manual_uv: float = 0.0,
                 gap: int = GAP_PIXELS, notify: Callable[[str], None] | None = None) -> ConvertResult:
    """Convert the mesh at `path` into a resolution x resolution GIM (module docstring).

    gap: empty pixels kept between charts (>= 1; 2 by default). A diffusion model over latents of
    factor f separates charts more easily when they are at least f apart (the default model's data).
    notify: called with one line before a step that may take long (xatlas on more than
    SLOW_UNWRAP_FACES faces without UVs), so that a command can say what it is doing.

    Raises InputError for a file that cannot be converted and Rejected when the hand-unwrapped
    area fraction is below `min_manual_uv`.
    """
    try:
        return _convert(path, resolution, min_manual_uv, gap, notify)
    except UnwrapFailed as e:
        raise InputError(f"{path}: {e}") from None


def _convert(path: str | os.PathLike, resolution: int, min_manual_uv: float, gap: int,
             notify: Callable[[str], None] | None) -> ConvertResult:
    start = cpu_seconds()
    if resolution < 8:
        raise InputError(f"resolution {resolution} is too small (want at least 8)")
    if gap < 1:
        raise InputError(f"chart gap {gap} is too small (want at least 1, so that no 2x2 block touches two charts)")
    mesh = load_mesh(path)
    if notify is not None:  # (build_charts tells UVs apart again; this count is only for the notice)
        without_uvs = int((~usable_uvs(signed_uv_areas(mesh.uv))).sum())
        if without_uvs > SLOW_UNWRAP_FACES:
            notify(f"{path}: unwrapping {without_uvs:,} faces without UVs with xatlas (this can take minutes)")
    charts = build_charts(mesh)
    if not charts.num_charts:
        raise InputError(f"{path}: no face has a non-zero area")
    if charts.hand_area_fraction < min_manual_uv:
        raise Rejected(f"{path}: {charts.hand_area_fraction:.1%} of the surface has hand-made UVs, "
                       f"below --min-manual-uv {min_manual_uv:.0%}")
    fit = _fit(mesh, charts, resolution, gap, path)
    charts, packing, raster = fit.charts, fit.packing, fit.raster
    changes = []
    if fit.reunwrapped:
        changes.append(f"{fit.reunwrapped} self-overlapping charts were unwrapped again")
    if fit.islands_merged:
        changes.append(f"{fit.islands_merged} small islands were merged into clusters")
    if changes and charts.hand_area_fraction < min_manual_uv:  # judged on the UVs the GIM really uses
        raise Rejected(f"{path}: {charts.hand_area_fraction:.1%} of the surface has hand-made UVs once "
                       f"{' and '.join(changes)}, below --min-manual-uv {min_manual_uv:.0%}")
    if (raster.coverage > 1).any():
        raise InputError(f"{path}: UV layout is not injective even after re-unwrapping "
                         f"({int((raster.coverage > 1).sum())} pixels covered twice)")
    raster, seeded = _seed_empty_charts(raster, packing, fit.tri_px, charts.chart)
    raster = extend_boundary(raster, fit.tri_px, charts.chart, rings=BOUNDARY_RINGS)
    gim = _sample(mesh, charts, raster, resolution, path)
    face_area = triangle_areas_3d(mesh.corners)
    total = float(face_area.sum())
    surface = _surface_charts(gim.chart, charts.num_charts)[charts.chart]  # per chart face
    covered = float(face_area[charts.face[surface]].sum())
    lost_charts = int(charts.num_charts - len(np.unique(charts.chart[surface])))
    report = {
        "source": str(path),
        "faces": mesh.num_faces,
        "charts": int(charts.num_charts),
        "charts_hand": int(charts.hand.sum()),
        "charts_xatlas": int((~charts.hand).sum()),
        "charts_mirrored": int(charts.mirrored.sum()),
        "charts_reunwrapped": fit.reunwrapped,
        # Charts still under a pixel and its ring: islands with nothing to merge with (separate
        # little parts) and small xatlas charts; each holds at least its seed pixel.
        "charts_too_small": int((charts.areas * packing.scale**2 < MIN_CHART_PIXELS).sum()),
        "islands_merged": fit.islands_merged,
        "clusters": int(len(np.unique(charts.chart[fit.merged[charts.face]]))),
        "charts_seeded": seeded,
        "charts_dropped": fit.charts_dropped,
        "charts_lost": lost_charts,
        "area_covered": round(covered / total, 6) if total > 0 else 0.0,
        "degenerate_faces": charts.dropped,
        "hand_uv_fraction": round(charts.hand_area_fraction, 4),
        "pixels_per_unit": round(float(packing.scale), 3),
        "coverage": round(gim.valid_pixels / resolution**2, 4),
        "warnings": list(mesh.warnings),
        "cpu_seconds": round(cpu_seconds() - start, 3),
    }
    if fit.charts_dropped:
        report["warnings"].append(
            f"{path}: {fit.charts_dropped} small separate charts ({fit.area_dropped / total:.3%} of the "
            f"surface) cannot fit into {resolution} x {resolution} and were left out")
    if lost_charts:
        lost = float(face_area[charts.face[~surface]].sum())
        report["warnings"].append(
            f"{path}: {lost_charts} charts ({lost / total:.3%} of the surface) hold no pixel at this "
            f"resolution and are missing from the GIM")
    gim = GeometryImage(xyz=gim.xyz, mask=gim.mask, albedo=gim.albedo, chart=gim.chart,
                        meta={**gim.meta, "convert": {k: v for k, v in report.items() if k != "cpu_seconds"}})
    return ConvertResult(gim=gim, report=report)


@dataclass(frozen=True, eq=False)
class _Fit:
    """The layout `_fit` settled on. tri_px: (M, 3, 2) chart-face corners in raster pixel
    coordinates; merged: (F,) bool, the source faces of islands folded into clusters;
    area_dropped: 3D area of the charts left out (unit-box units^2)."""

    charts: Charts
    packing: Packing
    tri_px: np.ndarray
    raster: Raster
    merged: np.ndarray
    islands_merged: int
    reunwrapped: int
    charts_dropped: int
    area_dropped: float


def _fit(mesh: SourceMesh, charts: Charts, resolution: int, gap: int, path) -> _Fit:
    """Lay the charts out, merging small islands and re-unwrapping self-overlapping charts in
    rounds until neither is called for (module docstring); the last resort leaves charts out."""
    unwrap = np.zeros(mesh.num_faces, bool)  # faces handed to xatlas although they have UVs
    merged = np.zeros(mesh.num_faces, bool)
    tried = np.zeros(mesh.num_faces, bool)  # faces of islands offered for merging (never twice)
    islands_merged = reunwrapped = merge_rounds = reunwrap_rounds = 0
    while True:
        sizes, local = _chart_frames(charts)
        packing = _pack(charts, sizes, local, resolution, gap)
        if merge_rounds < MERGE_ROUNDS:
            if packing is None:  # foresee the scale that the charts able to hold pixels can afford
                _, keep = affordable_scale(charts.areas, sizes.max(axis=1), resolution, gap,
                                           BOUNDARY_RINGS, MIN_CHART_PIXELS)
                small = ~keep
            else:
                small = charts.areas * packing.scale**2 < MIN_CHART_PIXELS
            small &= np.bincount(charts.chart, weights=tried[charts.face], minlength=charts.num_charts) == 0
            offered, result = _merge_islands(mesh, charts, unwrap, small)
            tried |= offered
            if result is not None:
                charts, faces, count = result
                unwrap |= faces
                merged |= faces
                islands_merged += count
                merge_rounds += 1
                continue
        dropped, area_dropped = 0, 0.0
        if packing is None:
            kept, sizes, local, packing = _drop_to_fit(charts, sizes, local, resolution, gap, path)
            dropped = charts.num_charts - kept.num_charts
            area_dropped = float(charts.areas.sum() - kept.areas.sum())
            charts = kept
        tri_px = _placed_triangles(charts, packing, sizes, local)
        raster = rasterize_triangles(tri_px, resolution, resolution)
        overlapping = np.unique(charts.chart[_overlapping_faces(raster)])
        if len(overlapping) and reunwrap_rounds < REUNWRAP_ROUNDS:
            # A chart overlapping itself: hand it to xatlas and lay out again. Whether a slight fold
            # covers a pixel centre depends on the scale, which the new layout changes, so repeat.
            unwrap[charts.face[np.isin(charts.chart, overlapping)]] = True
            reunwrapped += int(len(overlapping))
            reunwrap_rounds += 1
            charts = build_charts(mesh, unwrap=unwrap)
            continue
        return _Fit(charts=charts, packing=packing, tri_px=tri_px, raster=raster, merged=merged,
                    islands_merged=islands_merged, reunwrapped=reunwrapped, charts_dropped=dropped,
                    area_dropped=area_dropped)


def _merge_islands(mesh: SourceMesh, charts: Charts, unwrap: np.ndarray,
                   small: np.ndarray) -> tuple[np.ndarray, tuple[Charts, np.ndarray, int] | None]:
    """Fold the mergeable `small` (K,) islands into xatlas clusters where that saves room.

    Every cluster of charts.island_clusters is unwrapped with xatlas (one build_charts call for
    all), and a cluster stays merged only when xatlas makes fewer charts of it than it had:
    xatlas cuts thin or strongly curved pieces (straps, cables) into more charts than it was
    given, and then the hand-made islands are better kept. unwrap: (F,) bool faces already
    handed to xatlas. Returns (offered: (F,) bool faces of the islands offered, merged or not;
    None when no cluster gains, else (charts, merged: (F,) bool faces now merged, islands merged)).
    """
    cluster, merge = island_clusters(mesh, charts, small)
    offered = np.zeros(mesh.num_faces, bool)
    if not merge.any():
        return offered, None
    offered[charts.face[merge[charts.chart]]] = True
    trial = build_charts(mesh, unwrap=unwrap | offered)
    face_cluster = np.full(mesh.num_faces, -1, np.int64)
    face_cluster[charts.face] = cluster[charts.chart]
    # A new chart lies in one cluster (its faces are edge-connected candidates): its first face says which.
    first = np.flatnonzero(np.r_[True, np.diff(trial.chart) != 0])
    num = int(cluster.max()) + 1
    before = np.bincount(cluster[cluster >= 0], minlength=num)
    after_cluster = face_cluster[trial.face[first]]
    gains = np.bincount(after_cluster[after_cluster >= 0], minlength=num) < before
    active = np.zeros(num, bool)
    active[cluster[merge]] = True
    accept = merge & gains[np.maximum(cluster, 0)]
    if not accept.any():
        return offered, None
    faces = np.zeros(mesh.num_faces, bool)
    faces[charts.face[accept[charts.chart]]] = True
    if not (active & ~gains).any():  # every cluster gains: the trial is the answer
        return offered, (trial, faces, int(accept.sum()))
    return offered, (build_charts(mesh, unwrap=unwrap | faces), faces, int(accept.sum()))


def _drop_to_fit(charts: Charts, sizes: np.ndarray, local: np.ndarray, resolution: int, gap: int,
                 path) -> tuple[Charts, np.ndarray, np.ndarray, Packing]:
    """Leave out the charts too small to hold MIN_CHART_PIXELS at the scale the others can afford
    (pack.affordable_scale), assuming a lower packing efficiency after each failed try, until the
    rest fits -> (charts, sizes, local, packing) of the rest. Only reached when nothing is left
    to merge. The largest chart alone always fits, so this ends."""
    efficiency = PACKING_EFFICIENCY
    while True:
        _, keep = affordable_scale(charts.areas, sizes.max(axis=1), resolution, gap, BOUNDARY_RINGS,
                                   MIN_CHART_PIXELS, efficiency)
        kept, rows = charts.select(keep), keep[charts.chart]
        packing = _pack(kept, sizes[keep], local[rows], resolution, gap)
        if packing is not None:
            return kept, sizes[keep], local[rows], packing
        if keep.sum() == 1:  # unreachable (one chart fills the image at some scale); never spin
            raise InputError(f"{path}: no chart fits into {resolution} x {resolution}")
        efficiency *= _DROP_BACKOFF


def _chart_frames(charts: Charts) -> tuple[np.ndarray, np.ndarray]:
    """Each chart turned to its smallest bounding box -> (sizes: (K, 2) box width and height in
    chart units, local: (M, 3, 2) corners relative to their chart's box minimum)."""
    coords = charts.coords.copy()
    starts = np.flatnonzero(np.r_[True, np.diff(charts.chart) != 0])
    ends = np.r_[starts[1:], len(coords)]
    for s, e in zip(starts, ends):  # each chart turned to its smallest bounding box
        pts = coords[s:e].reshape(-1, 2)
        coords[s:e] = rotate(pts, min_area_rotation(pts)).reshape(-1, 3, 2)
    flat = coords.reshape(-1, 2)
    lo = np.stack([np.minimum.reduceat(flat[:, d], starts * 3) for d in range(2)], 1)
    hi = np.stack([np.maximum.reduceat(flat[:, d], starts * 3) for d in range(2)], 1)
    local = flat - lo[np.repeat(charts.chart, 3)]
    return hi - lo, local.reshape(-1, 3, 2)


def _pack(charts: Charts, sizes: np.ndarray, local: np.ndarray, resolution: int, gap: int) -> Packing | None:
    """Pack the charts by their shapes at the largest common scale; None when they cannot fit."""
    try:
        return pack_charts(sizes, resolution, gap=gap, margin=BOUNDARY_RINGS, triangles=local,
                           chart_of_triangle=charts.chart)
    except PackingError:
        return None


def _placed_triangles(charts: Charts, packing: Packing, sizes: np.ndarray, local: np.ndarray) -> np.ndarray:
    """(M, 3, 2) chart-face corners in raster pixel coordinates, where `packing` puts them."""
    flat = local.reshape(-1, 2)
    corner_chart = np.repeat(charts.chart, 3)
    size = sizes[corner_chart]
    turned = packing.turned[corner_chart]
    # The quarter turn (u, v) -> (h - v, u) keeps the winding; so does v up -> rows down combined
    # with texture space's own v up (extraction reads rows upwards).
    u = np.where(turned, size[:, 1] - flat[:, 1], flat[:, 0])
    v = np.where(turned, flat[:, 0], flat[:, 1])
    height = np.where(turned, size[:, 0], size[:, 1])
    s = packing.scale
    x = packing.offsets[corner_chart, 0] + u * s
    y = packing.offsets[corner_chart, 1] + (height - v) * s
    # pack.py puts pixel centres at integer points, raster.py at half-integers.
    return (np.stack([x, y], 1) + 0.5).reshape(-1, 3, 2)


def _seed_empty_charts(raster: Raster, packing: Packing, tri_px: np.ndarray,
                       chart_of_face: np.ndarray) -> tuple[Raster, int]:
    """Give every chart that holds no pixel centre one pixel, so that no chart vanishes -> (raster, count).

    A sliver, or a separate part far under a pixel, can fall between the pixel centres. Its seed
    is the pixel of its footprint (pack.py reserves one for such charts, pack_shapes.py) that is
    nearest to the centroid of its largest triangle among those whose BOUNDARY_RINGS rings lie
    within the footprint too; it samples that centroid (barycentrics 1/3 each), and
    extend_boundary then grows rings round it from the chart's outline as round any chart.
    tri_px: (M, 3, 2) raster pixel corners; chart_of_face: (M,) chart id of each.
    """
    num = int(chart_of_face.max()) + 1
    held = np.zeros(num, bool)
    held[chart_of_face[raster.face[raster.face >= 0]]] = True
    if held.all():
        return raster, 0
    h, w = raster.face.shape
    owner = packing.footprint_image(h)
    m = BOUNDARY_RINGS
    padded = np.pad(owner, m, constant_values=-1)
    interior = owner >= 0  # pixels whose rings lie in their own footprint
    for di in range(2 * m + 1):
        for dj in range(2 * m + 1):
            interior &= padded[di:di + h, dj:dj + w] == owner
    ii, jj = np.nonzero(interior & ~held[np.maximum(owner, 0)])
    if not len(ii):
        return raster, 0
    k = owner[ii, jj]
    # The largest triangle of every chart (the first of equal ones) and its centroid.
    e1, e2 = tri_px[:, 1] - tri_px[:, 0], tri_px[:, 2] - tri_px[:, 0]
    area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    by_size = np.lexsort((-area, chart_of_face))
    lead = np.full(num, -1, np.int64)
    firsts = by_size[np.r_[True, chart_of_face[by_size][1:] != chart_of_face[by_size][:-1]]]
    lead[chart_of_face[firsts]] = firsts
    centre = tri_px[lead[k]].mean(axis=1)
    dist = (jj + 0.5 - centre[:, 0]) ** 2 + (ii + 0.5 - centre[:, 1]) ** 2
    order = np.lexsort((dist, k))
    pick = order[np.r_[True, k[order][1:] != k[order][:-1]]]
    face, bary, coverage = raster.face.copy(), raster.bary.copy(), raster.coverage.copy()
    face[ii[pick], jj[pick]] = lead[k[pick]]
    bary[ii[pick], jj[pick]] = 1.0 / 3.0
    coverage[ii[pick], jj[pick]] = 1
    return Raster(face, bary, coverage), int(len(pick))


def _surface_charts(chart: np.ndarray, num_charts: int) -> np.ndarray:
    """(K,) bool: the charts that the GIM holds as surface, i.e. that give at least one triangle
    when extracted (mesh/triangulate.py): a 2x2 pixel block with three pixels of the chart.
    chart: (H, W) int chart ids, -1 outside.

    The report's `area_covered` is the 3D area of the source faces in such charts over the 3D
    area of all source faces: the share of the source's surface that the GIM represents at all
    at its resolution (how finely is `pixels_per_unit`). What it misses is in degenerate faces
    (no area), charts left out to fit (`charts_dropped`) and charts that hold no pixel
    (`charts_lost`); the warnings give the last two as shares of the surface.
    """
    a, b, c, d = chart[:-1, :-1], chart[:-1, 1:], chart[1:, :-1], chart[1:, 1:]
    hit = np.zeros(num_charts + 1, bool)  # the last slot collects blocks without a triangle
    for p, q, r in ((a, c, d), (a, d, b), (a, c, b), (b, c, d)):  # the four triangles of a block
        hit[np.where((p >= 0) & (p == q) & (p == r), p, num_charts)] = True
    return hit[:num_charts]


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
