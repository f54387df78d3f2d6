"""Meshes with thousands of UV islands: small islands are merged into xatlas clusters so that the
mesh converts at any resolution, large islands keep their hand-made UVs, and the report says how
much was merged and how much of the surface the GIM holds (pipeline.py, "Small islands")."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from convert_meshes import cube_six_islands, save, textured
from gimdiff_cli.convert import pipeline
from gimdiff_cli.convert.charts import build_charts, island_clusters
from gimdiff_cli.convert.load import load_mesh
from gimdiff_cli.convert.pack import affordable_scale, pack_charts
from gimdiff_cli.convert.pipeline import convert_mesh
from gimdiff_cli.convert.quality import conversion_quality


def islands_torus(n_major: int = 80, n_minor: int = 50, radius: float = 1.0, tube: float = 0.3):
    """A torus of n_major x n_minor quads whose every quad is its own UV island (a cell of a grid
    in u < 0.5): (V, 3) vertices, (F, 3) faces wound outwards, (V, 2) UVs, no vertex shared."""
    i, j = (a.ravel() for a in np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij"))

    def at(a, b):
        theta, phi = 2 * np.pi * a / n_major, 2 * np.pi * b / n_minor
        ring = radius + tube * np.cos(phi)
        return np.stack([ring * np.cos(theta), tube * np.sin(phi), ring * np.sin(theta)], -1)

    q = len(i)
    corners = np.stack([at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1)], 1)  # (Q, 4, 3)
    cells = int(np.ceil(np.sqrt(q)))
    cu, cv = (np.arange(q) % cells) / cells * 0.5, (np.arange(q) // cells) / cells
    du, dv = 0.4 / cells, 0.8 / cells
    # Corners 0 -> 1 run along the tube (theta), 0 -> 3 round it (phi): faces (0, 2, 1), (0, 3, 2)
    # face outwards, and u along phi, v along theta keeps their UV triangles counter-clockwise.
    uv = np.stack([np.stack([cu, cv], -1), np.stack([cu, cv + dv], -1),
                   np.stack([cu + du, cv + dv], -1), np.stack([cu + du, cv], -1)], 1)
    base = 4 * np.arange(q)[:, None]
    faces = np.concatenate([base + [0, 2, 1], base + [0, 3, 2]])
    return corners.reshape(-1, 3), faces, uv.reshape(-1, 2)


def sheet(offset, side: float, uv0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An 8 x 8-quad square sheet of `side` in a plane y = const, one UV island of 0.2 x 0.2 at uv0."""
    n = 8
    a, b = np.mgrid[0:n + 1, 0:n + 1]
    v = np.stack([a.ravel() / n * side, np.zeros(a.size), b.ravel() / n * side], 1) + offset
    uv = np.stack([a.ravel(), b.ravel()], 1) / n * 0.2 + uv0
    k = (a * (n + 1) + b)[:-1, :-1].ravel()
    faces = np.concatenate([np.stack([k, k + 1, k + n + 2], 1), np.stack([k, k + n + 2, k + n + 1], 1)])
    return v, faces, uv


def many_islands_mesh(n_major: int = 80, n_minor: int = 50) -> trimesh.Trimesh:
    """The torus of `islands_torus` (4000 islands by default) and two large sheets, each one
    hand-made island, in one mesh."""
    parts = [islands_torus(n_major, n_minor), sheet([1.6, 0.0, -1.0], 1.5, [0.55, 0.1]),
             sheet([-3.2, 0.0, -1.0], 1.5, [0.55, 0.6])]
    v, f, uv, start = [], [], [], 0
    for pv, pf, puv in parts:
        v.append(pv)
        f.append(pf + start)
        uv.append(puv)
        start += len(pv)
    return textured(np.concatenate(v), np.concatenate(f), np.concatenate(uv), color=[200, 40, 40, 255])


@pytest.fixture(scope="module")
def islands_path(tmp_path_factory):
    return save(many_islands_mesh(), tmp_path_factory.mktemp("islands") / "islands.glb")


