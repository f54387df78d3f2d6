"""Model cards: `gimdiff info` shows what a bundle was trained on, and the prompt check warns for
prompts unlike anything the embedded default model saw (and not for captions like its own).

The prompt lists below are the ones docs/default-model.md reports on ("The model card").
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from gimdiff_cli.bundle_index import bundle_settings
from gimdiff_cli.cli import main
from gimdiff_cli.errors import InputError
from gimdiff_cli.model_card import (CARD, EMBEDDINGS, SLOT_TEMPLATES, prompt_warning, read_card, sentence_embedder,
                                    sentences_from_context, slot_templates, write_card)
from gimdiff_cli.models.default import ASSETS

CATEGORIES = ["chair", "table", "mushroom", "mug", "lamp", "tree", "snowman", "rocket", "car", "house", "barrel",
              "bottle"]
# Clearly outside the training set: none of the 12 categories, none of their parts.
OUT_OF_DOMAIN = [
    "a fire-breathing dragon", "a spaceship with a crew of five", "a bowl of ramen", "a human face",
    "a portrait of an old man", "a golden retriever", "a cat sleeping on a sofa", "a galloping horse",
    "an elephant", "a t-rex dinosaur", "a shark", "a butterfly", "a parrot", "an octopus",
    "a knight in shining armour", "a dancing robot", "a ballerina", "the Eiffel Tower",
    "a suspension bridge", "a medieval castle", "a grand piano", "an electric guitar", "a violin",
    "a laptop computer", "a smartphone", "a pair of sneakers", "a leather handbag", "a wristwatch",
    "a pair of scissors", "a hammer", "a slice of pizza", "a cheeseburger with fries",
    "a birthday cake with candles", "a banana", "a pineapple", "a sushi platter", "an umbrella",
    "a bicycle", "a motorcycle", "a sailing ship", "a helicopter", "a submarine", "a hot air balloon",
    "an erupting volcano", "a mountain landscape", "a thunderstorm", "a pair of glasses", "a football",
    "a chess board", "a teddy bear", "a skeleton", "a wizard casting a spell", "a mermaid", "a unicorn",
    "the Mona Lisa", "a toothbrush",
]
# Other words for the 12 categories (and their kinds): these should not warn.
PARAPHRASES = [
    "a wooden stool", "an armchair", "an office chair", "a coffee table", "a dining table",
    "a toadstool", "a fly agaric", "a teacup", "a coffee mug", "a desk lamp", "a floor lamp",
    "a pine tree", "an oak tree", "a snow man with a carrot nose", "a space rocket", "a sports car",
    "a pickup truck", "a cottage", "a small house with a chimney", "a wine barrel", "a keg",
    "a wine bottle", "a glass bottle", "a cask",
]
# Objects next to the categories that the model was not trained on: reported, no target.
RELATED = [
    "a sofa", "a bed", "a bookshelf", "a wardrobe", "a park bench", "a bus", "a truck", "a train",
    "an airplane", "a teapot", "a vase", "a bucket", "a candle", "a flower pot", "a cactus", "a bush",
    "a fence", "a tent", "a church", "a lighthouse",
]


def info(*args: str):
    result = CliRunner().invoke(main, ["info", *map(str, args)])
    return result


@pytest.fixture(scope="module")
def default():
    """The embedded default model's card and a sentence embedder from its own encoder."""
    return read_card(ASSETS / "onnx"), sentence_embedder(ASSETS / "text_encoder")


def bundle_copy(tmp_path, form: str = "onnx"):
    """A bundle that shares the default model's weights (symlinked) but has its own index, so a test
    may change its card."""
    bundle = tmp_path / form
    bundle.mkdir()
    (tmp_path / "text_encoder").symlink_to(ASSETS / "text_encoder")
    for part in ("pair", "albedo_vae", "geometry_vae", "scheduler"):
        (bundle / part).symlink_to(ASSETS / form / part)
    index = json.loads((ASSETS / form / "gimdiff_bundle.json").read_text())
    index.pop("model_card")
    (bundle / "gimdiff_bundle.json").write_text(json.dumps(index))
    return bundle


