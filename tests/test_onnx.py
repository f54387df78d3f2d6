"""ONNX export and the torch-free onnxruntime backend, on tiny random SD-shaped bundles."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import REPO
from tiny_sd import write_tiny_sd
from exporters.onnx import MAX_LENGTH, clip_tokenizer, export_onnx
from gimdiff_cli.errors import InputError
from gimdiff_cli.generate import GenerateRequest, generate
from gimdiff_cli.gim import load_gim
from gimdiff_cli.models.bundle import load_bundle, read_index
from gimdiff_cli.models.init_model import init_model
from gimdiff_cli.runtime import open_backend
from gimdiff_cli.runtime.noise import initial_noise

PROMPTS = ["", "a red mushroom", "The RED Mushroom, on a wooden chair!!", "it's a tree -- isn't it?",
           "hello   world\n\tagain", "café déjà vu ñ 日本語", "<|endoftext|> special", "1234 numbers 3.14",
           "don't we'll they're I'M", " ".join(["mushroom"] * 80), "x" * 300, "tree's treeing re-re"]


def _exchange_on(bundle_path, scale=0.05):
    """Give the zero-initialised exchange layers random weights, so that the pair graph's two
    branches really talk (an export that dropped the coupling would then fail the checks)."""
    from safetensors.torch import load_file, save_file

    f = bundle_path / "pair" / "model.safetensors"
    state = load_file(str(f))
    g = torch.Generator().manual_seed(0)
    for k, v in state.items():
        if k.startswith("communication."):
            state[k] = torch.randn(v.shape, generator=g) * scale
    save_file(state, str(f))


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    root = tmp_path_factory.mktemp("onnx")
    path, _ = init_model(write_tiny_sd(root / "sd", "sd21"), root / "bundle")
    _exchange_on(path)
    lines = []
    result = export_onnx(path, root / "onnx", progress=lines.append)
    return {"root": root, "torch": path, "onnx": root / "onnx", "result": result, "lines": lines}


def test_export_writes_an_onnx_bundle_with_the_torch_settings(bundles):
    src, index = read_index(bundles["torch"]), read_index(bundles["onnx"])
    assert index["backend"] == "onnx"
    assert (index["format"], index["format_version"]) == (src["format"], src["format_version"])
    for key in ("latents", "defaults", "geometry", "source", "trained"):
        assert index[key] == src[key], key
    onnx = bundles["onnx"]
    for f in ("text_encoder/model.onnx", "pair/model.onnx", "albedo_vae/decoder.onnx", "geometry_vae/decoder.onnx",
              "tokenizer/tokenizer.json", "scheduler/scheduler_config.json"):
        assert (onnx / f).is_file(), f
    assert not list(onnx.rglob("*.data")), "tiny graphs keep their weights inside the .onnx files"
    assert json.loads((onnx / "scheduler" / "scheduler_config.json").read_text()) == \
        json.loads((bundles["torch"] / "scheduler" / "scheduler_config.json").read_text())
    graphs = index["onnx"]["graphs"]
    assert set(graphs) == {"text_encoder", "pair", "albedo_vae", "geometry_vae"}
    assert graphs["pair"]["inputs"] == ["sample_albedo", "sample_geometry", "timestep", "encoder_hidden_states"]
    # each graph was checked against torch at export time, the error reported and recorded
    for check in bundles["result"].checks:
        assert check.max_abs_error < 1e-4, check
        assert graphs[check.graph]["max_abs_error"] == check.max_abs_error
        assert any(line.startswith(f"{check.graph}: max abs error") for line in bundles["lines"])


def test_graphs_match_torch_at_new_batch_sizes_and_shapes(bundles):
    import onnxruntime as ort

    tb = load_bundle(bundles["torch"])
    onnx = bundles["onnx"]
    run = {name: ort.InferenceSession(str(onnx / f), providers=["CPUExecutionProvider"]).run
           for name, f in (("text", "text_encoder/model.onnx"), ("pair", "pair/model.onnx"),
                           ("albedo", "albedo_vae/decoder.onnx"), ("geometry", "geometry_vae/decoder.onnx"))}
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        ids = torch.randint(0, tb.text.model.config.vocab_size, (4, MAX_LENGTH), generator=g)
        err = np.abs(run["text"](None, {"input_ids": ids.numpy()})[0] - tb.text.model(ids).last_hidden_state.numpy())
        assert err.max() < 1e-4
        for b, s in ((4, 8), (1, 12), (2, 6)):
            a, geo = torch.randn(b, 4, s, s, generator=g), torch.randn(b, 4, s, s, generator=g)
            t, ctx = torch.randint(0, 1000, (b,), generator=g), torch.randn(b, MAX_LENGTH, 48, generator=g)
            want = tb.pair(a, geo, t, ctx)
            got = run["pair"](None, {"sample_albedo": a.numpy(), "sample_geometry": geo.numpy(), "timestep": t.numpy(),
                                     "encoder_hidden_states": ctx.numpy()})
            for w, o in zip(want, got):
                assert o.shape == tuple(w.shape) and np.abs(o - w.numpy()).max() < 1e-4
            for name, vae, z in (("albedo", tb.albedo_vae, a), ("geometry", tb.geometry_vae, geo)):
                want = vae.decode(z / vae.config.scaling_factor).sample.numpy()
                assert np.abs(run[name](None, {"latent": z.numpy()})[0] - want).max() < 1e-4


def _tokenizer_folder(folder, pad):
    """A CLIP-style folder with the full byte-level alphabet, real merges and the given pad token."""
    from tokenizers import pre_tokenizers

    folder.mkdir(parents=True)
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    vocab = {c: i for i, c in enumerate(alphabet + [c + "</w>" for c in alphabet])}
    merges = []
    for word in ("the", "red", "mushroom", "chair", "wooden", "isn", "it", "hello", "world", "tree", "re", "ing"):
        pieces = list(word[:-1]) + [word[-1] + "</w>"]
        cur = pieces[0]
        for p in pieces[1:]:
            if (cur, p) not in merges:
                merges.append((cur, p))
            cur += p
            vocab.setdefault(cur, len(vocab))
    vocab.update({"<|startoftext|>": len(vocab), "<|endoftext|>": len(vocab) + 1})
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n" + "".join(f"{a} {b}\n" for a, b in merges))
    special = {"bos_token": "<|startoftext|>", "eos_token": "<|endoftext|>", "unk_token": "<|endoftext|>",
               "pad_token": pad}
    (folder / "tokenizer_config.json").write_text(json.dumps({"model_max_length": 77, **special}))
    (folder / "special_tokens_map.json").write_text(json.dumps(special))
    return folder


def _transformers_ids(folder, prompts):
    from transformers import CLIPTokenizer

    tok = CLIPTokenizer.from_pretrained(str(folder), local_files_only=True)
    return tok(prompts, padding="max_length", max_length=MAX_LENGTH, truncation=True, return_tensors="np").input_ids


@pytest.mark.parametrize("pad", ["<|endoftext|>", "!"])  # SD 1.x pads with eos, SD 2.x with "!"
def test_tokenizer_gives_transformers_ids(tmp_path, pad):
    folder = _tokenizer_folder(tmp_path / "tok", pad)
    ours = np.array([e.ids for e in clip_tokenizer(folder).encode_batch(PROMPTS)])
    theirs = _transformers_ids(folder, PROMPTS)
    assert ours.shape == (len(PROMPTS), MAX_LENGTH)
    assert np.array_equal(ours, theirs)
    vocab = json.loads((folder / "vocab.json").read_text())
    long = ours[PROMPTS.index("x" * 300)]
    assert long[0] == vocab["<|startoftext|>"] and long[-1] == vocab["<|endoftext|>"]  # cut to 77, eos kept
    short = ours[PROMPTS.index("a red mushroom")]
    assert (short[-10:] == vocab[pad]).all()  # padded by the pad id
    assert len(set(ours[PROMPTS.index("The RED Mushroom, on a wooden chair!!")])) > 10  # merges were used


def test_bundle_tokenizer_json_needs_only_tokenizers(bundles):
    from tokenizers import Tokenizer

    tok = Tokenizer.from_file(str(bundles["onnx"] / "tokenizer" / "tokenizer.json"))
    ours = np.array([e.ids for e in tok.encode_batch(PROMPTS)])
    assert np.array_equal(ours, _transformers_ids(bundles["torch"] / "tokenizer", PROMPTS))


def test_noise_is_shared_by_both_backends(bundles):
    a = initial_noise((2, 8, 8, 8), 5)
    assert a.dtype == np.float32 and np.array_equal(a, initial_noise((2, 8, 8, 8), 5))
    assert not np.array_equal(a, initial_noise((2, 8, 8, 8), 6))
    assert initial_noise((1, 3), -1).shape == (1, 3)  # negative seeds wrap
    t, o = open_backend(bundles["torch"]), open_backend(bundles["onnx"])
    assert np.array_equal(t.initial_noise((1, 8, 8, 8), 3).numpy(), o.initial_noise((1, 8, 8, 8), 3))
    with pytest.raises(InputError, match="multiples of 2"):
        o.initial_noise((1, 8, 5, 5), 0)


def test_same_seed_gives_the_same_gim_on_torch_and_onnx(bundles):
    t, o = open_backend(bundles["torch"]), open_backend(bundles["onnx"])
    assert o.device == "onnxruntime CPUExecutionProvider"
    for seed, res in ((0, 16), (3, 24)):
        req = GenerateRequest(prompt="a red mushroom", negative="blurry", seed=seed, steps=4, resolution=res,
                              num_samples=2)
        for a, b in zip(generate(t, req).gims, generate(o, req).gims, strict=True):
            assert 0.1 < a.mask.mean() < 0.9, "a mask with both inside and outside pixels"
            assert (a.mask != b.mask).mean() < 0.01
            both = a.mask & b.mask
            assert np.abs(a.xyz[both] - b.xyz[both]).max() < 1e-2
            assert np.abs(a.albedo.astype(int) - b.albedo.astype(int)).max() <= 3
    # the raw decoded channels too, from the same latents
    x = initial_noise((2, 8, 8, 8), 1)
    ta, tg = t.decode(torch.from_numpy(x))
    oa, og = o.decode(x)
    assert np.abs(ta.astype(int) - oa.astype(int)).max() <= 1 and np.abs(tg - og).max() < 1e-4


def cli(*args, code=None):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("GIMDIFF_DEBUG", None)
    cmd = [sys.executable, "-c", code, *map(str, args)] if code else [sys.executable, "-m", "gimdiff_cli", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)


# `import torch` (and transformers, diffusers) raise, as on a machine without them; at exit the
# modules that were asked for are printed, and whether scipy was loaded (it is not blocked: the
# generation path does without it for speed, mesh/labels.py).
NO_TORCH = """
import atexit, sys
BLOCKED = ("torch", "transformers", "diffusers")
asked = []
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            asked.append(name)
            raise ImportError(f"{name} is blocked by the test")
        return None
