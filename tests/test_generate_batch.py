"""`gimdiff generate --prompts FILE -o OUTDIR` as a user runs it, with the embedded default model
(ONNX backend, its default settings but 4 sampling steps)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import REPO
from gimdiff_cli.cli import main
from gimdiff_cli.gim import load_gim

pytestmark = pytest.mark.skipif(
    not (REPO / "gimdiff_cli" / "assets" / "default_model" / "onnx" / "gimdiff_bundle.json").is_file(),
    reason="the embedded default model is not shipped in this checkout")

STEPS = ("--steps", "4")


@pytest.fixture(autouse=True)
def _default_model(monkeypatch):
    monkeypatch.delenv("GIMDIFF_MODEL", raising=False)


def gimdiff(*args):
    """Run the command line in-process -> click's Result (stdout and stderr apart)."""
    return CliRunner().invoke(main, [str(a) for a in args])


def manifest(outdir: Path) -> list[dict]:
    return [json.loads(line) for line in (outdir / "manifest.jsonl").read_text().splitlines()]


def leftovers(folder: Path) -> list[str]:
    """Temporary files of the atomic writers (.NAME.PID-XXXX.tmp)."""
    return sorted(p.name for p in folder.rglob(".*.tmp"))


def gim_arrays(path: Path) -> tuple[np.ndarray, ...]:
    gim = load_gim(path)
    return gim.xyz, gim.mask, gim.albedo, gim.chart


def test_a_text_file_makes_one_mesh_per_prompt_and_a_rerun_skips_them(tmp_path):
    prompts = tmp_path / "prompts.txt"
    prompts.write_text("# three objects\na red mug\n\n  a wooden chair  \na red mug\n")
    out = tmp_path / "out"
    run = gimdiff("generate", "--prompts", prompts, "-o", out, *STEPS, "--batch-size", "3")
    assert run.exit_code == 0, run.output
    names = ["a_red_mug", "a_wooden_chair", "a_red_mug_2"]
    assert run.stdout.splitlines() == [str(out / f"{n}.glb") for n in names] + [str(out / "manifest.jsonl")]
    assert "gimdiff: generating" in run.stderr and "3 generated, 0 failed, 0 already done" in run.stderr
    rows = manifest(out)
    # A repeated prompt gets the next seed, so it makes another object.
    assert [(r["name"], r["prompt"], r["seed"], r["status"], r["file"]) for r in rows] == [
        ("a_red_mug", "a red mug", 0, "ok", "a_red_mug.glb"), ("a_wooden_chair", "a wooden chair", 0, "ok",
                                                               "a_wooden_chair.glb"),
        ("a_red_mug_2", "a red mug", 1, "ok", "a_red_mug_2.glb")]
    assert all(r["seconds"] > 0 and "error" not in r for r in rows)
    assert all((out / f"{n}.glb").read_bytes()[:4] == b"glTF" for n in names)
    assert (out / "a_red_mug.glb").read_bytes() != (out / "a_red_mug_2.glb").read_bytes()
    # Batched equals one at a time: the chair, sampled beside two mugs, against the chair alone.
    alone = gimdiff("generate", "a wooden chair", "-o", tmp_path / "chair.glb", *STEPS)
    assert alone.exit_code == 0, alone.output
    assert (tmp_path / "chair.glb").read_bytes() == (out / "a_wooden_chair.glb").read_bytes()

    stamps = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    again = gimdiff("generate", "--prompts", prompts, "-o", out, *STEPS)
    assert again.exit_code == 0, again.output
    assert "3 prompts, 3 already done" in again.stderr and "onnxruntime" not in again.stderr, "no model opened"
    assert again.stdout.splitlines() == [str(out / "manifest.jsonl")]
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == stamps and len(manifest(out)) == 3


