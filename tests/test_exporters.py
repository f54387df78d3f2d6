import os
import struct

import numpy as np
import pytest
import trimesh

from conftest import REPO, grid_gim
from exporters import atomic_write_files, export_mesh
from exporters.glb import glb_bytes
from gimdiff_cli.gim import load_gim
from gimdiff_cli.mesh import extract_mesh

EXAMPLE = REPO / "examples" / "mushroom.npz"


@pytest.fixture(scope="module")
def mesh():
    return extract_mesh(grid_gim(20, 41, chart_cols=3, gap=2))


def load_scene(path):
    return trimesh.load(path, force="scene", process=False)


def test_glb_round_trip_keeps_parts_faces_uvs_and_texture(tmp_path, mesh):
    (path,) = export_mesh(mesh, tmp_path / "m.glb")
    scene = load_scene(path)
    nodes = sorted(scene.graph.nodes_geometry)
    assert nodes == [p.name for p in mesh.parts]
    for part in mesh.parts:
        _, geom_name = scene.graph[part.name]
        g = scene.geometry[geom_name]
        assert np.array_equal(np.asarray(g.vertices, np.float32), part.vertices)
        assert np.array_equal(g.faces, part.faces)
        np.testing.assert_allclose(g.visual.uv, part.uv, atol=1e-7)
        np.testing.assert_allclose(g.vertex_normals, part.normals, atol=1e-6)
        mat = g.visual.material
        assert mat.metallicFactor == 0.0 and mat.roughnessFactor == 1.0
        assert np.array_equal(np.asarray(mat.baseColorTexture.convert("RGB")), mesh.texture)


def test_glb_layout_is_sound(mesh):
    data = glb_bytes(mesh)
    magic, version, total = struct.unpack_from("<4sII", data)
    assert (magic, version, total) == (b"glTF", 2, len(data)) and total % 4 == 0
    json_len, json_type = struct.unpack_from("<I4s", data, 12)
    assert json_type == b"JSON" and json_len % 4 == 0


def test_every_glb_passes_the_khronos_validator(tmp_path, mesh, gltf_validate):
    paths = [
        export_mesh(mesh, tmp_path / "parts.glb")[0],
        export_mesh(mesh.merged(), tmp_path / "merged.glb")[0],
        export_mesh(extract_mesh(load_gim(EXAMPLE)), tmp_path / "mushroom.glb")[0],
        export_mesh(extract_mesh(grid_gim(2, 2)), tmp_path / "tiny.glb")[0],
    ]
    for report in gltf_validate(*paths):
        assert report["errors"] == 0, report
        assert report["warnings"] == 0, report


def test_obj_files_are_named_by_stem_and_do_not_collide(tmp_path, mesh):
    a = export_mesh(mesh, tmp_path / "a.obj")
    b = export_mesh(mesh.merged(), tmp_path / "b.obj")
    assert [p.name for p in a] == ["a.mtl", "a.png", "a.obj"]
    assert [p.name for p in b] == ["b.mtl", "b.png", "b.obj"]
    mtl = (tmp_path / "a.mtl").read_text()
    assert "Kd 1 1 1" in mtl and "map_Kd a.png" in mtl
    text = (tmp_path / "a.obj").read_text()
    assert text.count("\no part_") == len(mesh.parts) and text.count("\ng part_") == len(mesh.parts)
    assert "mtllib a.mtl" in text


def test_obj_round_trip_keeps_positions_uvs_and_faces(tmp_path, mesh):
    (path,) = [p for p in export_mesh(mesh, tmp_path / "m.obj") if p.suffix == ".obj"]
    lines = path.read_text().splitlines()
    v = np.array([l.split()[1:] for l in lines if l.startswith("v ")], np.float32)
    vt = np.array([l.split()[1:] for l in lines if l.startswith("vt ")], np.float32)
    f = np.array([[c.split("/")[0] for c in l.split()[1:]] for l in lines if l.startswith("f ")], np.int64) - 1
    assert np.array_equal(v, np.concatenate([p.vertices for p in mesh.parts])), "%.9g is exact for float32"
    assert np.array_equal(vt, np.concatenate([p.uv for p in mesh.parts]))
    assert np.array_equal(f, mesh.merged().parts[0].faces)
    # trimesh reads it back textured, with the same surface.
    g = trimesh.load(path, process=False, force="mesh")
    assert len(g.faces) == mesh.num_faces
    assert g.visual.kind == "texture"
    assert np.array_equal(np.asarray(g.visual.material.image.convert("RGB")), mesh.texture)


def test_unknown_suffix_and_empty_mesh_are_refused(tmp_path, mesh):
    with pytest.raises(ValueError, match="unknown mesh format"):
        export_mesh(mesh, tmp_path / "m.stl")
    with pytest.raises(ValueError, match="no parts"):
        export_mesh(extract_mesh(grid_gim(1, 1)), tmp_path / "e.glb")
    assert not any(tmp_path.iterdir())


def test_atomic_write_leaves_nothing_half_written(tmp_path, monkeypatch):
    (tmp_path / "keep.txt").write_bytes(b"old")
    calls = []

    def failing_replace(src, dst):
        calls.append(dst)
        raise OSError(28, "No space left on device", str(dst))

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError):
        atomic_write_files({tmp_path / "new.bin": b"x" * 1000, tmp_path / "keep.txt": b"new"})
    assert calls
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"], "temporary files removed"
    assert (tmp_path / "keep.txt").read_bytes() == b"old"
    monkeypatch.undo()
    (p,) = atomic_write_files({tmp_path / "new.bin": b"y"})
    assert p.read_bytes() == b"y" and (p.stat().st_mode & 0o777) == 0o666 & ~_umask()


def _umask():
    m = os.umask(0)
    os.umask(m)
    return m