def test_info_without_an_argument_shows_the_default_models_card():
    result = info()
    assert result.exit_code == 0, result.output
    out = result.stdout
    assert f"model_card: {ASSETS / 'onnx' / CARD}" in out and "categories (12):" in out
    assert "  chair: 150 objects; brown" in out and "prompt check: warns below cosine" in out
    assert "documentation: docs/default-model.md" in out


@pytest.mark.parametrize("form", ["torch", "onnx"])
def test_info_json_has_the_cards_fields(form):
    result = info(ASSETS / form, "--json")
    assert result.exit_code == 0, result.output
    facts = json.loads(result.stdout)
    card, index = facts["model_card"], json.loads((ASSETS / form / "gimdiff_bundle.json").read_text())
    assert facts["kind"] == "gimdiff bundle" and facts["backend"] == form
    assert [c["name"] for c in card["categories"]] == CATEGORIES
    assert all(c["objects"] == 150 and c["colours"] for c in card["categories"])
    assert card["resolution"] == 64 and card["defaults"] == index["defaults"]
    assert card["training"]["objects"] == 1800 and card["documentation"].startswith("docs/default-model.md")
    assert card["prompt_check_active"] and 0 < card["prompt_check"]["threshold"] < 1
    assert card["prompt_check"]["prototypes"] == 96


def test_both_forms_carry_the_same_small_card():
    cards = [json.loads((ASSETS / form / CARD).read_text()) for form in ("torch", "onnx")]
    assert cards[0] == cards[1]
    assert (ASSETS / "torch" / EMBEDDINGS).read_bytes() == (ASSETS / "onnx" / EMBEDDINGS).read_bytes()
    added = sum((ASSETS / form / name).stat().st_size for form in ("torch", "onnx") for name in (CARD, EMBEDDINGS))
    assert added < 200_000


def test_a_bundle_without_a_card_still_works(tmp_path):
    bundle = bundle_copy(tmp_path)
    result = info(bundle)
    assert result.exit_code == 0, result.output
    assert "model_card: none" in result.stdout and "backend: onnx" in result.stdout
    assert json.loads(info(bundle, "--json").stdout)["model_card"] is None
    assert read_card(bundle) is None and prompt_warning(None, None, "a dragon") is None


def test_prompt_warning_for_out_of_domain_and_training_style_prompts(default):
    card, embed = default
    line = prompt_warning(card, embed, "a fire-breathing dragon")
    assert line is not None and "\n" not in line
    assert line.startswith('warning: "a fire-breathing dragon" is unlike anything this model was trained on')
    assert "(it knows chairs, tables, mushrooms, mugs" in line and line.endswith("expect a rough shape")
    for prompt in ("a red chair with four legs", "a blue mug", "a red mushroom with white spots", ""):
        assert prompt_warning(card, embed, prompt) is None, prompt


def test_the_context_row_gives_the_same_check(default):
    """generate's route: row 0 of the backend's context is the sentence embedding, scaled."""
    from gimdiff_cli.text.sentence import SentenceEncoder

    card, embed = default
    from_context = sentences_from_context(SentenceEncoder(ASSETS / "text_encoder").encode)
    prompts = ["a fire-breathing dragon", "a green tree"]
    assert np.allclose(from_context(prompts), embed(prompts), atol=1e-5)
    assert [prompt_warning(card, from_context, p) is None for p in prompts] == [False, True]