def test_jsonl_seeds_negatives_names_obj_previews_and_gims(tmp_path):
    prompts = tmp_path / "prompts.jsonl"
    rows = [{"prompt": "a red mug", "seed": 5, "name": "mug"}, {"prompt": "a tall tree", "negative": "blurry"},
            {"prompt": "a red mug", "seed": 5}]
    prompts.write_text("\n".join(json.dumps(r) for r in rows) + "\n\n")
    out = tmp_path / "out"
    run = gimdiff("generate", "--prompts", prompts, "-o", out, *STEPS, "--format", "obj", "--preview", "--save-gim",
                  "--seed", "3")
    assert run.exit_code == 0, run.output
    got = manifest(out)
    assert [(r["name"], r["seed"], r["negative"]) for r in got] == [("mug", 5, ""), ("a_tall_tree", 3, "blurry"),
                                                                    ("a_red_mug", 5, "")]
    assert [(r["file"], r["gim"], r["preview"]) for r in got] == [
        (f"{n}.obj", f"{n}.npz", f"{n}.preview.png") for n in ("mug", "a_tall_tree", "a_red_mug")]
    for n in ("mug", "a_tall_tree", "a_red_mug"):  # the OBJ's texture keeps NAME.png; the picture moves aside
        assert {p.name for p in out.glob(f"{n}.*")} == {f"{n}{s}" for s in (".obj", ".mtl", ".png", ".npz",
                                                                             ".preview.png")}
    from PIL import Image

    assert Image.open(out / "mug.preview.png").size[0] > Image.open(out / "mug.preview.png").size[1], "a figure row"
    tree = load_gim(out / "a_tall_tree.npz")
    assert tree.meta["negative"] == "blurry" and tree.meta["seed"] == 3 and tree.meta["steps"] == 4
    # The same prompt and seed twice in one sampler batch: the same object both times ...
    for a, b in zip(gim_arrays(out / "mug.npz"), gim_arrays(out / "a_red_mug.npz")):
        np.testing.assert_array_equal(a, b)
    # ... and the one a single run makes.
    alone = gimdiff("generate", "a red mug", "--seed", "5", "-o", tmp_path / "one.glb", "--save-gim", "--preview",
                    *STEPS)
    assert alone.exit_code == 0, alone.output
    assert alone.stdout.splitlines() == [str(tmp_path / n) for n in ("one.npz", "one.png", "one.glb")], "beside -o"
    for a, b in zip(gim_arrays(out / "mug.npz"), gim_arrays(tmp_path / "one.npz")):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("where", ["writing", "sampling"])
def test_an_interrupted_run_leaves_no_partial_file_and_the_rerun_completes(tmp_path, monkeypatch, where):
    import gimdiff_cli.api as api
    import exporters.atomic as atomic

    prompts = tmp_path / "p.txt"
    prompts.write_text("a red mug\na wooden chair\na desk lamp\n")
    out = tmp_path / "out"
    calls = []

    def ctrl_c_on_second(real):
        def wrapped(*args, **kwargs):
            calls.append(1)
            if len(calls) == 2:
                raise KeyboardInterrupt
            return real(*args, **kwargs)
        return wrapped

    if where == "writing":  # Ctrl-C in the middle of writing the second mesh (its bytes are down, not synced)
        monkeypatch.setattr(atomic.os, "fsync", ctrl_c_on_second(atomic.os.fsync))
    else:  # Ctrl-C while the second sampler batch runs
        monkeypatch.setattr(api, "generate", ctrl_c_on_second(api.generate))
    run = gimdiff("generate", "--prompts", prompts, "-o", out, *STEPS, "--batch-size", "2")
    assert run.exit_code == 130 and "gimdiff: error: interrupted" in run.stderr, run.output
    finished = ["a_red_mug"] if where == "writing" else ["a_red_mug", "a_wooden_chair"]
    assert sorted(p.name for p in out.iterdir()) == sorted([f"{n}.glb" for n in finished] + ["manifest.jsonl"])
    assert leftovers(out) == [] and [r["name"] for r in manifest(out)] == finished
    monkeypatch.undo()

    again = gimdiff("generate", "--prompts", prompts, "-o", out, *STEPS, "--batch-size", "2")
    assert again.exit_code == 0, again.output
    assert f"{3 - len(finished)} generated, 0 failed, {len(finished)} already done" in again.stderr
    assert [r["name"] for r in manifest(out)] == ["a_red_mug", "a_wooden_chair", "a_desk_lamp"]
    assert leftovers(out) == [] and all((out / f"{n}.glb").is_file() for n in ("a_red_mug", "a_wooden_chair",
                                                                                 "a_desk_lamp"))


