import itertools

import numpy as np
import pytest

from conftest import grid_gim
from gimdiff_cli.gim import GeometryImage
from gimdiff_cli.mesh import extract_mesh, triangulate_gim
from gimdiff_cli.mesh.normals import DEGENERATE_HEIGHT, face_normals
from gimdiff_cli.mesh.triangulate import DEFAULT_DIAGONAL, DIAGONALS


def canonical(tri):
    """A triangle as a tuple of pixel ids, rotated so the smallest comes first (winding kept)."""
    k = int(np.argmin(tri))
    return tuple(int(t) for t in np.roll(tri, -k))


def reference_triangles(xyz, labels, rule="crease"):
    """Per-block Sander triangulation written the slow, obvious way (test oracle): the split of a
    full block ranks proper and unfolded > with a degenerate triangle > folded, the rule decides
    within a rank; degenerate triangles are never emitted."""
    h, w = labels.shape
    same = labels[:, 1:] == labels[:, :-1]
    dist = np.linalg.norm(xyz[:, 1:] - xyz[:, :-1], axis=-1)[same & (labels[:, 1:] >= 0)]
    full_pairs = []
    for i, j in itertools.product(range(h - 1), range(w - 1)):
        block = labels[i:i + 2, j:j + 2]
        if block.min() >= 0 and (block == block[0, 0]).all():
            full_pairs += [np.sum((xyz[i, j + 1] - xyz[i, j]) ** 2), np.sum((xyz[i + 1, j] - xyz[i, j]) ** 2)]
    tiny = DEGENERATE_HEIGHT * float(np.median(full_pairs)) if full_pairs else 0.0
    normal = lambda p, q, r: np.cross(xyz[q] - xyz[p], xyz[r] - xyz[p])
    proper = lambda tri: np.linalg.norm(normal(*tri)) > tiny
    out = set()
    for i, j in itertools.product(range(h - 1), range(w - 1)):
        p = {"a": (i, j), "b": (i, j + 1), "c": (i + 1, j), "d": (i + 1, j + 1)}
        lab = {k: labels[v] for k, v in p.items()}
        pid = {k: v[0] * w + v[1] for k, v in p.items()}
        if min(lab.values()) >= 0 and len(set(lab.values())) == 1:
            splits = {"ad": [("a", "c", "d"), ("a", "d", "b")], "bc": [("a", "c", "b"), ("b", "c", "d")]}
            rank, cos = {}, {}
            for name, tris in splits.items():
                n1, n2 = (normal(*(p[k] for k in tri)) for tri in tris)
                cos[name] = n1 @ n2 / max(np.linalg.norm(n1) * np.linalg.norm(n2), 1e-30)
                ok = all(proper([p[k] for k in tri]) for tri in tris)
                rank[name] = (2 if cos[name] > -0.5 else 0) if ok else 1
            ad = np.sum((xyz[p["a"]] - xyz[p["d"]]) ** 2)
            bc = np.sum((xyz[p["b"]] - xyz[p["c"]]) ** 2)
            by_rule = {"fixed": True, "shorter": ad <= bc, "longer": ad >= bc, "planar": cos["ad"] >= cos["bc"]}
            if rule == "crease":
                beyond = {"a": (i - 1, j - 1), "d": (i + 2, j + 2), "b": (i - 1, j + 2), "c": (i + 2, j - 1)}
                inside = all(0 <= y < h and 0 <= x < w and labels[y, x] == lab["a"] for y, x in beyond.values())
                bend = {f"{x}{y}": np.sum((xyz[beyond[x]] + xyz[beyond[y]] - xyz[p[x]] - xyz[p[y]]) ** 2)
                        for x, y in ("ad", "bc")} if inside else None
                by_rule["crease"] = bend["ad"] < bend["bc"] if inside and bend["ad"] != bend["bc"] else ad >= bc
            split = by_rule[rule] if rank["ad"] == rank["bc"] else rank["ad"] > rank["bc"]
            tris = splits["ad" if split else "bc"]
        else:
            tris = []
            for omit, tri in (("b", "acd"), ("c", "adb"), ("d", "acb"), ("a", "bcd")):
                ls = {lab[k] for k in tri}
                if len(ls) == 1 and lab[tri[0]] >= 0 and lab[omit] != lab[tri[0]]:
                    tris.append(tuple(tri))
        for tri in tris:
            if proper([p[k] for k in tri]):
                out.add((lab[tri[0]], canonical(np.array([pid[k] for k in tri]))))
    return out


def triangles_as_pixels(parts, pixel_of_vertex):
    out, start = set(), 0
    for part in parts:
        pix = pixel_of_vertex[start:start + len(part.vertices)]
        for f in part.faces:
            out.add((part.chart_id, canonical(pix[f])))
        start += len(part.vertices)
    return out


