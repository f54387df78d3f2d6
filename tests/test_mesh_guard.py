import numpy as np
import pytest

from conftest import REPO, grid_gim
from gimdiff_cli.gim import GeometryImage, load_gim
from gimdiff_cli.mesh import extract_mesh, triangulate_gim
from gimdiff_cli.mesh.spacing import reference_spacing
from gimdiff_cli.mesh.triangulate import DEFAULT_MAX_EDGE_RATIO

EXAMPLE = REPO / "examples" / "mushroom.npz"


def faces_as_pixels(parts, pix):
    out, start = set(), 0
    for part in parts:
        out |= {tuple(sorted(int(p) for p in pix[start + f])) for f in part.faces}
        start += len(part.vertices)
    return out


def test_a_smooth_chart_keeps_all_its_faces():
    gim = grid_gim(40, 32, chart_cols=2, gap=1)
    plain, _ = triangulate_gim(gim.xyz, gim.mask, gim.chart)
    guarded, _ = triangulate_gim(gim.xyz, gim.mask, gim.chart, max_edge_ratio=DEFAULT_MAX_EDGE_RATIO)
    assert [len(p.faces) for p in guarded] == [len(p.faces) for p in plain]
    assert extract_mesh(gim).num_faces == extract_mesh(gim, max_edge_ratio=0).num_faces


def test_a_jump_loses_exactly_the_faces_across_it():
    h, w, jump_col = 20, 24, 13
    gim = grid_gim(h, w)
    xyz = gim.xyz.copy()
    xyz[:, jump_col:, 1] += 1.0  # the right part of the chart jumps ~25 spacings up
    xyz[5, 4, 1] += 1.0  # and one lone pixel jumps too
    jumpy = GeometryImage(xyz=xyz, mask=gim.mask, albedo=gim.albedo, chart=gim.chart)
    plain, pix = triangulate_gim(xyz, jumpy.mask, jumpy.chart)
    guarded, gpix = triangulate_gim(xyz, jumpy.mask, jumpy.chart, max_edge_ratio=DEFAULT_MAX_EDGE_RATIO)
    before, after = faces_as_pixels(plain, pix), faces_as_pixels(guarded, gpix)
    cols = lambda f: {p % w for p in f}
    crossing = {f for f in before if min(cols(f)) < jump_col <= max(cols(f)) or 5 * w + 4 in f}
    # A column of blocks, two faces each, and one face in each of the pixel's four blocks (the
    # shorter-diagonal split keeps the jumped pixel out of the other).
    assert len(crossing) == 2 * (h - 1) + 4
    assert after == before - crossing
    # The mesh stays valid: the jumped pixel, left without a face, is no vertex any more (no
    # unused vertices, docs/mesh.md); face indices in range.
    assert len(pix) == h * w and len(gpix) == h * w - 1
    for part in guarded:
        assert part.faces.min() >= 0 and part.faces.max() < len(part.vertices)
    mesh = extract_mesh(jumpy)
    assert mesh.num_faces == len(after) and extract_mesh(jumpy, max_edge_ratio=0).num_faces == len(before)


def test_reference_spacing_is_the_chart_median_or_the_objects():
    labels = np.array([[0, 0, 0, 1, 1]], np.int64)
    xyz = np.array([[[0, 0, 0], [1, 0, 0], [3, 0, 0], [10, 0, 0], [10.1, 0, 0]]], np.float32)
    # chart 0: distances 1 and 2 (median 1.5); chart 1: 0.1, below the object's median 1.
    np.testing.assert_allclose(reference_spacing(xyz, labels, 2), [1.5, 1.0])


def test_real_converted_meshes_lose_no_faces_with_the_default():
    gim = load_gim(EXAMPLE)
    plain, _ = triangulate_gim(gim.xyz, gim.mask, gim.chart)
    guarded, _ = triangulate_gim(gim.xyz, gim.mask, gim.chart, max_edge_ratio=DEFAULT_MAX_EDGE_RATIO)
    assert sum(len(p.faces) for p in guarded) == sum(len(p.faces) for p in plain)
