"""The Python API (gimdiff_cli/api.py, docs/api.md) with the embedded default model (ONNX backend)."""

from __future__ import annotations

import importlib
import os
import re
import subprocess
import sys

import numpy as np
import pytest

import gimdiff_cli
from conftest import REPO, grid_gim
from gimdiff_cli.errors import InputError

EXAMPLE = REPO / "examples" / "mushroom.npz"
DEFAULT = REPO / "gimdiff_cli" / "assets" / "default_model" / "onnx" / "gimdiff_bundle.json"
needs_model = pytest.mark.skipif(not DEFAULT.is_file(), reason="the embedded default model is not shipped here")
HEAVY = ("torch", "onnxruntime", "diffusers", "transformers", "trimesh", "scipy")


@pytest.fixture(scope="module")
def model():
    return gimdiff_cli.open_model()


def same_gim(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in ((a.xyz, b.xyz), (a.mask, b.mask), (a.albedo, b.albedo),
                                                 (a.chart, b.chart)))


def test_import_and_the_api_names_load_nothing_heavy():
    code = ("import sys, gimdiff_cli\n"
            "before = sorted(m for m in %r if m in sys.modules)\n"
            "from gimdiff_cli import open_model, MeshOptions, Sample, Prompt, extract, export, convert_mesh\n"
            "print(before, sorted(m for m in %r if m in sys.modules))\n") % (HEAVY, HEAVY)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["[]", "[]"]
    with pytest.raises(AttributeError, match="no attribute 'nonesuch'"):
        gimdiff_cli.nonesuch  # noqa: B018
    importlib.import_module("gimdiff_cli.convert.pipeline")  # the subpackage must not hide the API's function

    assert callable(gimdiff_cli.convert_mesh) and "open_model" in dir(gimdiff_cli)


def test_mesh_options_have_the_defaults_of_the_commands():
    from gimdiff_cli.cli.extract import extract
    from gimdiff_cli.mesh.triangulate import DEFAULT_DIAGONAL, DEFAULT_MAX_EDGE_RATIO, DIAGONALS

    options = gimdiff_cli.MeshOptions()
    flags = extract.make_context("extract", ["m.npz", "-o", "m.glb"]).params  # what a bare command line gives
    for name in ("merge_parts", "stitch", "crease_angle", "max_faces", "max_edge_ratio", "diagonal"):
        assert getattr(options, name) == flags[name], name
    assert options.max_edge_ratio == DEFAULT_MAX_EDGE_RATIO and options.diagonal == DEFAULT_DIAGONAL
    choices = next(p for p in extract.params if p.name == "diagonal").type.choices
    assert tuple(choices) == DIAGONALS
    assert options.smooth is None and options.extract_kwargs()["smooth"] == flags["smooth"] == 0
    assert options.extract_kwargs(default_smooth=2)["smooth"] == 2
    from gimdiff_cli.mesh.smooth import DEFAULT_RADIUS

    assert gimdiff_cli.api.DEFAULT_SMOOTH_RADIUS == DEFAULT_RADIUS
    assert options.smooth_radius is None and options.extract_kwargs()["smooth_radius"] == flags["smooth_radius"] \
        == DEFAULT_RADIUS
    assert options.extract_kwargs(default_smooth_radius=5)["smooth_radius"] == 5
    assert gimdiff_cli.api.model_smoothing({"smooth": 3, "smooth_radius": 4}) == {"smooth": 3, "smooth_radius": 4}
    assert gimdiff_cli.api.model_smoothing({}) == {"smooth": 0, "smooth_radius": DEFAULT_RADIUS}
    assert gimdiff_cli.MeshOptions(crease_angle=180).extract_kwargs()["crease_angle"] is None