@pytest.mark.parametrize("h, w", [(2, 2), (3, 5), (17, 15), (64, 48)])
def test_full_chart_gives_two_triangles_per_block_and_keeps_positions(h, w):
    gim = grid_gim(h, w)
    parts, pix = triangulate_gim(gim.xyz, gim.mask, gim.chart)
    assert len(parts) == 1
    part = parts[0]
    assert len(part.faces) == 2 * (h - 1) * (w - 1)
    assert len(part.vertices) == h * w, "every valid pixel is a vertex"
    assert np.array_equal(part.vertices, gim.xyz.reshape(-1, 3)[pix]), "positions are kept exactly"
    i, j = np.divmod(pix, w)
    np.testing.assert_array_equal(part.uv, np.stack([(j + 0.5) / w, 1 - (i + 0.5) / h], 1).astype(np.float32))
    assert part.faces.dtype == np.int32 and part.faces.min() >= 0 and part.faces.max() < len(part.vertices)


def test_every_2x2_configuration_matches_sanders_rules():
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(2, 2, 3)).astype(np.float32)
    for bits in range(16):
        mask = np.array([[bits & 1, bits & 2], [bits & 4, bits & 8]], bool)
        chart = np.where(mask, 0, -1).astype(np.int32)
        parts, _ = triangulate_gim(xyz, mask, chart)
        n = sum(len(p.faces) for p in parts)
        assert n == {4: 2, 3: 1}.get(int(mask.sum()), 0), f"mask {mask.tolist()}"


def test_split_follows_the_shorter_3d_diagonal_under_that_rule():
    xyz = np.zeros((2, 2, 3), np.float32)
    xyz[0, 0], xyz[0, 1], xyz[1, 0], xyz[1, 1] = [0, 0, 0], [1, 0, 0], [0, 0, -1], [1, 0, -1]
    mask = np.ones((2, 2), bool)
    for lift, short in ((0.0, "ad"), (1.0, "bc")):  # a tie takes a-d; lifting d lengthens a-d
        xyz[1, 1, 1] = lift
        (part,), pix = triangulate_gim(xyz, mask, None, diagonal="shorter")
        edges = {frozenset(pix[f][[k, (k + 1) % 3]]) for f in part.faces for k in range(3)}
        diag = frozenset({0, 3}) if short == "ad" else frozenset({1, 2})
        assert diag in edges, short


@pytest.mark.parametrize("rule", DIAGONALS)
def test_random_gims_match_the_reference(rule):
    rng = np.random.default_rng(42)
    for trial in range(30):
        h, w = rng.integers(2, 14, 2)
        xyz = rng.normal(size=(h, w, 3)).astype(np.float32)
        if trial % 5 == 1:  # smooth sheets too, where the crease rule has pixels beyond
            i, j = np.mgrid[0:h, 0:w]
            xyz = np.stack([j, np.sin(i + 0.3 * j) + 0.05 * xyz[..., 1], i], -1).astype(np.float32)
        mask = rng.random((h, w)) < rng.uniform(0.3, 1.0)
        chart = np.where(mask, rng.integers(0, 3, (h, w)), -1).astype(np.int32)
        if trial % 3 == 0:  # big arbitrary ids must work too
            chart = np.where(mask, chart * 1_000_003 + 7, -1).astype(np.int32)
        if trial % 4 == 2:  # mostly one chart, so that most blocks are full
            chart = np.where(mask, 5, -1).astype(np.int32)
        parts, pix = triangulate_gim(xyz, mask, chart, diagonal=rule)
        got = triangles_as_pixels(parts, pix)
        ids = np.unique(chart[mask])
        want = {(int(np.searchsorted(ids, lab)), tri) for lab, tri in reference_triangles(xyz, chart, rule)}
        assert got == want, f"trial {trial}"
        used = np.concatenate([np.unique(p.faces) for p in parts]) if parts else np.zeros(0)
        assert len(used) == len(pix), "every vertex is used by a face"


