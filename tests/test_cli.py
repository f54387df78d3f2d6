import json
import os
import subprocess
import sys

import pytest

from conftest import REPO, SHARED_MESHES, grid_gim
from gimdiff_cli.cli import COMMANDS
from gimdiff_cli.gim import save_gim

EXAMPLE = REPO / "examples" / "mushroom.npz"
HEAVY = ("torch", "onnxruntime", "diffusers", "transformers", "trimesh", "scipy")


def run(*args, cwd=None):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("GIMDIFF_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "gimdiff_cli", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, env=env, timeout=120)


def test_help_and_version_import_nothing_heavy():
    code = (
        "import sys\n"
        "from gimdiff_cli.cli import main\n"
        "for argv in (['--help'], ['--version'], *([c, '--help'] for c in %r)):\n"
        "    try:\n"
        "        main(argv)\n"
        "    except SystemExit as e:\n"
        "        assert e.code == 0, (argv, e.code)\n"
        "print(sorted(m for m in %r if m in sys.modules))\n"
    ) % (sorted(COMMANDS), HEAVY)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout[-500:]


def test_module_entry_point_and_version():
    out = run("--version")
    assert out.returncode == 0 and "gimdiff, version" in out.stdout
    out = run("--help")
    for name in COMMANDS:
        assert name in out.stdout


def test_extract_writes_the_mesh_and_prints_only_paths(tmp_path):
    out = run("extract", EXAMPLE, "-o", tmp_path / "m.glb")
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [str(tmp_path / "m.glb")]
    assert "3 parts" in out.stderr
    out = run("extract", EXAMPLE, "-o", tmp_path / "m.obj", "--merge-parts")
    assert out.returncode == 0, out.stderr
    assert [os.path.basename(l) for l in out.stdout.splitlines()] == ["m.mtl", "m.png", "m.obj"]
    assert (tmp_path / "m.obj").read_text().count("\no ") == 1


@pytest.mark.parametrize("make, args, words", [
    (None, ["extract", "{tmp}/missing.npz", "-o", "{tmp}/o.glb"], "missing.npz: no such file"),
    ("junk", ["extract", "{tmp}/junk.npz", "-o", "{tmp}/o.glb"], "junk.npz: not a readable .npz"),
    ("empty", ["extract", "{tmp}/empty.npz", "-o", "{tmp}/o.glb"], "empty.npz: no surface"),
    ("junk", ["info", "{tmp}/junk.npz"], "junk.npz: not a readable .npz"),
    ("junkmesh", ["info", "{tmp}/junk.glb"], "junk.glb: cannot read as a mesh"),
    ("junk", ["extract", EXAMPLE, "-o", "{tmp}/junk.npz/o.glb"], "junk.npz: is a file, not a folder to write into"),
    ("junk", ["extract", EXAMPLE, "-o", "{tmp}/junk.npz/deeper/o.glb"], "junk.npz: is a file, not a folder to write into"),
])
def test_bad_input_gives_one_line_and_no_output(tmp_path, make, args, words):
    if make == "junk":
        (tmp_path / "junk.npz").write_bytes(b"\x00garbage")
    elif make == "junkmesh":
        (tmp_path / "junk.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage")
    elif make == "empty":
        save_gim(grid_gim(1, 1), tmp_path / "empty.npz")
    before = set(tmp_path.iterdir())
    out = run(*[str(a).format(tmp=tmp_path) for a in args])
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gimdiff: error: ") and words in lines[0], out.stderr
    assert "Traceback" not in out.stderr and out.stdout == ""
    assert set(tmp_path.iterdir()) == before, "nothing written"


def test_bad_output_suffix_is_a_usage_error(tmp_path):
    out = run("extract", EXAMPLE, "-o", tmp_path / "m.stl")
    assert out.returncode == 2 and "m.stl: want a file ending in .glb or .obj" in out.stderr
    assert not (tmp_path / "m.stl").exists()


def test_info_on_a_gim_and_on_meshes(tmp_path):
    out = run("info", EXAMPLE, "--json")
    assert out.returncode == 0, out.stderr
    facts = json.loads(out.stdout)
    assert facts["kind"] == "geometry image" and facts["charts"] == 3 and facts["resolution"] == "256x256"
    assert facts["valid_pixels"] > 0 and len(facts["bbox_min"]) == 3
    run("extract", EXAMPLE, "-o", tmp_path / "m.glb")
    facts = json.loads(run("info", tmp_path / "m.glb", "--json").stdout)
    assert facts["kind"] == "mesh" and facts["parts"] == 3 and facts["textured"] is True
    text = run("info", tmp_path / "m.glb").stdout
    assert "parts: 3" in text and "textured: True" in text


@pytest.mark.skipif(not (SHARED_MESHES / "wingnut" / "wingnut.obj").exists(), reason="shared meshes absent")
def test_info_on_real_meshes():
    facts = json.loads(run("info", SHARED_MESHES / "wingnut" / "wingnut.obj", "--json").stdout)
    assert facts["faces"] == 6090 and facts["textured"] is False
    facts = json.loads(run("info", SHARED_MESHES / "CesiumMilkTruck.glb", "--json").stdout)
    assert facts["parts"] == 5 and facts["textured"] is True


def test_convert_one_mesh_with_preview_and_report(tmp_path):
    from convert_meshes import cube_six_islands, save

    src = save(cube_six_islands(), tmp_path / "cube.glb")
    out = run("convert", src, "-o", tmp_path / "cube.npz", "--resolution", "96", "--preview",
              tmp_path / "cube.png", "--report")
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [str(tmp_path / "cube.npz"), str(tmp_path / "cube.png")]
    assert "6 charts" in out.stderr and "Chamfer" in out.stderr
    facts = json.loads(run("info", tmp_path / "cube.npz", "--json").stdout)
    assert facts["charts"] == 6 and facts["meta"]["convert"]["hand_uv_fraction"] == 1.0
    from PIL import Image

    assert Image.open(tmp_path / "cube.png").size == (3 * 384 + 2 * 6, 384), "atlas | textured | clay"
    # The GIM extracts back into a six-part mesh.
    assert run("extract", tmp_path / "cube.npz", "-o", tmp_path / "back.glb").returncode == 0
    assert json.loads(run("info", tmp_path / "back.glb", "--json").stdout)["parts"] == 6


def test_convert_bad_input_and_usage(tmp_path):
    (tmp_path / "bad.glb").write_bytes(b"glTF broken")
    out = run("convert", tmp_path / "bad.glb", "-o", tmp_path / "o.npz")
    assert out.returncode == 1 and "bad.glb: cannot read as a mesh" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "o.npz").exists()
    out = run("convert", tmp_path / "bad.glb", "-o", tmp_path / "o.glb")
    assert out.returncode == 2 and "want a file ending in .npz" in out.stderr
    out = run("convert", tmp_path, "-o", tmp_path / "out", "--shard", "3/2")
    assert out.returncode == 2 and "want 0 <= I < N" in out.stderr
    (tmp_path / "zero.obj").write_bytes(b"")
    out = run("convert", tmp_path / "zero.obj", "-o", tmp_path / "o.npz")
    assert out.returncode == 1 and out.stderr.strip() == f"gimdiff: error: {tmp_path / 'zero.obj'}: is empty (0 bytes)"
    (tmp_path / "chair.fbx").write_bytes(b"Kaydara FBX Binary  \x00")  # a format neither reader takes
    out = run("convert", tmp_path / "chair.fbx", "-o", tmp_path / "o.npz")
    assert out.returncode == 1 and out.stderr.strip() == (
        f"gimdiff: error: {tmp_path / 'chair.fbx'}: .fbx is not a mesh format gimdiff reads "
        "(it reads .glb, .gltf, .obj, .ply, .stl, .off; export it as glTF first)")
    assert not (tmp_path / "o.npz").exists()
    (tmp_path / "none").mkdir()
    out = run("convert", tmp_path / "none", "-o", tmp_path / "out")
    assert out.returncode == 0 and f"warning: no mesh files (.glb, .gltf, .obj, .ply, .stl, .off) under {tmp_path / 'none'}" in out.stderr


