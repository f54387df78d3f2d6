"""The headless renderer (render/raster.py, render/views.py) and `gimdiff render`."""

import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from PIL import Image

from conftest import REPO, SHARED_MESHES
from gimdiff_cli.mesh.parts import MeshPart, MeshParts
from gimdiff_cli.render import Soup, figure_row, raster, render, soup_from_mesh_parts, soup_from_source
from gimdiff_cli.render.raster import rasterize_depth
from gimdiff_cli.render.views import _LIGHT, BACKGROUND, CLAY

EXAMPLE = REPO / "examples" / "mushroom.npz"
BOX_TEXTURED = SHARED_MESHES / "BoxTextured.glb"
GAP = 6  # white columns between figure_row panels


# ----------------------------------------------------------------------------- helpers


def centres(h, w):
    """(H, W, 2) pixel centres as (x, y)."""
    y, x = np.mgrid[0:h, 0:w] + 0.5
    return np.stack([x, y], -1)


def brute_inside(tri, h, w):
    """Pixel centres inside the closed triangle `tri` (3, 2), either winding, by edge signs."""
    p = centres(h, w)
    s = []
    for i in range(3):
        a, b = tri[i], tri[(i + 1) % 3]
        s.append((b[0] - a[0]) * (p[..., 1] - a[1]) - (b[1] - a[1]) * (p[..., 0] - a[0]))
    s = np.stack(s)
    return (s >= 0).all(0) | (s <= 0).all(0)


def brute_bary(tri, p):
    """Barycentric coordinates of points p (N, 2) in triangle tri (3, 2)."""
    m = np.array([[tri[0, 0] - tri[2, 0], tri[1, 0] - tri[2, 0]],
                  [tri[0, 1] - tri[2, 1], tri[1, 1] - tri[2, 1]]])
    l01 = np.linalg.solve(m, (p - tri[2]).T).T
    return np.c_[l01, 1 - l01.sum(1)]


def box(lo=(-0.5, -0.5, -0.5), hi=(0.5, 0.5, 0.5)):
    b = trimesh.creation.box(bounds=np.array([lo, hi], float))
    return np.asarray(b.vertices, np.float64), np.asarray(b.faces, np.int64)


def soup(*boxes, colour=None):
    """A flat-shaded Soup of (vertices, faces) parts, uniform `colour` (or no albedo: clay only)."""
    corners = np.concatenate([v[f] for v, f in boxes])
    part = np.concatenate([np.full(len(f), k) for k, (_, f) in enumerate(boxes)])
    albedo = None
    if colour is not None:
        def albedo(face, bary):
            return np.broadcast_to(np.asarray(colour, np.uint8), (len(face), 3)).copy()
    return Soup(corners=corners, normals=None, part=part, albedo=albedo)


def fg(image):
    """Foreground mask: pixels that are not the background colour."""
    return (image != BACKGROUND).any(-1)


def bbox(mask):
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return rows[0], rows[-1], cols[0], cols[-1]


def runs(flags):
    """[(start, stop)] of the True runs in a 1-D bool array."""
    d = np.diff(np.r_[0, flags.astype(np.int8), 0])
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def parts_box(lo, hi, name="box"):
    """A MeshPart box whose UVs cover the texture's bottom-left quarter (any colour of a uniform texture)."""
    v, f = box(lo, hi)
    uv = (v[:, :2] - np.min(v[:, :2], 0)) / np.ptp(v[:, :2], 0).max() * 0.5
    return MeshPart(name=name, vertices=v.astype(np.float32), faces=f.astype(np.int32), uv=uv.astype(np.float32))


# ----------------------------------------------------------------------------- rasterize_depth


TRIANGLES = [
    [[2.3, 1.7], [13.6, 4.2], [5.1, 14.4]],      # one winding
    [[5.1, 14.4], [13.6, 4.2], [2.3, 1.7]],      # the same, reversed
    [[14.9, 0.2], [0.4, 8.8], [15.7, 15.1]],     # wide, obtuse
    [[-6.2, -3.3], [25.4, 3.9], [4.4, 30.8]],    # larger than the frame: clipped
    [[1.2, 7.05], [14.8, 7.35], [8.1, 9.2]],     # thin sliver
    [[10.2, 10.3], [11.1, 10.4], [10.4, 11.2]],  # smaller than a pixel, covering one centre
]