def scattered_triangles(count: int = 3000, size: float = 0.01):
    """`count` separate little triangles (no shared vertex, each its own UV island) on a grid in
    the plane y = -1, and a 2 x 2 sheet: parts that no unwrap can join. Returns (mesh, area of
    one triangle, total area)."""
    side = int(np.ceil(np.sqrt(count)))
    k = np.arange(count)
    origin = np.stack([(k % side) * 0.05, np.full(count, -1.0), (k // side) * 0.05], 1)
    shape = np.array([[0, 0, 0], [size, 0, 0], [0, 0, size]], float)
    v = (origin[:, None] + shape).reshape(-1, 3)
    cell = np.stack([(k % side) / side * 0.5, (k // side) / side], 1)
    uv = (cell[:, None] + np.array([[0, 0], [0.3, 0], [0, 0.3]]) / side).reshape(-1, 2)
    f = np.arange(3 * count).reshape(-1, 3)[:, [0, 2, 1]]  # wound to face +y, UVs counter-clockwise
    sv, sf, suv = sheet([0.0, 0.5, 0.0], 2.0, [0.6, 0.4])
    mesh = textured(np.concatenate([v, sv]), np.concatenate([f, sf + len(v)]),
                    np.concatenate([uv, suv]), color=[40, 200, 40, 255])
    return mesh, 0.5 * size * size, count * 0.5 * size * size + 4.0


@pytest.fixture(scope="module")
def converted(islands_path):
    """The islands mesh at 256 and 768 px: {resolution: ConvertResult}."""
    return {r: convert_mesh(islands_path, resolution=r) for r in (256, 768)}


def test_thousands_of_islands_convert_at_256(islands_path, converted):
    r = converted[256].report
    # 4002 charts cannot fit into 256 x 256 at one pixel each: the torus's islands are merged.
    assert r["islands_merged"] > 3500 and 0 < r["clusters"] < 100 and r["charts"] == 2 + r["clusters"]
    assert r["charts_dropped"] == 0 and r["charts_lost"] == 0
    assert r["area_covered"] >= 0.9999, r
    # The two sheets keep their hand-made UVs: they are the hand-made charts, with their area.
    sheet_share = 2 * 2.25 / (2 * 2.25 + many_islands_mesh().area - 2 * 2.25)
    assert r["charts_hand"] == 2 and r["hand_uv_fraction"] == pytest.approx(sheet_share, abs=1e-3)
    q = conversion_quality(islands_path, converted[256].gim, samples=20000)
    assert q["chamfer_pct"] < 0.02 and abs(q["area_ratio"] - 1) < 0.03, q
    meta = converted[256].gim.meta["convert"]
    assert meta["islands_merged"] == r["islands_merged"] and meta["area_covered"] == r["area_covered"]


def test_large_islands_keep_their_uvs_exactly(islands_path, converted):
    """The sheets' charts are the ones build_charts makes from the file's UVs, face for face and
    corner for corner, once the torus's 4000 islands are merged."""
    mesh = load_mesh(islands_path)
    before = build_charts(mesh)
    big = np.flatnonzero(before.areas > 0.5 * before.areas.max())
    after = pipeline._fit(mesh, before, 256, pipeline.GAP_PIXELS, islands_path).charts
    assert len(big) == 2 and after.hand.sum() == 2
    for k, h in zip(big, np.flatnonzero(after.hand)):  # both keep their order: hand charts come first
        np.testing.assert_array_equal(after.face[after.chart == h], before.face[before.chart == k])
        np.testing.assert_array_equal(after.coords[after.chart == h], before.coords[before.chart == k])


def test_higher_resolution_needs_fewer_merges(converted):
    low, high = converted[256].report, converted[768].report
    assert high["islands_merged"] < low["islands_merged"]
    assert high["charts_hand"] > low["charts_hand"] and high["area_covered"] >= 0.9999


def test_merging_counts_against_min_manual_uv(islands_path):
    with pytest.raises(pipeline.Rejected, match="small islands were merged into clusters"):
        convert_mesh(islands_path, resolution=256, min_manual_uv=0.5)


def test_a_mesh_that_fits_converts_exactly_as_without_merging(tmp_path, monkeypatch):
    path = save(cube_six_islands(), tmp_path / "cube.glb")
    res = convert_mesh(path, resolution=128)
    r = res.report
    assert (r["islands_merged"], r["clusters"], r["charts_seeded"], r["charts_dropped"]) == (0, 0, 0, 0)
    assert r["area_covered"] == 1.0 and r["charts"] == 6
    monkeypatch.setattr(pipeline, "MIN_CHART_PIXELS", 0.0)
    monkeypatch.setattr(pipeline, "MERGE_ROUNDS", 0)
    plain = convert_mesh(path, resolution=128).gim
    for name in ("xyz", "mask", "albedo", "chart"):
        np.testing.assert_array_equal(getattr(res.gim, name), getattr(plain, name))


def test_separate_little_parts_are_left_out_and_reported(tmp_path):
    mesh, one, total = scattered_triangles()
    path = save(mesh, tmp_path / "scatter.glb")
    r = convert_mesh(path, resolution=64).report
    # 3001 separate parts cannot share a chart, and they cannot fit into 64 x 64 one by one.
    assert r["islands_merged"] == 0 and r["charts_dropped"] > 0
    assert r["charts"] + r["charts_dropped"] == 3001 and r["charts_lost"] == 0
    assert r["area_covered"] == pytest.approx(1 - r["charts_dropped"] * one / total, abs=2e-6)
    assert any("were left out" in w for w in r["warnings"])


def test_a_part_far_under_a_pixel_is_seeded_not_lost(tmp_path):
    mesh, one, total = scattered_triangles(count=3, size=0.002)
    path = save(mesh, tmp_path / "specks.glb")
    res = convert_mesh(path, resolution=64)
    r = res.report
    assert r["charts"] == 4 and r["charts_seeded"] == 3 and r["charts_lost"] == 0
    assert r["area_covered"] == 1.0
    gim = res.gim
    for c in gim.chart_ids:  # every speck holds its seed and ring, at its own place
        assert (gim.chart == c).sum() >= 9
    q = conversion_quality(path, gim, samples=5000)
    assert q["chamfer_pct"] < 0.5, q


def test_island_clusters_join_only_small_neighbours():
    # Three quads in a row, each its own island, and a separate fourth: small = first, second, fourth.
    v = np.array([[x, 0, z] for x in range(5) for z in (0, 1)], float)
    quads = [(0, 2, 3, 1), (2, 4, 5, 3), (4, 6, 7, 5)]
    faces, uv = [], []
    for n, (a, b, c, d) in enumerate(quads):
        faces += [[4 * n, 4 * n + 1, 4 * n + 2], [4 * n, 4 * n + 2, 4 * n + 3]]
        uv += [[0.25 * n, 0], [0.25 * n + 0.2, 0], [0.25 * n + 0.2, 0.2], [0.25 * n, 0.2]]
    corners = np.concatenate([v[list(q)] for q in quads] + [v[[0, 2, 3, 1]] + [0, 5, 0]])
    faces += [[12, 13, 14], [12, 14, 15]]
    uv += [[0.8, 0.5], [0.9, 0.5], [0.9, 0.6], [0.8, 0.6]]
    mesh_t = textured(corners, faces, uv)
    from gimdiff_cli.convert.source import SourceMesh

    mesh = SourceMesh(corners=mesh_t.vertices[mesh_t.faces], uv=np.asarray(uv)[mesh_t.faces],
                      material=np.zeros(8, np.int32), materials=[], colors=None,
                      center=np.zeros(3), scale=1.0)
    charts = build_charts(mesh)
    assert charts.num_charts == 4
    first = charts.chart[np.searchsorted(charts.face, [0, 2, 4, 6])]
    small = np.zeros(4, bool)
    small[first[[0, 1, 3]]] = True
    cluster, merge = island_clusters(mesh, charts, small)
    assert merge[first].tolist() == [True, True, False, False], "the separate quad has nothing to join"
    assert cluster[first[0]] == cluster[first[1]] and cluster[first[2]] == -1


def test_affordable_scale_keeps_what_holds_pixels():
    areas = np.r_[[100.0], np.full(5000, 1e-3)]
    longest = np.sqrt(areas) * 1.2
    s, keep = affordable_scale(areas, longest, 256, gap=2, margin=1, min_pixels=9.0)
    assert keep[0] and not keep[1:].any(), "5000 specks cannot hold 9 px at what the big chart affords"
    assert s > 0 and 100 * s**2 < 256**2 and pack_charts(np.array([[12.0, 12.0]]), 256).scale > s * 0.5
    # Nothing small: everything kept, and the scale is no more than the packer reaches.
    sizes = np.full((30, 2), 1.0)
    s, keep = affordable_scale(sizes.prod(axis=1), sizes.max(axis=1), 256)
    assert keep.all() and s <= pack_charts(sizes, 256).scale * 1.1


def test_slivers_get_a_seed_footprint_and_one_seed_pixel():
    """Charts that reach no pixel centre are packed with a one-pixel footprint (plus rings), and
    the pipeline seeds exactly that pixel: every chart then has pixels, all inside footprints
    that keep the gap."""
    from test_convert_pack import check_shape_packing, closer_than, shaped_charts

    from gimdiff_cli.convert.raster import extend_boundary, rasterize_triangles

    tri, ids, sizes = shaped_charts(40, 3, "mix")
    # A long slanted sliver and a speck, both kept off the lattice of pixel centres (corners at
    # whole chart units would land on centres, as box minima are placed on them).
    slivers = np.array([[[0, 2e-4], [1.5, 0.3137], [1.5, 0.3137 + 1e-6]],
                        [[2e-4, 3e-4], [9e-4, 2e-4], [5e-4, 9e-4]]] * 10, float)
    tri = np.concatenate([tri, slivers])
    ids = np.concatenate([ids, 40 + np.arange(20)])
    sizes = np.concatenate([sizes, [[1.5, 0.3138], [1e-3, 1e-3]] * 10])
    p = pack_charts(sizes, 256, gap=2, margin=1, triangles=tri, chart_of_triangle=ids)
    check_shape_packing(p, tri, ids, sizes, 256, 2, 1)
    footprints = p.footprint_image(256)
    assert all((footprints == k).sum() >= 9 for k in range(40, 60)), "a seed footprint is a pixel and its ring"
    tri_px = (p.place(np.repeat(ids, 3), tri.reshape(-1, 2), sizes, flip_v=True) + 0.5).reshape(-1, 3, 2)
    raster = rasterize_triangles(tri_px, 256, 256)
    assert not np.isin(ids[raster.face[raster.face >= 0]], np.arange(40, 60)).any(), "slivers hold no centre"
    seeded, count = pipeline._seed_empty_charts(raster, p, tri_px, ids)
    assert count == 20
    grown = extend_boundary(seeded, tri_px, ids, rings=1)
    image = np.where(grown.face >= 0, ids[np.maximum(grown.face, 0)], -1)
    assert set(np.unique(image[image >= 0])) == set(range(60))
    assert (footprints[image >= 0] == image[image >= 0]).all() and not closer_than(image, 2).any()


def test_report_and_manifest_say_what_was_merged(islands_path, tmp_path):
    from click.testing import CliRunner

    from gimdiff_cli.cli import main
    from gimdiff_cli.convert.batch import run_batch

    out = tmp_path / "islands.npz"
    res = CliRunner().invoke(main, ["convert", str(islands_path), "-o", str(out), "--resolution", "256", "--report"])
    assert res.exit_code == 0, res.output
    assert "small islands merged into" in res.stderr and "% of the surface covered" in res.stderr
    assert res.stdout.splitlines() == [str(out)]
    summary = run_batch(islands_path.parent, tmp_path / "batch", resolution=256)
    (row,) = summary.rows
    assert row["islands_merged"] > 3500 and 0 < row["clusters"] < 100 and row["area_covered"] >= 0.9999
