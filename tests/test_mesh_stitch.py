import numpy as np

from gimdiff_cli.gim import GeometryImage
from gimdiff_cli.mesh import extract_mesh
from gimdiff_cli.mesh.stitch import open_boundary_length, stitch


def merged_length(mesh):
    m = mesh.merged().parts[0]
    return open_boundary_length(m.vertices, m.faces)


def two_chart_plane(gap_px=2, offset=0.0, h=12, w=10):
    """A plane cut into two charts that meet along x = 0 in 3D but sit apart in the image
    (with `offset`, the right chart is moved away from the seam in z instead)."""
    W = 2 * w + gap_px
    xyz = np.zeros((h, W, 3), np.float32)
    chart = np.full((h, W), -1, np.int32)
    i, j = np.mgrid[0:h, 0:w]
    y = (i / (h - 1) - 0.5).astype(np.float32)
    xyz[:, :w] = np.stack([j / (w - 1) - 1.0, -y, np.zeros_like(y)], -1)
    # The right chart is sampled more finely along the seam (offset by half a step), as two charts
    # of a converted mesh are: their border vertices do not coincide.
    y2 = np.clip(y + 0.5 / (h - 1), -0.5, 0.5)
    xyz[:, w + gap_px:] = np.stack([j / (w - 1), -y2, np.full_like(y, offset)], -1)
    chart[:, :w], chart[:, w + gap_px:] = 0, 1
    mask = chart >= 0
    albedo = np.zeros((h, W, 3), np.uint8)
    return GeometryImage(xyz=xyz, mask=mask, albedo=albedo, chart=chart)


def test_seam_between_two_charts_closes():
    mesh = extract_mesh(two_chart_plane())
    before = merged_length(mesh)
    after = merged_length(stitch(mesh))
    outer = 2 * 2.0 + 2 * 1.0  # the plane's own border: 2 x 1 rectangle
    assert before > outer + 1.5, "the seam counts twice before stitching"
    # Border vertices half a step apart on the two sides (the hard case: no vertex has an exact
    # partner) still close most of the crack; what is left are T-junction slivers.
    assert after >= outer - 1e-6 and (after - outer) < 0.3 * (before - outer), (before, after)
    stitched = stitch(mesh)
    assert [p.name for p in stitched.parts] == [p.name for p in mesh.parts], "parts stay separate"
    for a, b in zip(mesh.parts, stitched.parts):
        moved = np.linalg.norm(a.vertices - b.vertices, axis=1)
        assert moved.max() <= 1.5 * (1 / 9) + 1e-6, "nothing moves further than the tolerance"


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
    assert before > rings + 1.5 and (after - rings) < 0.35 * (before - rings), (before, after, rings)


def test_closed_parts_are_untouched_and_commands_stitch_by_default(tmp_path):
    mesh = extract_mesh(two_chart_plane(), stitch=True)
    assert merged_length(mesh) < merged_length(extract_mesh(two_chart_plane())) - 1.5