@pytest.mark.parametrize("tri", TRIANGLES)
def test_a_triangle_covers_exactly_the_pixel_centres_inside_it(tri):
    h, w = 16, 20
    tri = np.array(tri)
    face, bary = rasterize_depth(tri[None], np.zeros((1, 3)), h, w)
    want = brute_inside(tri, h, w)
    assert face.shape == (h, w) and bary.shape == (h, w, 3)
    np.testing.assert_array_equal(face >= 0, want)
    assert (face[want] == 0).all()
    # Barycentrics are in the corners' order and put the pixel centre back where it is.
    p = centres(h, w)[want]
    b = bary[want].astype(np.float64)
    np.testing.assert_allclose(b, brute_bary(tri, p), atol=1e-5)
    np.testing.assert_allclose(b @ tri, p, atol=1e-4)
    assert (b >= -1e-6).all() and np.allclose(b.sum(1), 1, atol=1e-6)
    assert (bary[~want] == 0).all()


def test_offscreen_triangles_cover_nothing_and_clip_the_rest():
    tris = np.array([[[-9.0, 2.0], [-1.0, 3.0], [-4.0, 9.0]],    # left of the frame
                     [[3.0, 17.0], [9.0, 30.0], [12.0, 20.0]],   # below it
                     [[14.2, -5.0], [30.0, 7.7], [13.1, 12.6]]])  # partly right of it
    face, _ = rasterize_depth(tris, np.zeros((3, 3)), 16, 16)
    assert set(np.unique(face)) == {-1, 2}
    np.testing.assert_array_equal(face == 2, brute_inside(tris[2], 16, 16))


@pytest.mark.parametrize("case", ["collinear", "sub-pixel", "needle render"])
def test_a_picture_in_which_no_pixel_centre_is_inside_a_triangle(case):
    """A face whose screen box holds pixel centres, none of them inside it, draws nothing."""
    if case == "needle render":
        # One needle-thin triangle: `gimdiff render needle.obj` exits 3 with this IndexError.
        corners = np.array([[[0.3456, 0.8216, 0.3304], [-1.3032, 0.9054, 0.4464], [-1.3023, 0.9054, 0.4480]]])
        image = render(Soup(corners=corners, normals=None, part=np.zeros(1, int), albedo=None), 16)
        assert image.shape == (16, 16, 3)
        return
    tri = {"collinear": [[1.2, 1.3], [5.4, 5.5], [9.6, 9.7]],
           "sub-pixel": [[10.2, 10.3], [10.9, 11.2], [10.4, 10.8]]}[case]
    tri = np.array(tri)
    assert not brute_inside(tri, 16, 16).any()
    face, bary = rasterize_depth(tri[None], np.zeros((1, 3)), 16, 16)
    assert (face == -1).all() and (bary == 0).all()


def test_the_nearer_triangle_wins_where_two_overlap():
    h = w = 16
    a = [[1.3, 1.2], [14.7, 2.1], [3.2, 14.6]]
    b = [[14.6, 14.8], [2.4, 6.3], [13.9, 0.8]]
    tris = np.array([a, b])
    in_a, in_b = brute_inside(tris[0], h, w), brute_inside(tris[1], h, w)
    both = in_a & in_b
    assert both.sum() > 20
    for depth, near in (([1.0, 2.0], 1), ([2.0, 1.0], 0)):  # larger depth is nearer the camera
        d = np.repeat(np.array(depth)[:, None], 3, 1)
        face, _ = rasterize_depth(tris, d, h, w)
        assert (face[both] == near).all()
        assert (face[in_a & ~in_b] == 0).all() and (face[in_b & ~in_a] == 1).all()
        assert (face[~in_a & ~in_b] == -1).all()
        # The order the faces come in does not matter.
        face2, _ = rasterize_depth(tris[::-1], d[::-1], h, w)
        assert (face2[both] == 1 - near).all()