def test_a_fold_along_a_diagonal_is_split_along_it():
    # A sheet folded by 90 degrees along the pixel diagonal i = j: the shorter diagonal of every
    # block on the fold is the chord across it, the flatter one the fold itself.
    n = 9
    i, j = np.mgrid[0:n, 0:n].astype(np.float64)
    along, across = (i + j) / np.sqrt(2), (j - i) / np.sqrt(2)
    xyz = np.stack([along, np.maximum(across, 0), np.maximum(-across, 0)], -1).astype(np.float32)
    mask = np.ones((n, n), bool)
    fold = {(k * n + k, (k + 1) * n + k + 1) for k in range(1, n - 3)}  # blocks with pixels beyond
    for rule, on_fold in (("crease", True), ("longer", True), ("shorter", False), ("planar", False)):
        (part,), pix = triangulate_gim(xyz, mask, None, diagonal=rule)
        edges = {tuple(sorted(pix[f][[k, (k + 1) % 3]])) for f in part.faces for k in range(3)}
        assert fold <= edges if on_fold else not fold & edges, rule
    (part,), _ = triangulate_gim(xyz, mask, None)
    # Along the fold every triangle lies in one of the two planes: normals +z or +y only.
    n_ = face_normals(part.vertices, part.faces)
    n_ /= np.linalg.norm(n_, axis=1, keepdims=True)
    assert np.all(np.isclose(np.abs(n_).max(axis=1), 1, atol=1e-5)), "no triangle cuts the fold"
    assert DEFAULT_DIAGONAL == "crease"


def test_coincident_and_collinear_pixels_give_no_degenerate_faces():
    # Border pixels written onto the chart's outline, as `gimdiff convert` does: the last column
    # takes the positions of the one before it (coincident) and the last row lies on one line.
    h, w = 7, 8
    i, j = np.mgrid[0:h, 0:w].astype(np.float32)
    xyz = np.stack([j, np.zeros_like(i), -i], -1)
    xyz[:, -1] = xyz[:, -2]
    xyz[-1, :, 2] = xyz[-2, :, 2]  # collinear with, and coincident to, the row above
    xyz[0, 0] = xyz[1, 1]  # one block's diagonal corners coincide: no area, no folded pair
    mask = np.ones((h, w), bool)
    for rule in DIAGONALS:
        parts, pix = triangulate_gim(xyz, mask, None, diagonal=rule)
        (part,) = parts
        area = np.linalg.norm(face_normals(part.vertices, part.faces), axis=1)
        assert area.min() > 1e-3, rule
        assert np.all(face_normals(part.vertices, part.faces)[:, 1] < 0), "all face one way (-y), none folded"
        assert len(np.unique(part.faces)) == len(part.vertices) == len(pix), "no unused vertex"
        # The sheet is (w - 2) x (h - 2); only the block whose corner moved loses its unit area.
        assert 0.5 * area.sum() == pytest.approx((w - 2) * (h - 2) - 1, rel=1e-5), "the surface is kept"


def test_never_joins_charts_or_wraps_at_the_border():
    h, w = 6, 8
    gim = grid_gim(h, w, chart_cols=2, gap=0)  # two charts touching, no gap
    chart = gim.chart.copy()
    chart[:, -1] = 0  # the last column belongs to chart 0: adjacent only by wrapping around
    parts, pix = triangulate_gim(gim.xyz, gim.mask, chart)
    start = 0
    for part in parts:
        p = pix[start:start + len(part.vertices)]
        start += len(part.vertices)
        assert np.all(chart.ravel()[p] == np.unique(chart)[part.chart_id])
        i, j = np.divmod(p[part.faces], w)
        assert np.all(np.ptp(j, axis=1) <= 1) and np.all(np.ptp(i, axis=1) <= 1)


def test_winding_is_counter_clockwise_in_texture_space():
    # Texture space (u right, v up) mapped to the plane z = 0: CCW faces have +z normals.
    h, w = 9, 7
    i, j = np.mgrid[0:h, 0:w]
    xyz = np.stack([j, -i, np.zeros_like(i)], -1).astype(np.float32)
    mask = np.random.default_rng(3).random((h, w)) < 0.8
    parts, _ = triangulate_gim(xyz, mask, None)
    for part in parts:
        n = face_normals(part.vertices, part.faces)
        assert np.all(n[:, 2] > 0) and np.allclose(n[:, :2], 0)


def test_parts_from_mask_components_when_chart_is_absent():
    gim = grid_gim(10, 20, chart_cols=3, gap=2)
    parts, _ = triangulate_gim(gim.xyz, gim.mask, None)
    assert [p.name for p in parts] == ["part_000", "part_001", "part_002"]
    assert sum(len(p.faces) for p in parts) == 3 * 2 * 9 * 4  # three 10x5 bands
    mesh = extract_mesh(GeometryImage.from_mask_components(gim.xyz, gim.mask, gim.albedo))
    assert len(mesh.parts) == 3