sys.meta_path.insert(0, Block())
atexit.register(lambda: print("asked:", sorted(set(asked)), "loaded:",
                              sorted(m for m in BLOCKED if m in sys.modules), "scipy:", "scipy" in sys.modules,
                              file=sys.stderr))
from gimdiff_cli.cli import main
main(sys.argv[1:], prog_name="gimdiff")
"""


def test_generate_on_an_onnx_bundle_never_imports_torch(bundles, tmp_path):
    out = cli("generate", "a red mushroom", "--model", bundles["onnx"], "-o", tmp_path / "m.glb", "--steps", "2",
              "--save-gim", tmp_path / "m.npz", code=NO_TORCH)
    assert out.returncode == 0, out.stderr
    assert "asked: [] loaded: [] scipy: False" in out.stderr
    assert "onnxruntime CPUExecutionProvider" in out.stderr
    assert (tmp_path / "m.glb").is_file() and load_gim(tmp_path / "m.npz").resolution == (16, 16)


def test_torch_backend_on_an_onnx_bundle_is_one_clear_line(bundles, tmp_path):
    out = cli("generate", "x", "--model", bundles["onnx"], "--backend", "torch", "-o", tmp_path / "m.glb")
    assert out.returncode == 1 and "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gimdiff: error: ")
    assert "an onnx bundle cannot run on the torch backend" in lines[0]
    with pytest.raises(InputError, match="cannot run on the onnx backend"):
        open_backend(bundles["torch"], backend="onnx")
    with pytest.raises(InputError, match="export needs a torch bundle"):
        export_onnx(bundles["onnx"], tmp_path / "again")


def test_export_command_and_fp16_with_external_data(bundles, tmp_path):
    """`gimdiff export --fp16`: float16 graphs still check out on CPU (looser), and weights can live
    in side files (forced here: real pairs are over the 2 GiB protobuf limit)."""
    out = cli("export", bundles["torch"], "-o", tmp_path / "x", "--opset", "17", code=None)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [str(tmp_path / "x")]
    assert "pair: max abs error" in out.stderr and "written to" in out.stderr

    result = export_onnx(bundles["torch"], tmp_path / "fp16", fp16=True, external_data_threshold=0)
    index = read_index(tmp_path / "fp16")
    assert index["onnx"]["dtype"] == "float16"
    assert index["onnx"]["graphs"]["text_encoder"]["dtype"] == "float32"
    assert index["onnx"]["graphs"]["geometry_vae"]["dtype"] == "float32"  # positions never round to fp16
    for name, graph in index["onnx"]["graphs"].items():
        side = tmp_path / "fp16" / graph["file"]
        assert graph["external_data"] == side.name + ".data" and side.with_name(graph["external_data"]).is_file()
    for check in result.checks:
        assert check.max_abs_error < (1e-4 if check.graph == "text_encoder" else 1e-2), check
    t, o = open_backend(bundles["torch"]), open_backend(tmp_path / "fp16")
    req = GenerateRequest(prompt="a red mushroom", seed=0, steps=4, resolution=16)
    a, b = generate(t, req).gims[0], generate(o, req).gims[0]
    both = a.mask & b.mask
    assert (a.mask != b.mask).mean() < 0.05
    assert np.abs(a.xyz[both] - b.xyz[both]).max() < 5e-2
    assert np.abs(a.albedo.astype(int) - b.albedo.astype(int)).max() <= 8
    with pytest.raises(InputError, match="this ONNX bundle is float16"):
        open_backend(tmp_path / "fp16", dtype="float32")


def test_onnx_bundle_problems_are_named(bundles, tmp_path):
    import shutil

    bad = shutil.copytree(bundles["onnx"], tmp_path / "bad")
    (bad / "pair" / "model.onnx").write_bytes(b"not onnx")
    with pytest.raises(InputError, match=r"pair/model.onnx: onnxruntime cannot load it"):
        open_backend(bad)
    (bad / "pair" / "model.onnx").unlink()
    with pytest.raises(InputError, match=r"pair/model.onnx: missing \(pair graph"):
        open_backend(bad)
    shutil.copy2(bundles["onnx"] / "pair" / "model.onnx", bad / "pair" / "model.onnx")
    (bad / "tokenizer" / "tokenizer.json").unlink()
    with pytest.raises(InputError, match="tokenizer.json: missing"):
        open_backend(bad)
    with pytest.raises(InputError, match="--device mps"):
        open_backend(bundles["onnx"], device="mps")
    with pytest.raises(InputError, match="IP-Adapter styles need the torch backend"):
        open_backend(bundles["onnx"]).attach_style(None, None)


def test_importing_the_exporter_and_backend_loads_no_torch():
    code = ("import sys, exporters, exporters.onnx, gimdiff_cli.runtime.onnx_backend, gimdiff_cli.cli.export\n"
            "print(sorted(m for m in ('torch', 'transformers', 'diffusers', 'onnx') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stderr