def test_interpenetrating_triangles_resolve_per_pixel_by_interpolated_depth():
    """Two triangles whose depth planes cross: each pixel shows the one nearer at that pixel."""
    h = w = 16
    tris = np.array([[[-1.0, -1.0], [40.0, -1.0], [-1.0, 40.0]],
                     [[17.0, -2.0], [17.0, 40.0], [-30.0, 8.0]]])
    coef = np.array([[0.3, -0.1, 0.2], [-0.2, 0.15, 1.1]])  # depth = a x + b y + c, per face

    def plane(p, k):
        return coef[k, 0] * p[..., 0] + coef[k, 1] * p[..., 1] + coef[k, 2]

    depth = np.stack([plane(tris[k], k) for k in range(2)])
    face, bary = rasterize_depth(tris, depth, h, w)
    p = centres(h, w)
    z = np.stack([np.where(brute_inside(tris[k], h, w), plane(p, k), -np.inf) for k in range(2)])
    want = np.where(np.isfinite(z).any(0), z.argmax(0), -1)
    assert (want == 0).any() and (want == 1).any(), "the planes cross inside the frame"
    np.testing.assert_array_equal(face, want)
    # The winning face's barycentrics interpolate its depth to the plane's value at the centre.
    hit = face >= 0
    zi = np.einsum("nk,nk->n", bary[hit].astype(np.float64), depth[face[hit]])
    np.testing.assert_allclose(zi, z.max(0)[hit], atol=1e-5)


def _zbuffer_reference(tris, depth, h, w):
    p = centres(h, w).reshape(-1, 2)
    best = np.full(len(p), -np.inf)
    face = np.full(len(p), -1)
    for k, tri in enumerate(tris):
        inside = brute_inside(tri, h, w).ravel()
        if not inside.any():
            continue
        z = np.full(len(p), -np.inf)
        z[inside] = brute_bary(tri, p[inside]) @ depth[k]
        win = z > best
        best[win], face[win] = z[win], k
    return face.reshape(h, w)


def test_many_random_triangles_match_a_brute_force_zbuffer_in_any_chunking(monkeypatch):
    rng = np.random.default_rng(7)
    h, w = 16, 18
    centre = rng.uniform(-2, 20, (40, 1, 2))
    tris = centre + rng.uniform(-6, 6, (40, 3, 2))
    depth = rng.uniform(-1, 1, (40, 3))
    want = _zbuffer_reference(tris, depth, h, w)
    face, bary = rasterize_depth(tris, depth, h, w)
    np.testing.assert_array_equal(face, want)
    assert len(np.unique(face)) > 15
    # Small chunks (about one face at a time, some covering no pixel centre) give the same picture.
    monkeypatch.setattr(raster, "_MAX_CANDIDATES", 7)
    face2, bary2 = rasterize_depth(tris, depth, h, w)
    np.testing.assert_array_equal(face2, face)
    np.testing.assert_array_equal(bary2, bary)


# ----------------------------------------------------------------------------- render


def test_a_cube_is_centred_and_fits_the_frame_on_a_background():
    size = 64
    image = render(soup(box()), size, textured=False)
    assert image.shape == (size, size, 3) and image.dtype == np.uint8
    mask = fg(image)
    r0, r1, c0, c1 = bbox(mask)
    assert mask.sum() > 0.3 * size * size
    assert abs((r0 + r1 + 1) / 2 - size / 2) <= 1 and abs((c0 + c1 + 1) / 2 - size / 2) <= 1, "centred"
    assert min(r0, c0) >= 1 and max(r1, c1) <= size - 2, "inside the frame with a margin"
    assert min(r1 - r0, c1 - c0) >= 0.6 * size, "fills the frame"
    p = centres(size, size)[mask] - size / 2
    assert np.linalg.norm(p, axis=1).max() <= 0.46 * size + 1, "within the fitted circle"
    assert (image[~mask] == BACKGROUND).all()
    # Clay is CLAY times a shade in [0.3, 1]: never the background, and grey-ish.
    px = image[mask].astype(np.float64)
    assert (px <= CLAY + 0.5).all() and (px >= np.floor(0.3 * CLAY) - 1).all()
    # Fitted to the frame: where the object is and how big it is make no difference.
    v, f = box()
    moved = render(soup((v * 3.7 + [5.0, -2.0, 11.0], f)), size, textured=False)
    assert (fg(moved) != mask).sum() <= 3


