"""The ONNX sentence encoder (text/sentence.py) and its build tool (tools/export_sentence.py).

Offline: a tiny random BertModel (hidden 32, 2 layers) and a tiny WordPiece tokenizer are built
here, exported with and without quantisation, and the encoder is checked against torch. The real
all-MiniLM-L6-v2 encoder is checked only where its folder exists (gimdiff_cli/assets/default_model/
text_encoder, or $GIMDIFF_SENTENCE_ENCODER).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from gimdiff_cli.errors import InputError
from gimdiff_cli.text.sentence import SentenceEncoder

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))  # a maintainer tool, not part of the package
import export_sentence as ex  # noqa: E402  (after the importorskips: it needs torch)

REAL = Path(os.environ.get("GIMDIFF_SENTENCE_ENCODER", REPO / "gimdiff_cli" / "assets" / "default_model" / "text_encoder"))
SPECIAL = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"]  # [PAD] = 0, as BERT's
VOCAB = SPECIAL + ["a", "red", "crimson", "mug", "cup", "coffee", "green", "pine", "tree", "big", "old", "wooden",
                   "chair", "car", "house", "very", "long", "prompt", "##s", "##y", ",", "!", "-", "'"]
PROMPTS = ["a red mug", "", "A BIG, old wooden chair!", " ".join(["red"] * 40)]  # the last: > 32 tokens
WIDTH, MAX_LENGTH = 32, 32


def write_tiny_source(folder: Path, seed: int = 0):
    """A sentence-transformers-like folder with a tiny random BertModel; returns the model."""
    from tokenizers import (
        Tokenizer,
        decoders,
        models,
        normalizers,
        pre_tokenizers,
        processors,
    )
    from transformers import BertConfig, BertModel

    folder.mkdir(parents=True)
    tokenizer = Tokenizer(models.WordPiece({w: i for i, w in enumerate(VOCAB)}, unk_token="[UNK]"))
    tokenizer.normalizer = normalizers.BertNormalizer(lowercase=True)
    tokenizer.pre_tokenizer = pre_tokenizers.BertPreTokenizer()
    tokenizer.post_processor = processors.TemplateProcessing(
        single="[CLS] $A [SEP]", special_tokens=[("[CLS]", VOCAB.index("[CLS]")), ("[SEP]", VOCAB.index("[SEP]"))])
    tokenizer.decoder = decoders.WordPiece()
    tokenizer.add_special_tokens(SPECIAL)  # "[CLS]" typed in a prompt is the token, as in BERT's files
    tokenizer.save(str(folder / "tokenizer.json"))
    (folder / "vocab.txt").write_text("\n".join(VOCAB) + "\n", encoding="utf-8")
    (folder / "sentence_bert_config.json").write_text(json.dumps({"max_seq_length": 48}))
    (folder / "1_Pooling").mkdir()
    (folder / "1_Pooling" / "config.json").write_text(json.dumps({"pooling_mode_mean_tokens": True,
                                                                  "pooling_mode_cls_token": False}))
    torch.manual_seed(seed)
    config = BertConfig(vocab_size=len(VOCAB), hidden_size=WIDTH, num_hidden_layers=2, num_attention_heads=2,
                        intermediate_size=37, max_position_embeddings=64)
    model = BertModel(config).eval()
    model.save_pretrained(str(folder))  # config.json + model.safetensors
    return model


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("sentence")
    model = write_tiny_source(root / "src")
    fp32 = ex.export_sentence(root / "src", root / "fp32", quantize_weights=False)
    int8 = ex.export_sentence(root / "src", root / "int8", source="tiny", license="MIT")
    return SimpleNamespace(root=root, src=root / "src", model=model, fp32=fp32, int8=int8,
                           folders={"fp32": root / "fp32", "int8": root / "int8"})


def token_count(prompt: str, tokenizer_json: Path) -> int:
    from tokenizers import Tokenizer

    return len(Tokenizer.from_file(str(tokenizer_json)).encode(prompt).ids)


def test_import_is_cheap():
    code = ("import sys, gimdiff_cli.text.sentence; "
            "print(sorted(m for m in ('torch', 'transformers', 'onnxruntime', 'tokenizers') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("kind", ["fp32", "int8"])
def test_shape_padding_and_empty_prompt(built, kind):
    enc = SentenceEncoder(built.folders[kind])
    assert (enc.width, enc.tokens) == (WIDTH, 1 + MAX_LENGTH)
    out = enc.encode(PROMPTS)
    assert out.shape == (len(PROMPTS), 1 + MAX_LENGTH, WIDTH) and out.dtype == np.float32
    for prompt, context in zip(PROMPTS, out):
        n = min(token_count(prompt, built.src / "tokenizer.json"), MAX_LENGTH)
        assert np.all(context[1 + n:] == 0), prompt  # padding rows exactly zero
        assert np.all(np.linalg.norm(context[1:1 + n], axis=-1) > 0), prompt
        assert np.linalg.norm(context[0]) == pytest.approx(enc.sentence_scale, rel=1e-5)
    assert token_count("", built.src / "tokenizer.json") == 2  # "" is [CLS] [SEP]: a real, usable context
    assert enc.encode([]).shape == (0, 1 + MAX_LENGTH, WIDTH)


def test_fp32_matches_torch(built):
    """Row 0 = mean pool of torch's states, normalised, x sentence_scale; rows 1.. = the states."""
    from tokenizers import Tokenizer

    enc = SentenceEncoder(built.folders["fp32"])
    tokenizer = Tokenizer.from_file(str(built.src / "tokenizer.json"))
    out = enc.encode(PROMPTS)
    for prompt, context in zip(PROMPTS, out):
        ids = torch.tensor([tokenizer.encode(prompt).ids])
        with torch.no_grad():
            states = built.model(input_ids=ids).last_hidden_state[0].numpy()
        sentence = states.mean(0) / np.linalg.norm(states.mean(0)) * enc.sentence_scale
        np.testing.assert_allclose(context[0], sentence, atol=1e-4)
        n = min(len(states), MAX_LENGTH)
        np.testing.assert_allclose(context[1:1 + n], states[:n], atol=1e-4)


