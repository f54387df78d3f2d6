import numpy as np
import pytest
import trimesh
from PIL import Image

from conftest import SHARED_MESHES
from convert_meshes import cube_six_islands, grid_sheet, helix_strip, quad, save, textured
from gimdiff_cli.convert.pipeline import Rejected, convert_mesh
from gimdiff_cli.convert.quality import conversion_quality
from gimdiff_cli.errors import InputError
from gimdiff_cli.mesh import extract_mesh
from gimdiff_cli.mesh.normals import face_normals


def test_cube_with_six_islands_gives_six_charts_facing_out(tmp_path):
    path = save(cube_six_islands(), tmp_path / "cube.glb")
    res = convert_mesh(path, resolution=128)
    assert res.report["charts"] == 6 and res.report["charts_mirrored"] == 0
    assert res.report["hand_uv_fraction"] == 1.0
    gim = res.gim
    assert len(gim.chart_ids) == 6
    mesh = extract_mesh(gim)
    assert len(mesh.parts) == 6
    for part in mesh.parts:
        fn = face_normals(part.vertices, part.faces)
        centre = part.vertices.mean(0)
        # Ring pixels snapped onto a chart corner can make zero-area faces; none points inwards.
        assert np.all(fn @ centre >= 0) and np.mean(fn @ centre > 0) > 0.95, "faces point away from the centre"
    # Red texture, white factor: the albedo is the texture's colour.
    assert np.abs(gim.albedo[gim.mask].astype(int) - [200, 40, 40]).max() <= 1
    q = conversion_quality(path, gim, samples=20000)
    assert q["chamfer_pct"] < 0.05 and 0.98 < q["area_ratio"] < 1.02, q


@pytest.mark.parametrize("n, resolution", [(8, 32), (64, 32), (200, 64)])
def test_chart_finer_than_the_pixels_keeps_its_whole_area(tmp_path, n, resolution):
    # A flat unit square cut into n x n quads: at n = 64 and 200 most border triangles hold no
    # pixel centre. The boundary ring must still sample the true border (it did not: 0.938 and
    # 0.970 area), so the extracted sheet is the square again, whatever the tessellation.
    v, f, uv = grid_sheet(n)
    path = save(textured(v, f, uv, color=[200, 40, 40, 255]), tmp_path / f"sheet{n}.glb")
    res = convert_mesh(path, resolution=resolution)
    q = conversion_quality(path, res.gim, samples=5000)
    assert abs(q["area_ratio"] - 1) < 1e-4 and q["chamfer_pct"] < 1e-4, q


def test_mirrored_island_is_flipped(tmp_path):
    for mirrored in (False, True):
        res = convert_mesh(save(quad(uv_mirrored=mirrored), tmp_path / f"q{mirrored}.glb"), resolution=64)
        assert res.report["charts_mirrored"] == int(mirrored)
        (part,) = extract_mesh(res.gim).parts
        n = face_normals(part.vertices, part.faces)
        # The quad faces +Z in its file; after normalisation to the unit box it still does (ring
        # pixels snapped onto a corner may add zero-area faces, never a flipped one).
        assert np.all(n[:, 2] >= 0) and np.mean(n[:, 2] > 0) > 0.95, mirrored