def test_smooth_and_jump_guard_options_reach_the_extractor(tmp_path, monkeypatch):
    from click.testing import CliRunner

    import gimdiff_cli.mesh as mesh
    from gimdiff_cli.cli import main
    from gimdiff_cli.mesh.triangulate import DEFAULT_MAX_EDGE_RATIO

    seen, real = [], mesh.extract_mesh
    monkeypatch.setattr(mesh, "extract_mesh", lambda gim, **kw: seen.append(kw) or real(gim, **kw))
    runner = CliRunner()
    plain = runner.invoke(main, ["extract", str(EXAMPLE), "-o", str(tmp_path / "a.glb")])
    assert plain.exit_code == 0, plain.output
    smooth = runner.invoke(main, ["extract", str(EXAMPLE), "-o", str(tmp_path / "b.glb"),
                                  "--smooth", "2", "--smooth-radius", "3", "--max-edge-ratio", "0", "--diagonal", "shorter"])
    assert smooth.exit_code == 0, smooth.output
    assert [(kw["smooth"], kw["smooth_radius"], kw["max_edge_ratio"], kw["diagonal"]) for kw in seen] == \
        [(0, 2, DEFAULT_MAX_EDGE_RATIO, "crease"), (2, 3, 0.0, "shorter")]
    assert (tmp_path / "a.glb").read_bytes() != (tmp_path / "b.glb").read_bytes(), "smoothing moved vertices"
    assert runner.invoke(main, ["extract", str(EXAMPLE), "-o", str(tmp_path / "c.glb"), "--smooth", "-1"]).exit_code == 2
    assert runner.invoke(main, ["extract", str(EXAMPLE), "-o", str(tmp_path / "c.glb"), "--smooth-radius", "0"]).exit_code == 2
    bad = runner.invoke(main, ["extract", str(EXAMPLE), "-o", str(tmp_path / "d.glb"), "--diagonal", "diagonal"])
    assert bad.exit_code == 2 and "'diagonal' is not one of" in bad.output and not (tmp_path / "d.glb").exists()