def test_the_calibration_holds(default, tmp_path):
    """Held-out synth captions (another seed) pass, unrelated prompts warn (docs/default-model.md)."""
    card, embed = default
    result = CliRunner().invoke(main, ["synth", "all", "-n", "5", "--seed", "7", "-o", str(tmp_path)])
    assert result.exit_code == 0, result.output
    rows = (tmp_path / "captions.jsonl").read_text().splitlines()
    captions = [c for line in rows for c in json.loads(line)["captions"]]
    passes = card.check.scores(embed(captions)) >= card.check.threshold
    assert len(captions) > 300 and passes.mean() >= 0.98
    assert (card.check.scores(embed(OUT_OF_DOMAIN)) < card.check.threshold).mean() >= 0.9
    assert (card.check.scores(embed(PARAPHRASES)) >= card.check.threshold).mean() >= 0.9


def test_a_card_made_for_another_encoder_turns_the_check_off(tmp_path, default):
    card, _ = default
    bundle = bundle_copy(tmp_path)
    data = json.loads(card.path.read_text())
    data["prompt_check"]["encoder"] = {**data["prompt_check"]["encoder"], "source": "someone/else"}
    write_card(bundle, data, card.check.prototypes)
    moved = read_card(bundle)
    assert moved.check is None and "not the one the check was made with" in moved.check_note
    assert prompt_warning(moved, lambda p: np.ones((1, 384)), "a dragon") is None
    assert "prompt check: off" in info(bundle).stdout


