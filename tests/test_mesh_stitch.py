import numpy as np
import pytest

from gimdiff_cli.gim import GeometryImage
from gimdiff_cli.mesh import extract_mesh
from gimdiff_cli.mesh.normals import face_normals
from gimdiff_cli.mesh.stitch import hygiene, open_boundary_length, spacing, stitch


def merged_length(mesh):
    m = mesh.merged().parts[0]
    return open_boundary_length(m.vertices, m.faces)


def two_chart_plane(gap_px=2, offset=0.0, h=12, w=10, crack=0.0):
    """A plane cut into two charts that meet along x = 0 in 3D but sit apart in the image
    (with `offset`, the right chart is moved away from the seam in z instead; with `crack`, it
    is moved that far along +x, leaving a crack)."""
    W = 2 * w + gap_px
    xyz = np.zeros((h, W, 3), np.float32)
    chart = np.full((h, W), -1, np.int32)
    i, j = np.mgrid[0:h, 0:w]
    y = (i / (h - 1) - 0.5).astype(np.float32)
    xyz[:, :w] = np.stack([j / (w - 1) - 1.0, -y, np.zeros_like(y)], -1)
    # The right chart is sampled more finely along the seam (offset by half a step), as two charts
    # of a converted mesh are: their border vertices do not coincide.
    y2 = np.clip(y + 0.5 / (h - 1), -0.5, 0.5)
    xyz[:, w + gap_px:] = np.stack([j / (w - 1) + crack, -y2, np.full_like(y, offset)], -1)
    chart[:, :w], chart[:, w + gap_px:] = 0, 1
    mask = chart >= 0
    albedo = np.zeros((h, W, 3), np.uint8)
    return GeometryImage(xyz=xyz, mask=mask, albedo=albedo, chart=chart)


def nearest_distance(points, to):
    from scipy.spatial import cKDTree

    return cKDTree(to).query(points)[0]


def test_a_seam_with_t_junctions_closes_exactly_without_moving_anything():
    # Both borders lie on x = 0, sampled at different heights: a converted GIM's seam.
    mesh = extract_mesh(two_chart_plane(), normals=False)
    stitched = stitch(mesh)
    outer = 2 * 2.0 + 2 * 1.0  # the plane's own border: 2 x 1 rectangle
    assert merged_length(mesh) > outer + 1.5, "the seam counts twice before stitching"
    assert merged_length(stitched) == pytest.approx(outer), "every T-junction is closed"
    assert [p.name for p in stitched.parts] == [p.name for p in mesh.parts], "parts stay separate"
    for a, b in zip(mesh.parts, stitched.parts):
        # Each side gains the other's seam vertices; no vertex leaves its place.
        assert len(b.vertices) > len(a.vertices)
        assert nearest_distance(a.vertices, b.vertices).max() == 0.0
        assert nearest_distance(b.vertices, np.concatenate([p.vertices for p in mesh.parts])).max() == 0.0
        assert np.all(face_normals(b.vertices, b.faces)[:, 2] > 0), "no face turns"
        assert b.uv is not None and b.uv.shape == (len(b.vertices), 2)
    assert hygiene(stitched) == {"zero_area_faces": 0, "unused_vertices": 0, "non_manifold_edges": 0}


def test_a_crack_closes_and_stays_manifold():
    # The right chart 0.4 spacings off along +x: a crack, as between a generated GIM's charts.
    step = 1 / 9
    mesh = extract_mesh(two_chart_plane(crack=0.4 * step), normals=False)
    stitched = stitch(mesh)
    outer = 2 * 2.0 + 2 * 1.0 + 0.4 * step * 2  # the outline grows by the crack's width
    before, after = merged_length(mesh), merged_length(stitched)
    assert after - outer < 0.05 * (before - outer), (before, after)
    assert hygiene(stitched)["non_manifold_edges"] == 0
    before_points = np.concatenate([p.vertices for p in mesh.parts])
    for b in stitched.parts:
        assert nearest_distance(b.vertices, before_points).max() <= 1.5 * spacing(mesh), "moves within the tolerance"
        assert np.all(face_normals(b.vertices, b.faces)[:, 2] > 0), "no face turns"