def test_generate_takes_smoothing_from_the_bundle_unless_given(tmp_path, monkeypatch):
    from click.testing import CliRunner

    import gimdiff_cli.mesh as mesh
    import gimdiff_cli.runtime as runtime
    from gimdiff_cli.cli import main

    if not (REPO / "gimdiff_cli" / "assets" / "default_model" / "onnx" / "gimdiff_bundle.json").is_file():
        pytest.skip("the embedded default model is not shipped in this checkout")
    seen, real_extract, real_open = [], mesh.extract_mesh, runtime.open_backend

    def open_with_smooth(*args, **kwargs):  # a bundle whose defaults ask for smoothing
        engine = real_open(*args, **kwargs)
        defaults = {**engine.settings.get("defaults", {}), "smooth": 3, "smooth_radius": 5}
        engine.settings = {**engine.settings, "defaults": defaults}
        return engine

    monkeypatch.setattr(mesh, "extract_mesh",
                        lambda gim, **kw: seen.append((kw["smooth"], kw["smooth_radius"])) or real_extract(gim, **kw))
    monkeypatch.setattr(runtime, "open_backend", open_with_smooth)
    monkeypatch.delenv("GIMDIFF_MODEL", raising=False)
    runner = CliRunner()
    for extra in ([], ["--smooth", "0"], ["--smooth", "1", "--smooth-radius", "3"]):
        out = runner.invoke(main, ["generate", "a red mug", "-o", str(tmp_path / "m.glb"), "--steps", "2", *extra])
        assert out.exit_code == 0, out.output
    assert seen == [(3, 5), (0, 5), (1, 3)]


def test_generate_takes_a_guidance_interval(tmp_path, monkeypatch):
    from click.testing import CliRunner

    from gimdiff_cli.cli import main
    from gimdiff_cli.gim import load_gim

    if not (REPO / "gimdiff_cli" / "assets" / "default_model" / "onnx" / "gimdiff_bundle.json").is_file():
        pytest.skip("the embedded default model is not shipped in this checkout")
    monkeypatch.delenv("GIMDIFF_MODEL", raising=False)
    runner = CliRunner()
    out = runner.invoke(main, ["generate", "a red mug", "-o", str(tmp_path / "m.glb"), "--steps", "2",
                               "--guidance-interval", "0.5,inf", "--save-gim", str(tmp_path / "m.npz")])
    assert out.exit_code == 0, out.output
    assert load_gim(tmp_path / "m.npz").meta["guidance_interval"] == [0.5, None]
    for bad, why in (("3", "want LOW,HIGH"), ("2,1", "want 0 <= low < high")):
        out = runner.invoke(main, ["generate", "a red mug", "-o", str(tmp_path / "b.glb"), "--guidance-interval", bad])
        assert out.exit_code == 2 and why in out.output and not (tmp_path / "b.glb").exists(), out.output