def test_a_failing_prompt_is_recorded_and_the_batch_goes_on(tmp_path, monkeypatch):
    import gimdiff_cli.api as api
    from gimdiff_cli.mesh import MeshParts

    real = api.extract

    def no_surface_for_the_void(gim, *args, **kwargs):  # as a model that decodes an empty mask would
        return MeshParts(texture=gim.albedo) if gim.meta["prompt"] == "the void" else real(gim, *args, **kwargs)

    monkeypatch.setattr(api, "extract", no_surface_for_the_void)
    prompts = tmp_path / "p.txt"
    prompts.write_text("a red mug\nthe void\na wooden chair\n")
    out = tmp_path / "out"
    run = gimdiff("generate", "--prompts", prompts, "-o", out, *STEPS, "--save-gim")
    assert run.exit_code == 1, run.output
    assert "the_void: failed: no surface survived extraction" in run.stderr
    assert "2 generated, 1 failed, 0 already done" in run.stderr
    rows = {r["name"]: r for r in manifest(out)}
    assert rows["the_void"]["status"] == "error" and rows["the_void"]["file"] is None
    assert "no surface survived" in rows["the_void"]["error"]
    assert rows["a_red_mug"]["status"] == rows["a_wooden_chair"]["status"] == "ok"
    assert (out / "the_void.npz").is_file() and not (out / "the_void.glb").exists(), "the GIM is kept (as for one)"
    # The rerun tries the failed prompt again, and only that one.
    again = gimdiff("generate", "--prompts", prompts, "-o", out, *STEPS, "--save-gim")
    assert again.exit_code == 1 and "0 generated, 1 failed, 2 already done" in again.stderr, again.output


@pytest.mark.parametrize("args, words", [
    (["a mug", "--prompts", "{p}", "-o", "{tmp}/o"], "give a PROMPT or --prompts FILE, not both"),
    (["-o", "{tmp}/o.glb"], "give a PROMPT or --prompts FILE"),
    (["--prompts", "{p}", "-o", "{tmp}/o", "--num-samples", "2"], "--num-samples takes one PROMPT"),
    (["--prompts", "{p}", "-o", "{tmp}/o", "--preview", "{tmp}/x.png"], "--preview takes no path with --prompts"),
    (["--prompts", "{p}", "-o", "{tmp}/o", "--save-gim", "{tmp}/x.npz"], "--save-gim takes no path with --prompts"),
    (["a mug", "-o", "{tmp}/o.glb", "--format", "obj"], "--format goes with --prompts"),
    (["a mug", "-o", "{tmp}/o.glb", "--batch-size", "2"], "--batch-size goes with --prompts"),
    (["a mug", "-o", "{tmp}/o.stl"], "o.stl: want a file ending in .glb or .obj"),
])
def test_usage_errors(tmp_path, args, words):
    (tmp_path / "p.txt").write_text("a red mug\n")
    run = gimdiff("generate", *[a.format(tmp=tmp_path, p=tmp_path / "p.txt") for a in args])
    assert run.exit_code == 2 and words in run.stderr, run.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.txt"], "nothing written"


@pytest.mark.parametrize("name, text, words", [
    ("p.jsonl", '{"prompt": "a mug"}\n\n{"prompt": "a chair",}\n', "p.jsonl: line 3: not valid JSON"),
    ("p.jsonl", '{"prompt": "a mug"}\n["a chair"]\n', "p.jsonl: line 2: want a JSON object, found a list"),
    ("p.jsonl", '{"prompt": ""}\n', "p.jsonl: line 1: prompt is '', want a non-empty string"),
    ("p.jsonl", '{"prompt": "a mug", "sed": 3}\n',
     "p.jsonl: line 1: unknown key 'sed' (want prompt, seed, negative, name)"),
    ("p.jsonl", '{"prompt": "a mug", "seed": "3"}\n', "p.jsonl: line 1: seed is '3', want an integer"),
    ("p.jsonl", '{"prompt": "a mug", "name": "../mug"}\n', "p.jsonl: line 1: name is '../mug', want a file stem"),
    ("p.jsonl", '{"prompt": "a mug", "name": "x"}\n{"prompt": "a cup", "name": "X"}\n',
     "p.jsonl: line 2: name 'X' is used on line 1 already"),
    ("p.txt", b"a mug\na caf\xe9\n", "p.txt: line 2 is not UTF-8 text"),
    ("p.txt", "# nothing but a comment\n\n", "p.txt: no prompts"),
])
def test_a_bad_line_is_named_before_anything_runs(tmp_path, name, text, words):
    path = tmp_path / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    run = gimdiff("generate", "--prompts", path, "-o", tmp_path / "out")
    assert run.exit_code == 1, run.output
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"gimdiff: error: {tmp_path}/{words}"), run.stderr
    assert not (tmp_path / "out").exists()


def test_names_are_slugs_made_unique():
    from gimdiff_cli.generate_batch import slugify

    assert slugify("A red mug!") == "a_red_mug" and slugify("Café au lait") == "cafe_au_lait"
    assert slugify("!!!") == "prompt" and slugify("一只红色的杯子") == "一只红色的杯子"
    long = slugify("a " * 100 + "mug")
    assert len(long) <= 60 and not long.endswith("_")