@pytest.mark.parametrize("breakage, message", [
    ("pickle", "model_card.npy: not a plain .npy array"),
    ("shape", "model_card.npy: holds float16 (96, 10), want finite floats (K, 384)"),
    ("version", "model card version 2 is newer"),
    ("missing", "model_card.json: missing (named by"),
])
def test_broken_cards_are_one_line_errors(tmp_path, default, breakage, message):
    card, _ = default
    bundle = bundle_copy(tmp_path)
    data = json.loads(card.path.read_text())
    write_card(bundle, {**data, "format_version": 2} if breakage == "version" else data, card.check.prototypes)
    if breakage == "pickle":
        np.save(bundle / EMBEDDINGS, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    elif breakage == "shape":
        np.save(bundle / EMBEDDINGS, np.zeros((96, 10), np.float16))
    elif breakage == "missing":
        (bundle / CARD).unlink()
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_card(bundle)
    result = info(bundle)
    assert result.exit_code == 1 and result.stderr.startswith("gimdiff: error: ") and message in result.stderr


def test_info_on_a_folder_that_is_no_bundle(tmp_path):
    result = info(tmp_path)
    assert result.exit_code == 1 and "gimdiff_bundle.json: missing" in result.stderr


def test_write_card_keeps_the_rest_of_the_index(tmp_path, default):
    card, _ = default
    bundle = bundle_copy(tmp_path)
    before = json.loads((bundle / "gimdiff_bundle.json").read_text())
    write_card(bundle, json.loads(card.path.read_text()), None)  # no prototypes: the check is dropped
    after = json.loads((bundle / "gimdiff_bundle.json").read_text())
    assert after == {**before, "model_card": CARD} and not (bundle / EMBEDDINGS).exists()
    assert read_card(bundle).check is None and "prompt check: off (the card has no prompt check)" in info(bundle).stdout
    assert "model_card" not in bundle_settings(after)  # settings never name it: its files go with it or not at all


def test_an_onnx_export_carries_the_card_and_its_check(tmp_path, default):
    """`gimdiff export` of a torch bundle with a card: the ONNX bundle has the same card, check on."""
    pytest.importorskip("torch")
    from tiny_sd import write_tiny_sd
    from exporters.onnx import export_onnx
    from gimdiff_cli.models.init_model import init_model

    card, _ = default
    bundle, _ = init_model(write_tiny_sd(tmp_path / "sd", "sd21"), tmp_path / "torch", geometry_encoding="patch")
    write_card(bundle, json.loads(card.path.read_text()), card.check.prototypes, slot_templates=b'{"chair": []}')
    export_onnx(bundle, tmp_path / "onnx")
    copied = read_card(tmp_path / "onnx")
    assert copied is not None and copied.data == read_card(bundle).data
    assert (tmp_path / "onnx" / EMBEDDINGS).read_bytes() == (bundle / EMBEDDINGS).read_bytes()
    assert slot_templates(copied).read_bytes() == b'{"chair": []}'  # the layout goes with the model


def test_a_card_names_the_slot_templates_its_model_was_trained_in(tmp_path, default):
    """shape_quality lays its references out as the training set was: it finds the templates here."""
    card, _ = default
    bundle = bundle_copy(tmp_path)
    data = {k: v for k, v in json.loads(card.path.read_text()).items() if k != "layout"}
    write_card(bundle, data, None)
    assert slot_templates(read_card(bundle)) is None and "layout:" not in info(bundle).stdout  # no layout: packed
    write_card(bundle, {**data, "layout": {"kind": "packed"}}, None)
    assert slot_templates(read_card(bundle)) is None and "layout: packed atlas" in info(bundle).stdout
    write_card(bundle, data, None, slot_templates=b'{"mug": []}')
    slotted = read_card(bundle)
    assert slotted.data["layout"] == {"kind": "slots", "templates": SLOT_TEMPLATES}
    assert slot_templates(slotted) == bundle / SLOT_TEMPLATES and "layout: slots, one atlas layout" in info(bundle).stdout
    (bundle / SLOT_TEMPLATES).unlink()
    with pytest.raises(InputError, match="its layout names slots.json, which is missing"):
        slot_templates(read_card(bundle))
    write_card(bundle, {**data, "layout": {"kind": "slots"}}, None)  # slots without a file
    result = info(bundle)
    assert result.exit_code == 1 and "model_card.json: layout is" in result.stderr


def test_info_json_on_a_gim_is_unchanged(tmp_path):
    from conftest import REPO

    facts = json.loads(info(REPO / "examples" / "mushroom.npz", "--json").stdout)
    assert facts["kind"] == "geometry image" and "model_card" not in facts


def test_generate_warns_in_one_line_for_a_prompt_it_does_not_know(tmp_path):
    """As a user meets it: the object is still made, and stderr says why it will be rough."""
    warned = CliRunner().invoke(main, ["generate", "a fire-breathing dragon", "-o", str(tmp_path / "d.glb"),
                                       "--steps", "2"])
    assert warned.exit_code == 0, warned.output
    lines = [line for line in warned.stderr.splitlines() if "unlike anything" in line]
    assert len(lines) == 1 and lines[0].startswith('gimdiff: warning: "a fire-breathing dragon"') and "chairs" in lines[0]
    assert (tmp_path / "d.glb").is_file()
    known = CliRunner().invoke(main, ["generate", "a red wooden chair", "-o", str(tmp_path / "c.glb"), "--steps", "2"])
    assert known.exit_code == 0 and "unlike anything" not in known.stderr and "warning" not in known.stderr
    empty = CliRunner().invoke(main, ["generate", " ", "-o", str(tmp_path / "e.glb"), "--steps", "2"])
    assert empty.exit_code == 0 and (tmp_path / "e.glb").is_file()
    assert [line for line in empty.stderr.splitlines() if "warning" in line] == [
        "gimdiff: warning: the prompt is empty: an unconditional sample, of any category the model knows"]


def test_card_lines_count_the_stages_of_every_run_a_fine_tune_came_from():
    from gimdiff_cli.model_card import card_lines

    first = {"stages": [{"kind": "pair"}] * 5, "total_steps": 19100, "seed": 0}
    tuned = {"objects": 12, "captions": 40, "distinct_captions": 30, "stages": [{"kind": "albedo_vae"}],
             "total_steps": 3000, "start_bundle_training": first}
    assert any(line.endswith("; 6 stages, 22100 steps in 2 runs") for line in card_lines({"training": tuned}))
    one = {**first, "objects": 12, "captions": 40, "distinct_captions": 30}
    assert any(line.endswith("; 5 stages, 19100 steps") for line in card_lines({"training": one}))