def test_overlapping_islands_are_laid_out_injectively(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(quad(), node_name="a", geom_name="a")
    scene.add_geometry(quad(offset=(0, 0, 2.0)), node_name="b", geom_name="b")  # same UVs, other place
    res = convert_mesh(save(scene, tmp_path / "stack.glb"), resolution=128)
    assert res.report["charts"] == 2
    gim = res.gim
    counts = np.bincount(gim.chart[gim.mask])
    assert len(counts) == 2 and abs(counts[0] - counts[1]) <= 0.05 * counts.max(), "both islands kept, equal area"
    z = gim.xyz[gim.mask][:, 2]
    assert z.min() < -0.4 and z.max() > 0.4, "each island keeps its own positions"


def test_self_overlapping_island_is_unwrapped_again(tmp_path):
    res = convert_mesh(save(helix_strip(), tmp_path / "helix.glb"), resolution=128)
    assert res.report["charts_reunwrapped"] == 1
    assert res.report["hand_uv_fraction"] == 0.0, "the whole strip now has xatlas UVs"
    q = conversion_quality(tmp_path / "helix.glb", res.gim, samples=20000)
    assert q["chamfer_pct"] < 0.2, q
    # --min-manual-uv is judged on the UVs the GIM uses: all hand-made before, none after re-unwrapping
    with pytest.raises(Rejected, match="once 1 self-overlapping charts were unwrapped again"):
        convert_mesh(tmp_path / "helix.glb", resolution=128, min_manual_uv=0.5)


def test_mesh_without_uvs_goes_through_xatlas_and_the_filter(tmp_path):
    path = save(trimesh.creation.icosphere(subdivisions=2), tmp_path / "ball.ply")
    res = convert_mesh(path, resolution=128)
    assert res.report["hand_uv_fraction"] == 0.0
    assert res.report["charts_xatlas"] == res.report["charts"] > 0
    q = conversion_quality(path, res.gim, samples=20000)
    assert q["chamfer_pct"] < 0.2, q
    with pytest.raises(Rejected, match="below --min-manual-uv 80%"):
        convert_mesh(path, resolution=64, min_manual_uv=0.8)


def test_albedo_sources_texture_factor_vertex_colours_and_flat(tmp_path):
    left_right = np.zeros((8, 8, 3), np.uint8)
    left_right[:, :4] = [255, 0, 0]
    left_right[:, 4:] = [0, 0, 255]
    res = convert_mesh(save(quad(image=Image.fromarray(left_right)), tmp_path / "t.glb"), resolution=64)
    gim = res.gim
    x = gim.xyz[..., 0]
    left, right = gim.mask & (x < -0.2), gim.mask & (x > 0.2)
    assert np.all(gim.albedo[left][:, 0] > 200) and np.all(gim.albedo[right][:, 2] > 200)
    # Flat colour from the factor (linear 0.5 -> sRGB 188).
    res = convert_mesh(save(quad(color=[128, 255, 255, 255]), tmp_path / "f.glb"), resolution=32)
    assert np.abs(res.gim.albedo[res.gim.mask].astype(int) - [188, 255, 255]).max() <= 2
    # Vertex colours on a mesh without UVs.
    m = trimesh.creation.box()
    m.visual.vertex_colors = np.tile([10, 220, 30, 255], (len(m.vertices), 1))
    res = convert_mesh(save(m, tmp_path / "vc.ply"), resolution=64)
    assert np.abs(res.gim.albedo[res.gim.mask].astype(int) - [10, 220, 30]).max() <= 2


def test_missing_texture_warns_and_uses_the_flat_colour(tmp_path):
    v, f, uv = grid_sheet(2)
    obj = tmp_path / "m.obj"
    lines = ["mtllib m.mtl", "usemtl mat"] + [f"v {a} {b} {c}" for a, b, c in v] + [f"vt {a} {b}" for a, b in uv]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in f]
    obj.write_text("\n".join(lines) + "\n")
    (tmp_path / "m.mtl").write_text("newmtl mat\nKd 1 1 1\nmap_Kd gone.png\n")
    res = convert_mesh(obj, resolution=32)
    assert any("gone.png" in w and "missing" in w for w in res.report["warnings"])
    assert res.gim.valid_pixels > 0


@pytest.mark.parametrize("content, words", [
    (b"garbage that is no mesh", "cannot read as a mesh"),
    (b"ply\nformat ascii 1.0\nelement vertex 0\nelement face 0\nend_header\n", "no triangle faces"),
])
def test_bad_files_give_one_reason(tmp_path, content, words):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(InputError, match=words):
        convert_mesh(path, resolution=32)


def test_non_finite_vertices_and_degenerate_faces(tmp_path):
    v, f, uv = grid_sheet(3)
    bad = v.copy()
    bad[5] = [np.nan, 0, 0]
    path = save(textured(bad, f, uv), tmp_path / "nan.glb")
    with pytest.raises(InputError, match="non-finite"):
        convert_mesh(path, resolution=32)
    # Degenerate faces (3D area 0) are dropped and counted; zero-area UV faces go to xatlas.
    f2 = np.concatenate([f, [[0, 0, 1]]])
    uv2 = uv.copy()
    uv2[[0, 1, 4]] = uv2[0]  # collapse the UVs of a face's corners: zero UV area
    res = convert_mesh(save(textured(v, f2, uv2), tmp_path / "degenerate.glb"), resolution=64)
    assert res.report["degenerate_faces"] == 1
    assert res.report["charts_xatlas"] >= 1 and res.report["hand_uv_fraction"] < 1


SMALL_REAL = ["BoxTextured.glb", "Avocado.glb", "Fox.glb", "kenney-building-small-a.glb", "spot/spot.obj"]


@pytest.mark.skipif(not SHARED_MESHES.is_dir(), reason="shared meshes absent")
@pytest.mark.parametrize("name", SMALL_REAL)
def test_real_meshes_convert_faithfully(name):
    path = SHARED_MESHES / name
    res = convert_mesh(path, resolution=256)
    q = conversion_quality(path, res.gim, samples=20000)
    assert res.gim.valid_pixels > 1000
    assert q["chamfer_pct"] < 0.5, q
    assert 0.95 < q["area_ratio"] < 1.05, q


@pytest.mark.parametrize("gap", [2, 4, 6])
def test_chart_gap_keeps_charts_that_many_pixels_apart(tmp_path, gap):
    """--chart-gap: no two charts come closer than `gap` empty pixels along a row or column
    (Chebyshev distance > gap between any two pixels of different charts)."""
    from scipy import ndimage

    path = save(cube_six_islands(), tmp_path / "cube.glb")
    gim = convert_mesh(path, resolution=64, gap=gap).gim
    assert len(gim.chart_ids) == 6
    for c in gim.chart_ids:
        grown = ndimage.binary_dilation(gim.chart == c, np.ones((2 * gap + 1, 2 * gap + 1), bool))
        others = (gim.chart >= 0) & (gim.chart != c)
        assert not (grown & others).any(), f"chart {c} lies within {gap} px of another"
    with pytest.raises(InputError, match="chart gap 0"):
        convert_mesh(path, resolution=64, gap=0)