def test_a_cube_seen_head_on_is_one_flat_square():
    size = 64
    image = render(soup(box()), size, azimuth=0, elevation=0, textured=False)
    mask = fg(image)
    r0, r1, c0, c1 = bbox(mask)
    assert mask[r0:r1 + 1, c0:c1 + 1].all(), "a filled square"
    side = 0.46 * size / np.sqrt(0.75)  # unit cube: radius is half the diagonal
    assert abs((r1 - r0 + 1) - side) <= 1.5 and abs((c1 - c0 + 1) - side) <= 1.5
    # Only the front face shows, lit by the fixed light: one colour.
    want = np.clip(CLAY * (0.3 + 0.7 * max(_LIGHT[2], 0)), 0, 255).astype(np.uint8)
    assert (image[mask] == want).all()


def test_shading_is_two_sided():
    v, f = box()
    front = render(soup((v, f)), 48, azimuth=20, elevation=30, textured=False)
    back = render(soup((v, f[:, ::-1])), 48, azimuth=20, elevation=30, textured=False)
    np.testing.assert_array_equal(front, back)


def test_up_is_up_and_positive_elevation_looks_from_above():
    size = 64
    base = box((-0.5, -0.5, -0.5), (0.5, 0.0, 0.5))
    post = box((-0.1, 0.0, -0.1), (0.1, 0.5, 0.1))
    image = render(soup(base, post), size, azimuth=0, elevation=0, textured=False)
    mask = fg(image)
    r0, r1, _, _ = bbox(mask)
    top, bottom = mask[r0 + 2].sum(), mask[r1 - 2].sum()
    assert top < 0.4 * bottom, "the thin post is at the top of the picture"
    # The cube's top face coloured red: seen from above at +30 degrees, not at -30.
    v, f = box()
    normals = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    is_top = normals[:, 1] > 0.5
    assert is_top.sum() == 2

    def albedo(face, bary):
        return np.where(is_top[face][:, None], [255, 0, 0], [0, 0, 255]).astype(np.uint8)

    s = Soup(corners=v[f], normals=None, part=np.zeros(len(f), int), albedo=albedo)
    red = lambda im: ((im[..., 0] > 0) & (im[..., 2] == 0)).sum()
    assert red(render(s, size, azimuth=30, elevation=30)) > 0.05 * size * size
    assert red(render(s, size, azimuth=30, elevation=-30)) == 0


def test_azimuth_turns_the_object():
    size = 48
    thing = soup(box((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5)), box((0.5, -0.5, -0.5), (1.5, 0.0, 0.0)),
                 box((-0.5, 0.5, 0.2), (0.0, 1.2, 0.5)))
    views = {a: render(thing, size, azimuth=a, elevation=15, textured=False) for a in (0, 60, 90, 200, 360)}
    for a, b in ((0, 60), (0, 90), (60, 90), (90, 200), (0, 200)):
        assert (views[a] != views[b]).any(-1).sum() > 20, (a, b)
    assert (views[0] != views[360]).any(-1).sum() <= 2, "a full turn is the same view"
    # Orthographic: from behind (azimuth + 180, no elevation) the silhouette is the mirror image.
    m0 = fg(render(thing, size, azimuth=25, elevation=0, textured=False))
    m180 = fg(render(thing, size, azimuth=205, elevation=0, textured=False))
    assert (m180 != m0[:, ::-1]).sum() <= 3
    assert (m0 != m0[:, ::-1]).sum() > 30, "the object is not symmetric"