def test_charts_without_triangles_are_left_out_and_empty_gims_give_nothing():
    mask = np.zeros((5, 5), bool)
    mask[0, 0] = mask[2, 2] = mask[4, 0] = True  # lone pixels
    xyz = np.zeros((5, 5, 3), np.float32)
    parts, pix = triangulate_gim(xyz, mask, None)
    assert parts == [] and len(pix) == 0
    assert triangulate_gim(xyz, np.zeros((5, 5), bool), None)[0] == []
    assert triangulate_gim(np.zeros((1, 5, 3), np.float32), np.ones((1, 5), bool), None)[0] == []


def test_extract_mesh_normals_texture_and_merge():
    gim = grid_gim(12, 30, chart_cols=3, gap=2)
    mesh = extract_mesh(gim)
    assert len(mesh.parts) == 3 and mesh.texture.shape == gim.albedo.shape
    assert np.array_equal(mesh.texture[gim.mask], gim.albedo[gim.mask]), "valid texels unchanged"
    bg = ~gim.mask
    assert not np.array_equal(mesh.texture[bg], gim.albedo[bg]), "background bled from charts"
    for part in mesh.parts:
        np.testing.assert_allclose(np.linalg.norm(part.normals, axis=1), 1, atol=1e-5)
        fn = face_normals(part.vertices, part.faces)
        # Vertex normals agree with the faces around them.
        assert np.all(np.sum(part.normals[part.faces[:, 0]] * fn, axis=1) > 0)
    merged = extract_mesh(gim, merge_parts=True)
    assert len(merged.parts) == 1
    assert merged.num_faces == mesh.num_faces and merged.num_vertices == mesh.num_vertices
    np.testing.assert_array_equal(merged.parts[0].vertices, np.concatenate([p.vertices for p in mesh.parts]))


def test_crease_normals_keep_hard_edges_and_smooth_the_rest():
    # A GIM folded at a right angle down its middle column: x < 0 lies flat, x > 0 stands up.
    h, w = 6, 9
    i, j = np.mgrid[0:h, 0:w].astype(np.float32)
    u = j - 4
    xyz = np.stack([np.minimum(u, 0), np.maximum(u, 0), -i], -1).astype(np.float32)
    gim = GeometryImage(xyz=xyz, mask=np.ones((h, w), bool), albedo=np.zeros((h, w, 3), np.uint8),
                        chart=np.zeros((h, w), np.int32))
    smooth = extract_mesh(gim).parts[0]
    hard = extract_mesh(gim, crease_angle=30).parts[0]
    assert len(hard.vertices) > len(smooth.vertices) == h * w, "fold vertices are split"
    n = face_normals(hard.vertices, hard.faces)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    # Every corner's normal is within the crease angle of its face's normal.
    cos = np.einsum("fkc,fc->fk", hard.normals[hard.faces], n)
    assert cos.min() > np.cos(np.radians(30)) - 1e-5
    assert np.array_equal(np.unique(hard.vertices, axis=0), np.unique(smooth.vertices, axis=0)), "positions kept"
    # A gently curved sheet keeps one vertex per pixel.
    assert len(extract_mesh(grid_gim(8, 8), crease_angle=30).parts[0].vertices) == 64


@pytest.mark.parametrize("scale, offset", [(1e-20, 0.0), (3e-8, 0.0), (0.3, 0.0), (1e12, 0.0), (1e30, 0.0),
                                           (1.0, 1e4), (1e12, 3e14)])
def test_extraction_does_not_depend_on_the_units(scale, offset):
    """A GIM at any scale, or far from the origin, gives the mesh of the unit one, in its own
    units: float32 extraction arithmetic runs in a unit frame (no faces lost to overflow or
    underflow, no warnings)."""
    import warnings
    from dataclasses import replace

    from scipy.spatial import cKDTree

    gim = grid_gim(24, 26, chart_cols=2, gap=2)
    settings = dict(stitch=True, smooth=2, crease_angle=60.0)
    unit = extract_mesh(gim, **settings)
    moved = replace(gim, xyz=np.where(gim.mask[..., None], gim.xyz.astype(np.float64) * scale + offset, 0)
                    .astype(np.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an overflow in numpy is a RuntimeWarning
        mesh = extract_mesh(moved, **settings)
    assert mesh.num_faces == unit.num_faces and len(mesh.parts) == len(unit.parts)
    for got, want in zip(mesh.parts, unit.parts):
        back = (got.vertices.astype(np.float64) - offset) / scale
        size = np.ptp(want.vertices, axis=0).max()
        tol = 1e-5 * size + 2 * np.spacing(np.float32(abs(offset))) / scale
        assert np.abs(cKDTree(want.vertices).query(back)[0]).max() <= tol
        assert np.allclose(np.abs((got.normals * want.normals[cKDTree(want.vertices).query(back)[1]]).sum(1)).min(),
                           1.0, atol=1e-3)
        assert got.vertices.dtype == np.float32