@pytest.mark.parametrize("kind", ["fp32", "int8"])
def test_batch_equals_one_by_one(built, kind):
    enc = SentenceEncoder(built.folders[kind])
    batch = enc.encode(PROMPTS)
    single = np.concatenate([enc.encode([p]) for p in PROMPTS])
    np.testing.assert_allclose(batch, single, atol=1e-5)


def test_quantised_is_small_and_close(built):
    fp32, int8 = (SentenceEncoder(built.folders[k]) for k in ("fp32", "int8"))
    a, b = fp32.encode(PROMPTS)[:, 0], int8.encode(PROMPTS)[:, 0]
    cosine = (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
    assert cosine.min() >= ex.MIN_COSINE
    assert built.int8.checks["int8_min_cosine"] >= ex.MIN_COSINE
    assert built.fp32.checks["fp32_max_abs_error"] < ex.FP32_TOLERANCE
    assert built.int8.sizes["int8 model.onnx"] < built.int8.sizes["fp32 model.onnx"]
    config = json.loads((built.folders["int8"] / "config.json").read_text())
    assert (config["kind"], config["max_length"], config["width"], config["pool_max_length"]) == \
        ("sentence-onnx", MAX_LENGTH, WIDTH, 48)
    assert (config["source"], config["license"]) == ("tiny", "MIT") and config["quantization"] != "none"
    assert config["sentence_scale"] == built.int8.sentence_scale > 0


@pytest.mark.parametrize("damage, name", [
    (lambda f: (f / "model.onnx").write_bytes(b"\x08\x07garbage" * 100), "model.onnx"),
    (lambda f: (f / "model.onnx").unlink(), "model.onnx"),
    (lambda f: (f / "tokenizer.json").write_text("{not json"), "tokenizer.json"),
    (lambda f: (f / "config.json").unlink(), "config.json"),
    (lambda f: (f / "config.json").write_text(json.dumps(
        dict(json.loads((f / "config.json").read_text()), widht=32))), "config.json"),
    (lambda f: (f / "config.json").write_text(json.dumps(
        dict(json.loads((f / "config.json").read_text()), width=48))), "model.onnx"),
])
def test_damaged_folder_is_an_input_error(built, tmp_path, damage, name):
    folder = tmp_path / "enc"
    shutil.copytree(built.folders["int8"], folder)
    damage(folder)
    with pytest.raises(InputError) as e:
        SentenceEncoder(folder)
    message = str(e.value)
    assert name in message and "\n" not in message


def test_checkpoint_prefix_and_old_buffers(tmp_path):
    """`bert.` keys and a saved embeddings.position_ids load; an unused tensor is refused."""
    from safetensors.torch import load_file, save_file

    model = write_tiny_source(tmp_path / "src", seed=1)
    state = {f"bert.{k}": v for k, v in load_file(str(tmp_path / "src" / "model.safetensors")).items()}
    state["bert.embeddings.position_ids"] = torch.arange(64)[None]
    save_file(state, str(tmp_path / "src" / "model.safetensors"))
    config, _ = ex.read_source(tmp_path / "src")
    loaded = ex.load_bert(tmp_path / "src", config)
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    save_file(dict(state, **{"bert.cls.bias": torch.zeros(3)}), str(tmp_path / "src" / "model.safetensors"))
    with pytest.raises(InputError, match="1 unexpected"):
        ex.load_bert(tmp_path / "src", config)


def test_cli_and_failed_check_keeps_the_old_folder(built, tmp_path, capsys, monkeypatch):
    out = tmp_path / "enc"
    assert ex.main([str(built.src), str(out), "--no-quantize"]) == 0
    assert capsys.readouterr().out.strip() == str(out)  # stdout: the written folder only
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    monkeypatch.setattr(ex, "MIN_COSINE", 1.01)  # no quantised graph can pass
    assert ex.main([str(built.src), str(out)]) == 1
    assert "cosine" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["enc"]  # no build folder left behind


@pytest.mark.skipif(not (REAL / "model.onnx").is_file(), reason=f"no shipped sentence encoder at {REAL}")
def test_real_encoder_semantics_and_speed():
    enc = SentenceEncoder(REAL)
    assert (enc.width, enc.tokens) == (384, 33)

    def sim(a: str, b: str) -> float:
        x = enc.encode([a, b])[:, 0]
        return float(x[0] @ x[1] / np.linalg.norm(x[0]) / np.linalg.norm(x[1]))

    for anchor, close, far in [("a red mug", "a crimson coffee cup", "a green pine tree"),
                               ("a sports car", "an automobile", "a wooden house"),
                               ("a small house", "a cottage", "a red mug"),
                               ("a wooden chair", "a stool made of oak", "a dragon")]:
        assert sim(anchor, close) > sim(anchor, far) + 0.1, (anchor, close, far)
    prompts = ["a red mug", "a wooden chair", "a pine tree", "a sports car", "a stone cottage", "a vase",
               "a knight's helmet", ""]
    enc.encode(prompts)  # warm-up: the first run allocates
    start = time.perf_counter()
    enc.encode(prompts)
    assert time.perf_counter() - start < 0.2  # a loose bound, not a benchmark