def test_parts_that_only_come_close_are_not_fused():
    mesh = extract_mesh(two_chart_plane(offset=0.5))
    s = stitch(mesh)
    for a, b in zip(mesh.parts, s.parts):
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_a_chart_wrapped_round_a_cylinder_closes_its_own_seam():
    h, w = 10, 24
    i, j = np.mgrid[0:h, 0:w]
    theta = 2 * np.pi * j / (w - 1)  # the first and last columns meet in 3D
    height = (i / (h - 1) - 0.5).astype(np.float64)
    height[:, -1] = np.clip(height[:, -1] + 0.5 / (h - 1), -0.5, 0.5)  # sampled apart, as a converter would
    xyz = np.stack([0.3 * np.cos(theta), height, -0.3 * np.sin(theta)], -1).astype(np.float32)
    xyz[:, -1, 0], xyz[:, -1, 2] = xyz[:, 0, 0], xyz[:, 0, 2]
    gim = GeometryImage(xyz=xyz, mask=np.ones((h, w), bool), albedo=np.zeros((h, w, 3), np.uint8),
                        chart=np.zeros((h, w), np.int32))
    mesh = extract_mesh(gim)
    rings = 2 * 2 * np.pi * 0.3
    before, after = merged_length(mesh), merged_length(stitch(mesh))
    assert before > rings + 1.5 and (after - rings) < 0.05 * (before - rings), (before, after, rings)
    assert hygiene(stitch(mesh))["non_manifold_edges"] == 0


def test_three_sheets_on_one_seam_leave_no_non_manifold_edge():
    # Two coplanar charts and a third standing up along their seam, sampled almost alike along it:
    # zippering all three onto one line would give 8 of its edges three faces each (measured with
    # the check switched off); the zipper takes those back.
    h, w, gap = 9, 6, 2
    W = 3 * w + 2 * gap
    xyz = np.zeros((h, W, 3), np.float32)
    chart = np.full((h, W), -1, np.int32)
    i, j = np.mgrid[0:h, 0:w].astype(np.float32)
    s = j / (w - 1)
    sheets = (lambda y: (s - 1, y, 0 * s), lambda y: (s, y, 0 * s), lambda y: (0 * s, y, s))
    for k, sheet in enumerate(sheets):
        cols = slice(k * (w + gap), k * (w + gap) + w)
        xyz[:, cols] = np.stack(sheet(np.clip((i + 0.02 * k) / (h - 1), 0, 1)), -1)
        chart[:, cols] = k
    # The first chart's right column and the others' left columns lie on x = z = 0.
    gim = GeometryImage(xyz=xyz, mask=chart >= 0, albedo=np.zeros((h, W, 3), np.uint8), chart=chart)
    mesh = extract_mesh(gim, normals=False)
    stitched = stitch(mesh)
    assert hygiene(stitched) == {"zero_area_faces": 0, "unused_vertices": 0, "non_manifold_edges": 0}
    assert merged_length(stitched) < merged_length(mesh), "where two sheets can be zippered, they are"


def test_commands_stitch_by_default():
    mesh = extract_mesh(two_chart_plane(), stitch=True)
    assert merged_length(mesh) < merged_length(extract_mesh(two_chart_plane())) - 1.5


def test_a_part_the_zipper_empties_is_dropped():
    """A generated GIM (the default model, an empty prompt, 2 steps) with a one-face chart whose
    three vertices all lie within half a spacing of other charts' borders: the zipper takes its
    face, and the part must go with it (a GLB accessor needs a vertex)."""
    from pathlib import Path

    from exporters.glb import glb_bytes
    from gimdiff_cli.gim import load_gim

    gim = load_gim(Path(__file__).parent / "data" / "zipper_empties_a_part.npz")
    loose = extract_mesh(gim, smooth=2, smooth_radius=4)
    zipped = extract_mesh(gim, smooth=2, smooth_radius=4, stitch=True)
    assert min(len(p.faces) for p in loose.parts) >= 1
    assert len(zipped.parts) == len(loose.parts) - 1, "one part is zipped away"
    assert all(len(p.faces) and len(p.vertices) for p in zipped.parts)
    assert glb_bytes(zipped)[:4] == b"glTF"