def test_a_uniform_texture_renders_its_colour_under_the_same_shading_as_clay():
    colour = np.array([40, 110, 220], np.uint8)
    texture = np.broadcast_to(colour, (8, 8, 3)).copy()
    mesh = MeshParts(parts=[parts_box((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))], texture=texture)
    s = soup_from_mesh_parts(mesh)
    assert s.normals is not None and s.albedo is not None
    tex = render(s, 64, textured=True)
    clay = render(s, 64, textured=False)
    mask = fg(clay)
    np.testing.assert_array_equal(fg(tex), mask)
    t, c = tex[mask].astype(np.float64), clay[mask].astype(np.float64)
    shade = t[:, 2] / colour[2]
    assert (shade > 0.29).all() and (shade <= 1).all() and np.ptp(shade) > 0.05, "lit, and shaded"
    assert np.abs(t - shade[:, None] * colour).max() <= 2, "the texture's hue on every pixel"
    assert np.abs(c - shade[:, None] * CLAY).max() <= 3, "clay: grey, the same shading"
    assert (t[:, 2] - t[:, 0]).mean() > 80 and np.abs(c[:, 0] - c[:, 2]).max() <= 13


def test_texture_coordinates_have_their_origin_at_the_bottom_left():
    """A quad facing the camera, v up: the texture's top rows show at the top of the picture."""
    v = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]], np.float32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    texture = np.zeros((8, 8, 3), np.uint8)
    texture[:4, :, 0] = 255  # top half red
    texture[4:, :, 2] = 255  # bottom half blue
    texture[:, :2, 1] = 255  # left quarter gets green as well
    s = soup_from_mesh_parts(MeshParts(parts=[MeshPart("q", v, f, uv=uv)], texture=texture))
    image = render(s, 64, azimuth=0, elevation=0).astype(int)
    r0, r1, c0, c1 = bbox(fg(image))
    inner = image[r0 + 3:r1 - 2, c0 + 3:c1 - 2]
    h, w = inner.shape[:2]
    top, bottom = inner[: h // 3], inner[-h // 3:]
    assert (top[..., 0] > 100).all() and (top[..., 2] == 0).all()
    assert (bottom[..., 2] > 100).all() and (bottom[..., 0] == 0).all()
    assert (inner[:, : w // 8, 1] > 100).all() and (inner[:, -w // 3:, 1] == 0).all()


@pytest.mark.parametrize("suffix", [".ply", ".glb"])
def test_a_mesh_files_vertex_colours_show_through_soup_from_source(tmp_path, suffix):
    from gimdiff_cli.convert.load import load_mesh
    from gimdiff_cli.convert.source import linear_to_srgb

    stored = np.array([30, 140, 220])
    b = trimesh.creation.box()
    b.visual.face_colors = [*stored, 255]
    b.export(tmp_path / f"c{suffix}")
    # PLY's colour bytes are sRGB; glTF's COLOR_0 is linear (trimesh writes the bytes as they are)
    colour = stored if suffix == ".ply" else np.round(linear_to_srgb(stored / 255.0) * 255)
    s = soup_from_source(load_mesh(tmp_path / f"c{suffix}"))
    assert s.normals is None
    image = render(s, 48)
    mask = fg(image)
    px = image[mask].astype(np.float64)
    shade = px[:, 2] / colour[2]
    assert (shade > 0.29).all() and len(np.unique(np.round(shade, 2))) >= 2, "flat faces, lit differently"
    assert np.abs(px - shade[:, None] * colour).max() <= 2


# ----------------------------------------------------------------------------- figure_row and explode


def two_boxes():
    """Two 0.8-wide boxes along x with a 0.4 gap; as a textured two-part MeshParts."""
    texture = np.broadcast_to(np.array([200, 60, 30], np.uint8), (4, 4, 3)).copy()
    parts = [parts_box((-1.0, -0.3, -0.4), (-0.2, 0.3, 0.4), "a"), parts_box((0.2, -0.3, -0.4), (1.0, 0.3, 0.4), "b")]
    return soup_from_mesh_parts(MeshParts(parts=parts, texture=texture))


def panel(row, k, size):
    return row[:, k * (size + GAP):k * (size + GAP) + size]


def test_figure_row_panels_and_the_extra_exploded_panel():
    size = 48
    s = two_boxes()
    assert sorted(np.unique(s.part)) == [0, 1]
    plain = figure_row(None, s, size, azimuth=10, elevation=5)
    assert plain.shape == (size, 2 * size + GAP, 3)
    np.testing.assert_array_equal(panel(plain, 0, size), render(s, size, 10, 5, textured=True))
    np.testing.assert_array_equal(panel(plain, 1, size), render(s, size, 10, 5, textured=False))
    assert (plain[:, size:size + GAP] == 255).all()
    assert (panel(plain, 0, size) != panel(plain, 1, size)).any(), "textured differs from clay"
    exploded = figure_row(None, s, size, explode=1.0, azimuth=10, elevation=5)
    assert exploded.shape == (size, 3 * size + 2 * GAP, 3), "one panel more"
    np.testing.assert_array_equal(exploded[:, :plain.shape[1]], plain)
    np.testing.assert_array_equal(panel(exploded, 2, size), render(s, size, 10, 5, explode=1.0))
    assert (panel(exploded, 2, size) != panel(exploded, 0, size)).any()
    # With an atlas: it comes first, scaled to the panel with nearest-neighbour sampling.
    atlas = np.zeros((6, 6, 3), np.uint8)
    atlas[::2, ::2] = [255, 255, 0]
    atlas[1::2, 1::2] = [0, 128, 255]
    with_atlas = figure_row(atlas, s, size, explode=1.0, azimuth=10, elevation=5)
    assert with_atlas.shape == (size, 4 * size + 3 * GAP, 3)
    np.testing.assert_array_equal(panel(with_atlas, 0, size), np.repeat(np.repeat(atlas, 8, 0), 8, 1))
    np.testing.assert_array_equal(with_atlas[:, size + GAP:], exploded)


def test_the_exploded_view_moves_the_parts_apart():
    size = 96
    row = figure_row(None, two_boxes(), size, explode=1.0, azimuth=0, elevation=0)

    def gap_ratio(image):
        spans = runs(fg(image).any(0))
        assert len(spans) == 2, spans
        (a0, a1), (b0, b1) = spans
        return (b0 - a1) / ((a1 - a0 + b1 - b0) / 2)

    plain, exploded = gap_ratio(panel(row, 0, size)), gap_ratio(panel(row, 2, size))
    # Geometry: gap 0.4 / width 0.8 plainly; parts moved out by their 0.6 offsets: gap 1.6 / width 0.8.
    assert abs(plain - 0.5) < 0.12 and abs(exploded - 2.0) < 0.25
    # Each part keeps its own size and shape; only the picture's scale changes to fit.
    e = fg(panel(row, 2, size))
    (a0, a1), (b0, b1) = runs(e.any(0))
    assert abs((a1 - a0) - (b1 - b0)) <= 1
    assert abs((a0 + b1) / 2 - size / 2) <= 1, "still centred"


def test_explode_leaves_a_single_part_where_it_is():
    v, f = box((-0.5, -0.2, -0.3), (0.9, 0.4, 0.2))
    s = soup((v, f), colour=(90, 90, 200))
    plain = render(s, 48)
    assert (fg(render(s, 48, explode=2.0)) != fg(plain)).sum() <= 2


# ----------------------------------------------------------------------------- the command


def run(*args):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("GIMDIFF_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "gimdiff_cli", "render", *map(str, args)],
                          check=False, capture_output=True, text=True, env=env, timeout=120)


def read_png(path):
    with Image.open(path) as im:
        assert im.format == "PNG" and im.mode == "RGB"
        return np.asarray(im)


@pytest.mark.skipif(not BOX_TEXTURED.is_file(), reason="shared meshes absent")
def test_render_a_mesh_file(tmp_path):
    from gimdiff_cli.convert.load import load_mesh

    out = run(BOX_TEXTURED, "-o", tmp_path / "box.png", "--size", 64, "--azimuth", 70, "--elevation", -10)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [str(tmp_path / "box.png")]
    image = read_png(tmp_path / "box.png")
    assert image.shape == (64, 2 * 64 + GAP, 3), "textured | clay"
    # Exactly the picture the library draws for that view (size, azimuth and elevation passed on).
    want = figure_row(None, soup_from_source(load_mesh(BOX_TEXTURED)), 64, azimuth=70, elevation=-10)
    np.testing.assert_array_equal(image, want)
    assert fg(panel(image, 0, 64)).sum() > 0.2 * 64 * 64


def test_render_a_gim_and_its_channels(tmp_path):
    from gimdiff_cli.gim import load_gim
    from gimdiff_cli.preview import gim_panels

    gim = load_gim(EXAMPLE)
    out = run(EXAMPLE, "-o", tmp_path / "g.png", "--size", 64, "--explode", 0.5)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [str(tmp_path / "g.png")]
    image = read_png(tmp_path / "g.png")
    assert image.shape == (64, 4 * 64 + 3 * GAP, 3), "atlas | textured | clay | exploded"
    atlas = np.asarray(Image.fromarray(gim.albedo).resize((64, 64), Image.NEAREST))
    np.testing.assert_array_equal(panel(image, 0, 64), atlas)
    for k in (1, 2, 3):
        assert fg(panel(image, k, 64)).sum() > 100, k
    assert (panel(image, 1, 64) != panel(image, 3, 64)).any(), "the three parts moved apart"

    out = run(EXAMPLE, "-o", tmp_path / "ch.png", "--channels")
    assert out.returncode == 0, out.stderr
    channels = read_png(tmp_path / "ch.png")
    h, w = gim.resolution
    assert channels.shape == (h, 3 * w + 8, 3), "albedo | positions | charts"
    np.testing.assert_array_equal(channels, gim_panels(gim))


@pytest.mark.parametrize("name, data, words", [
    ("junk.glb", bytes(range(256)) * 3, "junk.glb: cannot read as a mesh"),
    ("broken.glb", b"glTF\x02\x00\x00\x00garbage", "broken.glb: cannot read as a mesh"),
    ("junk.npz", b"\x00garbage", "junk.npz: not a readable .npz"),
])
def test_a_corrupt_input_gives_one_line_and_no_picture(tmp_path, name, data, words):
    (tmp_path / name).write_bytes(data)
    before = set(tmp_path.iterdir())
    out = run(tmp_path / name, "-o", tmp_path / "out.png", "--size", 32)
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gimdiff: error: ") and words in lines[0], out.stderr
    assert str(tmp_path / name) in lines[0], "names the file"
    assert "Traceback" not in out.stderr and out.stdout == ""
    assert set(tmp_path.iterdir()) == before, "nothing written"


def test_usage_errors(tmp_path):
    out = run(EXAMPLE, "-o", tmp_path / "g.jpg")
    assert out.returncode == 2 and "g.jpg: want a file ending in .png" in out.stderr
    out = run(tmp_path / "missing.glb", "-o", tmp_path / "g.png")
    assert out.returncode == 2 and "missing.glb" in out.stderr
    assert not any(tmp_path.iterdir())


def test_a_gims_figure_shows_its_atlas_as_the_mask_cuts_it():
    from dataclasses import replace

    from conftest import grid_gim
    from gimdiff_cli.preview import gim_figure

    gim = grid_gim(12, 12, chart_cols=2, gap=2)
    painted = replace(gim, albedo=np.full_like(gim.albedo, 200))  # a decoder's paint outside the charts too
    row = gim_figure(painted, size=24)
    atlas = row[:, :24]
    inside = np.repeat(np.repeat(gim.mask, 2, 0), 2, 1)
    assert (atlas[inside] == 200).all() and (atlas[~inside] == 0).all()
    empty = replace(painted, mask=np.zeros_like(gim.mask), chart=np.full_like(gim.chart, -1))
    assert (gim_figure(empty, size=24) == 0).all(), "no surface: the atlas alone, all background"
