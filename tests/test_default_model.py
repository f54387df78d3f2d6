"""The default model's machinery: a base with the shipped sentence encoder trains, ships as one
folder with a torch and an ONNX form sharing that encoder and carrying the same model card, and
both forms generate the same GIM.

Runs on the tiny sample set (train/sample_data.py) with a few steps per stage: what is tested
is the plumbing (sentence encoder in bundles, float16 storage, the shared folder), not quality;
benchmarks/eval_default.py measures the shipped model's quality.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("diffusers")

from conftest import REPO  # noqa: E402

ENCODER = REPO / "gimdiff_cli" / "assets" / "default_model" / "text_encoder"


def gimdiff(*args):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("GIMDIFF_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "gimdiff_cli", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=600)


@pytest.fixture(scope="module")
def shipped(tmp_path_factory):
    from gimdiff_cli.models.default import ship
    from gimdiff_cli.train.config import load_config
    from gimdiff_cli.train.loop import train
    from gimdiff_cli.train.sample_data import make_sample_data
    from gimdiff_cli.train.tiny_base import write_tiny_sd

    root = tmp_path_factory.mktemp("default")
    paths = make_sample_data(root / "sample", resolution=64)
    sd = write_tiny_sd(root / "sd", text_encoder=ENCODER)
    cfg = load_config(REPO / "configs" / "tiny.yaml", [
        f"data.path={paths['gims']}", f"base.path={sd}", "stages.*.steps=3", "stages.*.warmup=1",
        "validation=null", "stages.*.resolution=32"])
    model = train(cfg, root / "run")
    return {"trained": model, "ship": ship(model, root / "ship", progress=lambda line: None), "root": root}


def test_the_sentence_encoder_goes_through_init_and_training(shipped):
    index = json.loads((shipped["trained"] / "gimdiff_bundle.json").read_text())
    assert index["components"]["tokenizer"] == "text_encoder"
    config = json.loads((shipped["trained"] / "text_encoder" / "config.json").read_text())
    assert config["kind"] == "sentence-onnx" and config == json.loads((ENCODER / "config.json").read_text())
    pair = json.loads((shipped["trained"] / "pair" / "config.json").read_text())
    assert json.dumps(pair).count("384") > 0  # the UNets cross-attend to the encoder's 384-d rows


def test_both_forms_share_one_encoder_and_store_float16(shipped):
    from safetensors import safe_open

    out = shipped["ship"]
    assert sorted(p.name for p in out.iterdir()) == ["onnx", "text_encoder", "torch"]
    for form in ("torch", "onnx"):
        index = json.loads((out / form / "gimdiff_bundle.json").read_text())
        assert index["components"]["text_encoder"] == index["components"]["tokenizer"] == "../text_encoder"
        assert not (out / form / "text_encoder").exists()
    with safe_open(str(out / "torch" / "pair" / "model.safetensors"), "np") as f:
        assert {str(f.get_tensor(k).dtype) for k in f.keys()} == {"float16"}
    import onnx

    graph = onnx.load(str(out / "onnx" / "pair" / "model.onnx")).graph
    big = [i for i in graph.initializer if np.prod(i.dims) >= 16]
    assert big and all(i.data_type == onnx.TensorProto.FLOAT16 for i in big)


def test_ship_writes_the_model_card_into_both_forms(shipped):
    from gimdiff_cli.model_card import prompt_warning, read_card, sentence_embedder

    out = shipped["ship"]
    cards = [read_card(out / form) for form in ("torch", "onnx")]
    assert cards[0].data == cards[1].data and all(card.check is not None for card in cards)
    assert cards[0].data["training"]["objects"] == 8 and cards[0].data["categories"] == []  # no synth records
    assert cards[0].data["defaults"] == json.loads((out / "onnx" / "gimdiff_bundle.json").read_text())["defaults"]
    line = prompt_warning(cards[1], sentence_embedder(out / "text_encoder"), "a fire-breathing dragon")
    assert line is not None and '(it knows e.g. "' in line
    assert cards[0].data["layout"] == {"kind": "packed"}  # the sample data has no slot templates


def test_a_model_trained_on_slot_layouts_carries_its_templates(shipped, tmp_path):
    """The card of a model whose data folder has slots.json names a copy in each form."""
    import shutil

    from gimdiff_cli.model_card import read_card, slot_templates
    from gimdiff_cli.models.default import main

    data, out = tmp_path / "gims", tmp_path / "ship"
    shutil.copytree(shipped["root"] / "sample" / "gims", data)
    shutil.copytree(shipped["ship"], out, symlinks=True)
    (data / "slots.json").write_text('{"box": []}')
    main([str(shipped["trained"]), "--out", str(out), "--card-only", "--data", str(data)])
    for form in ("torch", "onnx"):
        card = read_card(out / form)
        assert card.data["layout"]["kind"] == "slots" and slot_templates(card).read_text() == '{"box": []}'


def test_defaults_only_changes_the_defaults_of_both_forms_and_nothing_else(shipped, tmp_path):
    import shutil

    from gimdiff_cli.model_card import read_card
    from gimdiff_cli.models.default import main

    out = tmp_path / "ship"
    shutil.copytree(shipped["ship"], out, symlinks=True)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    main(["--defaults-only", "--out", str(out), "--guidance-interval", "1,5.42", "--steps", "7"])
    changed = {p for p in before if p.read_bytes() != before[p]}
    assert changed == {out / f / n for f in ("torch", "onnx") for n in ("gimdiff_bundle.json", "model_card.json")}
    for form in ("torch", "onnx"):
        index = json.loads((out / form / "gimdiff_bundle.json").read_text())
        old = json.loads(before[out / form / "gimdiff_bundle.json"])
        assert index["defaults"] == {**old["defaults"], "guidance_interval": [1.0, 5.42], "steps": 7}
        assert {k: v for k, v in index.items() if k != "defaults"} == {k: v for k, v in old.items() if k != "defaults"}
        assert read_card(out / form).data["defaults"] == index["defaults"]
    with pytest.raises(SystemExit):
        main(["--defaults-only", "--out", str(out)])  # nothing to set
    with pytest.raises(SystemExit):
        main([str(shipped["trained"]), "--defaults-only", "--out", str(out), "--steps", "3"])


def test_torch_and_onnx_forms_generate_the_same_object(shipped, tmp_path):
    gims = {}
    for form in ("onnx", "torch"):
        out = gimdiff("generate", "a red box", "--model", shipped["ship"] / form, "-o", tmp_path / f"{form}.glb",
                      "--steps", "3", "--save-gim", tmp_path / f"{form}.npz")
        assert out.returncode in (0, 1) and "internal error" not in out.stderr, out.stderr
        gims[form] = np.load(tmp_path / f"{form}.npz")
    assert np.array_equal(gims["onnx"]["mask"], gims["torch"]["mask"])
    assert np.abs(gims["onnx"]["albedo"].astype(int) - gims["torch"]["albedo"].astype(int)).max() <= 1
    assert np.abs(gims["onnx"]["xyz"] - gims["torch"]["xyz"]).max() < 1e-3


def test_a_missing_default_model_is_one_line(tmp_path):
    from gimdiff_cli.errors import InputError
    from gimdiff_cli.models.default import default_model

    with pytest.raises(InputError, match="embedded default model is missing"):
        default_model("onnx", root=tmp_path)