def test_extract_export_and_convert_without_a_model(tmp_path):
    from convert_meshes import cube_six_islands, save

    assert len(gimdiff_cli.extract(EXAMPLE).parts) == 3, "a path, as `gimdiff extract` takes it"
    bands = grid_gim(16, 24, chart_cols=3, gap=1)
    mesh = gimdiff_cli.extract(bands)
    assert len(mesh.parts) == 3 and len(gimdiff_cli.extract(bands, merge_parts=True).parts) == 1
    assert [p.name for p in gimdiff_cli.export(mesh, tmp_path / "m.obj")] == ["m.mtl", "m.png", "m.obj"]
    with pytest.raises(InputError, match=r"m\.stl: want a file ending in \.glb or \.obj"):
        gimdiff_cli.export(mesh, tmp_path / "m.stl")
    empty = gimdiff_cli.extract(grid_gim(1, 1))  # one pixel: no 2x2 block, no face
    assert empty.parts == []
    with pytest.raises(gimdiff_cli.NoSurface, match="e.glb: no surface"):
        gimdiff_cli.export(empty, tmp_path / "e.glb")
    assert not (tmp_path / "e.glb").exists()

    src = save(cube_six_islands(), tmp_path / "cube.glb")
    result = gimdiff_cli.convert_mesh(src, resolution=96, measure=True)
    assert result.gim.resolution == (96, 96) and result.report["charts"] == 6
    assert result.report["chamfer_pct"] < 0.01 and abs(result.report["area_ratio"] - 1) < 0.01


@needs_model
def test_a_prompt_in_a_batch_comes_out_as_it_does_alone(model):
    alone = model.generate("a red mug", seed=2, steps=4)
    batch = model.generate_batch(["a wooden chair", gimdiff_cli.Prompt("a red mug", seed=2), "a desk lamp"],
                                 steps=4, batch_size=2)
    assert [s.prompt.text for s in batch] == ["a wooden chair", "a red mug", "a desk lamp"]
    assert [s.prompt.seed for s in batch] == [0, 2, 0] and all(s.index == 0 for s in batch)
    # Bit for bit: each prompt's text is encoded alone, its noise drawn from its own seed, and
    # onnxruntime's CPU kernels compute every row of a batch the same whatever the batch size.
    assert same_gim(batch[1].gim, alone.gim) and batch[1].gim.meta == alone.gim.meta
    assert not same_gim(batch[0].gim, batch[2].gim)
    assert batch[0].timings is not batch[2].timings, "two sampler batches, each with its timings"


@needs_model
def test_samples_mesh_save_and_picture_themselves(model, tmp_path):
    seen = []
    mug = model.generate("a red mug", seed=1, steps=3, progress=lambda i, n: seen.append((i, n)))
    assert seen == [(1, 3), (2, 3), (3, 3)]
    assert mug.gim.meta["prompt"] == "a red mug" and mug.gim.meta["steps"] == 3
    mesh = mug.mesh()
    assert mug.mesh() is mesh and mug.mesh(gimdiff_cli.MeshOptions()) is mesh, "kept for the same options"
    assert len(mug.mesh(merge_parts=True).parts) == 1 < len(mesh.parts)
    assert mug.default_smooth == model.defaults.get("smooth", 0)
    assert mug.default_smooth_radius == model.defaults.get("smooth_radius", gimdiff_cli.api.DEFAULT_SMOOTH_RADIUS)
    paths = mug.save(tmp_path / "mug.glb") + [mug.save_gim(tmp_path / "mug.npz"), mug.preview(tmp_path / "mug.png")]
    assert [p.name for p in paths] == ["mug.glb", "mug.npz", "mug.png"]
    assert same_gim(gimdiff_cli.load_gim(tmp_path / "mug.npz"), mug.gim)
    two = model.generate_batch(["a red mug"], seed=1, num_samples=2, steps=3)
    assert [s.index for s in two] == [0, 1] and not same_gim(two[0].gim, two[1].gim)


def test_the_example_in_docs_api_md_runs_as_written(tmp_path, monkeypatch):
    if not DEFAULT.is_file():
        pytest.skip("the embedded default model is not shipped here")
    text = (REPO / "docs" / "api.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "docs/api.md", "exec"), {"__name__": "docs_api_example"})
    written = sorted(p.name for p in tmp_path.iterdir())
    assert written == ["chair.mtl", "chair.obj", "chair.png", "mug.glb", "mug.npz", "mug.png", "mug_unstitched.glb"]
    assert (tmp_path / "chair.obj").read_text().count("\no ") == 1, "merge_parts reached the mesh"
