"""Model cards (docs/bundle.md, "The model card"): what a bundle was trained on, and a check that
warns when a prompt is far from all of it. numpy only (onnxruntime through text/sentence.py when
`sentence_embedder` opens an encoder); no torch, so both backends use it.

    BUNDLE/model_card.json   name, description, resolution, defaults, training data, categories and
                             their colours, where it is documented, `prompt_check` (below)
    BUNDLE/model_card.npy    (K, D) float16, unit rows: the prompt check's prototypes
    BUNDLE/slots.json        the training set's slot templates (convert/slots.py), when it was laid
                             out in slots; the card's `layout` names them

The index names the card (`"model_card": "model_card.json"`); a bundle without that key has none.

**The prompt check.** A prompt's L2-normalised sentence embedding (from the text encoder the card
names: the bundle's own MiniLM for the default model) is compared with K prototypes, the spherical
k-means centres of each category's distinct training captions. Below `threshold` (cosine to the
nearest prototype) `prompt_warning` returns one line. The threshold is calibrated when the card is
made (`calibrate_check`): the training objects are split into folds, each fold's captions are
scored against prototypes made without it, and the threshold is the 1 % quantile of those scores,
so about 99 % of captions like the training ones pass (docs/default-model.md has the measured
rates on held-out and unrelated prompts). A bundle whose text encoder is not a sentence encoder
(CLIP) gets no check: a card for it has no `prompt_check`, and `prompt_warning` returns None.

Use, in `gimdiff generate` (the backend's context row 0 is the scaled sentence embedding, so no
second encoder is opened):

    from gimdiff_cli.model_card import prompt_warning, read_card, sentences_from_context

    card = read_card(bundle_dir)              # None when the bundle has no card
    line = prompt_warning(card, sentences_from_context(backend.encode_text), prompt)
    if line is not None:
        message(line)                         # gimdiff: warning: "..." is unlike anything ...
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from gimdiff_cli.errors import InputError
from gimdiff_cli.jsonfile import read_json_object

CARD, EMBEDDINGS = "model_card.json", "model_card.npy"
SLOT_TEMPLATES = "slots.json"  # as convert/slots.py names them in a data folder
LAYOUTS = ("packed", "slots")  # the card's layout.kind: `gimdiff convert`'s atlas, or convert/slots.py
FORMAT, FORMAT_VERSION = "gimdiff-model-card", 1
INDEX_KEY = "model_card"
# Spherical k-means centres per category: 8 x 12 categories x 384 x 2 bytes = 74 KB a bundle, and on
# held-out captions as good as keeping every distinct caption (docs/default-model.md).
PROTOTYPES = 96
FOLDS = 5
QUANTILE = 0.01  # share of held-out training-like captions the calibrated threshold may warn about
KNOWS_SHOWN = 12  # categories a warning names before "..."

EncodeSentences = Callable[[list[str]], np.ndarray]


@dataclass(frozen=True)
class TrainingObject:
    """One training object as the card counts it: its captions and, when known, its category and
    main colour (from synth's records)."""

    id: str
    captions: tuple[str, ...]
    category: str | None = None
    colour: str | None = None


@dataclass(frozen=True, eq=False)
class PromptCheck:
    """The prototypes (K, D) float32 with unit rows, and the cosine below which a prompt warns."""

    prototypes: np.ndarray
    threshold: float

    def scores(self, sentences: np.ndarray) -> np.ndarray:
        """(B, D) unit sentence embeddings -> (B,) float32 cosine to the nearest prototype."""
        return (np.asarray(sentences, np.float32) @ self.prototypes.T).max(axis=1)


@dataclass(frozen=True, eq=False)
class ModelCard:
    """A card as read from a bundle: the JSON (`data`), its prompt check (None when it has none or
    the bundle's text encoder is not the one it was made with: `check_note` says which)."""

    path: Path
    data: dict
    check: PromptCheck | None
    check_note: str = ""

    def knows(self) -> str:
        """What the model knows, for a warning: its categories' plurals, else example captions."""
        names = [c["plural"] for c in self.data.get("categories", [])]
        if not names:
            return "e.g. " + ", ".join(f'"{e}"' for e in self.data.get("examples", [])[:3])
        return ", ".join(names[:KNOWS_SHOWN]) + (", ..." if len(names) > KNOWS_SHOWN else "")

    def to_json(self) -> dict:
        """The card for `gimdiff info --json`: its file, its fields, whether the check is on."""
        out = {"file": str(self.path), **self.data, "prompt_check_active": self.check is not None}
        return out if self.check is not None else {**out, "prompt_check_note": self.check_note}


# -- reading and writing -----------------------------------------------------------------------


def read_card(bundle: str | os.PathLike) -> ModelCard | None:
    """The card the bundle's index names (None when it names none). A malformed card, or prototypes
    that do not fit the card's encoder, raise InputError naming the file."""
    from gimdiff_cli.bundle_index import read_index

    bundle = Path(bundle)
    index = read_index(bundle)
    name = index.get(INDEX_KEY)
    if name is None:
        return None
    path = bundle / str(name)
    data = read_json_object(path, missing=f"missing (named by {bundle / 'gimdiff_bundle.json'})")
    _validate(data, path)
    spec = data.get("prompt_check")
    if spec is None:
        return ModelCard(path, data, None, "the card has no prompt check")
    prototypes = load_prototypes(path.parent / spec["embeddings"], spec["encoder"]["width"])
    ours = encoder_identity(bundle / index["components"]["text_encoder"])
    if ours != spec["encoder"]:
        return ModelCard(path, data, None, f"the bundle's text encoder {ours} is not the one the check was made with")
    return ModelCard(path, data, PromptCheck(prototypes, float(spec["threshold"])))


def _validate(data: dict, path: Path) -> None:
    if data.get("format") != FORMAT:
        raise InputError(f"{path}: not a gimdiff model card (format {data.get('format')!r}, want {FORMAT!r})")
    version = data.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise InputError(f"{path}: model card version {version!r} is newer than this gimdiff reads ({FORMAT_VERSION})")
    layout = data.get("layout")
    if layout is not None and not (isinstance(layout, dict) and layout.get("kind") in LAYOUTS and
                                   (layout["kind"] != "slots" or isinstance(layout.get("templates"), str))):
        raise InputError(f"{path}: layout is {json.dumps(layout)[:80]}, want {{\"kind\": \"packed\"}} or "
                         f"{{\"kind\": \"slots\", \"templates\": FILE}}")
    for c in data.get("categories", []):
        if not isinstance(c, dict) or not isinstance(c.get("name"), str) or not isinstance(c.get("plural"), str):
            raise InputError(f"{path}: a category is {json.dumps(c)[:80]}, want an object with name and plural")
    spec = data.get("prompt_check")
    if spec is None:
        return
    threshold = spec.get("threshold") if isinstance(spec, dict) else None
    if not isinstance(threshold, (int, float)) or isinstance(threshold, bool) or not -1 <= threshold <= 1:
        raise InputError(f"{path}: prompt_check.threshold is {threshold!r}, want a cosine in [-1, 1]")
    encoder = spec.get("encoder")
    if not isinstance(spec.get("embeddings"), str) or not isinstance(encoder, dict) or \
            not isinstance(encoder.get("width"), int):
        raise InputError(f"{path}: prompt_check wants embeddings (a file name) and encoder (with width)")


def load_prototypes(path: Path, width: int) -> np.ndarray:
    """A .npy of (K, width) sentence embeddings (never pickles) -> (K, width) float32 unit rows."""
    if not path.is_file():
        raise InputError(f"{path}: missing (the model card's prompt check embeddings)")
    try:
        a = np.load(path, allow_pickle=False)
    except ValueError as e:  # not a .npy, or an object array (which would need a pickle)
        raise InputError(f"{path}: not a plain .npy array ({e})") from None
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] != width or a.dtype.kind != "f" or not np.isfinite(a).all():
        raise InputError(f"{path}: holds {a.dtype} {a.shape}, want finite floats (K, {width})")
    a = a.astype(np.float32)
    return a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)


def encoder_identity(text_dir: Path) -> dict:
    """What the check depends on in a text encoder folder: for a sentence encoder its kind, source,
    quantisation and width (the card stores the same dict); {"kind": "clip"} otherwise."""
    from gimdiff_cli.text.sentence import CONFIG, KIND, SentenceConfig, folder_kind

    if folder_kind(text_dir) != KIND:
        return {"kind": "clip"}
    config = SentenceConfig.from_dict(read_json_object(Path(text_dir) / CONFIG), Path(text_dir) / CONFIG)
    return {"kind": KIND, "source": config.source, "quantization": config.quantization, "width": config.width}


def write_card(bundle: str | os.PathLike, data: dict, prototypes: np.ndarray | None,
               slot_templates: bytes | None = None) -> Path:
    """Write the card (and its prototypes, when it has a check) into `bundle` and name it in the
    index, all atomically (the index last). `slot_templates`: the training set's slots.json
    (convert/slots.py), stored beside the card, whose layout then says slots; without them the
    card's layout is left as `data` has it. Returns the card's path."""
    from exporters.atomic import atomic_write_files
    from gimdiff_cli.bundle_index import INDEX

    bundle = Path(bundle)
    index = read_json_object(bundle / INDEX)
    files: dict[Path, bytes] = {}
    if prototypes is None:  # no check without its prototypes
        data = {k: v for k, v in data.items() if k != "prompt_check"}
    else:
        buffer = io.BytesIO()
        np.save(buffer, np.asarray(prototypes, np.float16), allow_pickle=False)
        files[bundle / EMBEDDINGS] = buffer.getvalue()
        data = {**data, "prompt_check": {**data["prompt_check"], "embeddings": EMBEDDINGS}}
    if slot_templates is not None:
        files[bundle / SLOT_TEMPLATES] = slot_templates
        data = {**data, "layout": {"kind": "slots", "templates": SLOT_TEMPLATES}}
    files[bundle / CARD] = (json.dumps(data, indent=2) + "\n").encode()
    files[bundle / INDEX] = json.dumps({**index, INDEX_KEY: CARD}, indent=2, sort_keys=True).encode()
    atomic_write_files(files)
    return bundle / CARD


def copy_card(src: str | os.PathLike, dst: str | os.PathLike) -> str | None:
    """Copy the card `src`'s index names (and its prototypes) into the folder `dst`, which is being
    written (an export: its index comes last, from the caller). Returns the index entry to give
    `dst` ("model_card.json"), or None when `src` has no card. A bad card raises InputError."""
    card = read_card(src)  # validated before it is copied
    if card is None:
        return None
    shutil.copyfile(card.path, Path(dst) / CARD)
    spec = card.data.get("prompt_check")
    if spec is not None:
        shutil.copyfile(card.path.parent / spec["embeddings"], Path(dst) / spec["embeddings"])
    templates = slot_templates(card)
    if templates is not None:
        shutil.copyfile(templates, Path(dst) / card.data["layout"]["templates"])
    return CARD


def slot_templates(card: ModelCard | None) -> Path | None:
    """The slot templates (convert/slots.py) the card's model was trained in, so that references
    can be laid out alike (benchmarks/shape_quality.py); None for a packed-atlas model or no card.
    Missing templates raise InputError naming the card."""
    layout = (card.data.get("layout") or {}) if card is not None else {}
    if layout.get("kind") != "slots":
        return None
    path = card.path.parent / layout["templates"]
    if not path.is_file():
        raise InputError(f"{card.path}: its layout names {path.name}, which is missing")
    return path


# -- the prompt check --------------------------------------------------------------------------


def prompt_warning(card: ModelCard | None, encode_sentences: EncodeSentences | None, prompt: str) -> str | None:
    """One line when `prompt` is far from every training caption (module docstring), else None.

    `encode_sentences(prompts)` -> (B, D) sentence embeddings (normalised here) from the encoder the
    card names: `sentences_from_context(backend.encode_text)` or `sentence_embedder(text_dir)`.
    None also when the card is None, has no active check, or the prompt is empty (the
    unconditional prompt is always fine)."""
    if card is None or card.check is None or encode_sentences is None or not prompt.strip():
        return None
    sentence = unit_rows(encode_sentences([prompt]))
    if sentence.shape != (1, card.check.prototypes.shape[1]):
        raise ValueError(f"encode_sentences gave {sentence.shape}, want (1, {card.check.prototypes.shape[1]})")
    if float(card.check.scores(sentence)[0]) >= card.check.threshold:
        return None
    shown = " ".join(prompt.split())
    shown = shown if len(shown) <= 60 else shown[:57] + "..."
    return (f'warning: "{shown}" is unlike anything this model was trained on (it knows {card.knows()}); '
            "expect a rough shape")


def unit_rows(x) -> np.ndarray:
    """(B, D) numpy or torch array -> (B, D) float32 numpy with unit rows (torch is never imported)."""
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy()
    x = np.asarray(x, np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def sentences_from_context(encode_text: Callable[[list[str]], object]) -> EncodeSentences:
    """A backend's `encode_text` (prompts -> (B, T, D) context) -> prompts -> (B, D) unit sentence
    embeddings: row 0 of a sentence encoder's context is the normalised embedding x a scale
    (text/sentence.py). Only meaningful for sentence encoders, which is what `read_card` checks."""
    return lambda prompts: unit_rows(encode_text(list(prompts))[:, 0])


def sentence_embedder(text_dir: str | os.PathLike) -> EncodeSentences:
    """An encoder folder (sentence-onnx) -> prompts -> (B, D) unit sentence embeddings, in batches of
    256 (opens an onnxruntime session)."""
    from gimdiff_cli.text.sentence import SentenceEncoder, l2_normalise, mean_pool

    encoder = SentenceEncoder(text_dir)

    def encode(prompts: list[str]) -> np.ndarray:
        out = [np.zeros((0, encoder.width), np.float32)]
        for i in range(0, len(prompts), 256):
            out.append(l2_normalise(mean_pool(*encoder.hidden_states(prompts[i:i + 256]))))
        return np.concatenate(out)

    return encode


# -- making a card -----------------------------------------------------------------------------


def spherical_kmeans(x: np.ndarray, k: int, seed: int = 0, iterations: int = 25) -> np.ndarray:
    """(N, D) unit rows -> (min(k, N), D) unit centres (cosine k-means, seeded start, fixed
    iterations, so a card is a function of its data)."""
    if k >= len(x):
        return x.copy()
    centres = x[np.random.default_rng(seed).choice(len(x), k, replace=False)].copy()
    for _ in range(iterations):
        nearest = (x @ centres.T).argmax(axis=1)
        for j in range(k):
            members = x[nearest == j]
            if len(members):  # an empty cluster keeps its centre
                centres[j] = members.sum(0) / max(float(np.linalg.norm(members.sum(0))), 1e-12)
    return centres


def prototypes_of(objects: Iterable[TrainingObject], embedding: dict[str, np.ndarray], total: int = PROTOTYPES,
                  seed: int = 0) -> np.ndarray:
    """Objects and caption -> unit embedding -> (K, D) prototypes: `total` split evenly over the
    categories (all objects one group when none is known), centres of each one's distinct captions."""
    groups: dict[str | None, set[str]] = {}
    for o in objects:
        groups.setdefault(o.category, set()).update(o.captions)
    per = max(1, total // len(groups))
    return np.concatenate([spherical_kmeans(np.stack([embedding[c] for c in sorted(caps)]), per, seed)
                           for _, caps in sorted(groups.items(), key=lambda g: str(g[0]))])


def calibrate_check(objects: list[TrainingObject], encode_sentences: EncodeSentences, encoder: dict,
                    total: int = PROTOTYPES, folds: int = FOLDS, quantile: float = QUANTILE,
                    seed: int = 0) -> tuple[np.ndarray, dict] | None:
    """-> (prototypes (K, D) float32 from every object, the card's `prompt_check` without its file
    name), or None with fewer than 2 captioned objects. The threshold: the `quantile` of the scores
    of each fold's captions against prototypes made from the other folds (module docstring),
    rounded down to 0.001."""
    objects = [o for o in objects if o.captions]
    if len(objects) < 2:
        return None
    captions = sorted({c for o in objects for c in o.captions})
    embedding = dict(zip(captions, unit_rows(encode_sentences(captions))))
    fold = np.empty(len(objects), int)
    fold[np.random.default_rng(seed).permutation(len(objects))] = np.arange(len(objects)) % min(folds, len(objects))
    scores = []
    for f in np.unique(fold):
        check = PromptCheck(prototypes_of([o for o, k in zip(objects, fold) if k != f], embedding, total, seed), 0.0)
        held = [c for o, k in zip(objects, fold) if k == f for c in sorted(set(o.captions))]
        scores.append(check.scores(np.stack([embedding[c] for c in held])))
    scores = np.concatenate(scores)
    threshold = math.floor(float(np.quantile(scores, quantile)) * 1000) / 1000
    prototypes = prototypes_of(objects, embedding, total, seed)
    return prototypes, {
        "method": "cosine to the nearest prototype (spherical k-means centres of the distinct training "
                  "captions, per category)",
        "encoder": encoder, "prototypes": int(len(prototypes)), "threshold": threshold,
        "calibration": {"folds": int(len(np.unique(fold))), "quantile": quantile, "held_out_captions": int(len(scores)),
                        "pass_rate": round(float(np.mean(scores >= threshold)), 4)},
    }


def plural(noun: str) -> str:
    """English plural of a category name: snowman -> snowmen, box -> boxes, chair -> chairs."""
    if noun.endswith("man"):
        return noun[:-3] + "men"
    if noun.endswith(("s", "x", "ch", "sh")):
        return noun + "es"
    if noun.endswith("y") and noun[-2:-1] not in "aeiou":
        return noun[:-1] + "ies"
    return noun + "s"


def describe_training(objects: list[TrainingObject], palette: dict[str, tuple[int, int, int]] | None = None,
                      order: Sequence[str] = ()) -> dict:
    """The card's data fields: `training` counts, `categories` (name, plural, objects, colours by
    count; in `order`, then in order of appearance), `colours` (palette sRGB of the colours seen)
    and `examples` (one caption per category, or the first objects' when no category is known)."""
    rank = {name: i for i, name in enumerate(order)}
    categories: dict[str, dict] = {}
    for o in sorted(objects, key=lambda o: rank.get(o.category, len(rank))):
        if o.category is None:
            continue
        c = categories.setdefault(o.category, {"name": o.category, "plural": plural(o.category), "objects": 0,
                                               "colours": {}, "example": o.captions[0] if o.captions else ""})
        c["objects"] += 1
        if o.colour:
            c["colours"][o.colour] = c["colours"].get(o.colour, 0) + 1
    for c in categories.values():
        c["colours"] = dict(sorted(c["colours"].items(), key=lambda kv: (-kv[1], kv[0])))
    seen = {name for c in categories.values() for name in c["colours"]}
    examples = [c.pop("example") for c in categories.values()] or [o.captions[0] for o in objects if o.captions][:6]
    return {
        "training": {"objects": len(objects), "captions": sum(len(o.captions) for o in objects),
                     "distinct_captions": len({c for o in objects for c in o.captions})},
        "categories": list(categories.values()),
        "colours": {name: list(rgb) for name, rgb in (palette or {}).items() if name in seen},
        "examples": examples,
    }


def card_document(objects: list[TrainingObject], index: dict, name: str, description: str, documentation: str,
                  palette: dict[str, tuple[int, int, int]] | None = None, order: Sequence[str] = ()) -> dict:
    """The card's JSON without its prompt check: who it is, the bundle's resolution and generation
    defaults and training summary (from its index `index`), and `describe_training`."""
    described = describe_training(objects, palette, order)
    trained = index.get("training", {})
    described["training"].update({k: trained[k] for k in ("stages", "total_steps", "seed", "start_bundle_training")
                                  if k in trained})
    defaults = index.get("defaults", {})
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "name": name, "description": description,
            "documentation": documentation, "resolution": defaults.get("resolution"), "defaults": defaults,
            **described}


# -- showing a card ----------------------------------------------------------------------------


def card_lines(card: dict) -> list[str]:
    """A card's JSON (`ModelCard.to_json()`) -> the lines `gimdiff info` prints under it."""
    t = card.get("training", {})
    runs = [t]  # a fine-tune's summary holds its start bundle's, and so on down to the first run
    while isinstance(runs[-1].get("start_bundle_training"), dict):
        runs.append(runs[-1]["start_bundle_training"])
    steps = ""
    if all("stages" in r and "total_steps" in r for r in runs):
        steps = (f"; {sum(len(r['stages']) for r in runs)} stages, {sum(r['total_steps'] for r in runs)} steps"
                 + (f" in {len(runs)} runs" if len(runs) > 1 else ""))
    lines = [f"name: {card.get('name', '')}", f"description: {card.get('description', '')}",
             f"resolution: {card.get('resolution')} px",
             "defaults: " + ", ".join(f"{k} {v}" for k, v in card.get("defaults", {}).items()),
             f"trained on: {t.get('objects', '?')} objects, {t.get('captions', '?')} captions "
             f"({t.get('distinct_captions', '?')} distinct){steps}"]
    categories = card.get("categories", [])
    if categories:
        lines.append(f"categories ({len(categories)}):")
        lines += [f"  {c['name']}: {c.get('objects', '?')} objects; " + ", ".join(c.get("colours", {}))
                  for c in categories]
    if card.get("colours"):
        lines.append("colours: " + ", ".join(f"{n} {tuple(rgb)}" for n, rgb in card["colours"].items()))
    if card.get("examples"):
        lines.append("examples: " + "; ".join(card["examples"]))
    layout = card.get("layout") or {}
    if layout.get("kind") == "slots":
        lines.append(f"layout: slots, one atlas layout a category ({layout['templates']})")
    elif layout.get("kind") == "packed":
        lines.append("layout: packed atlas")
    lines.append(_check_line(card))
    lines.append(f"documentation: {card.get('documentation', '')}")
    return lines


def _check_line(card: dict) -> str:
    spec = card.get("prompt_check")
    if spec is None or not card.get("prompt_check_active", True):
        return f"prompt check: off ({card.get('prompt_check_note', 'the card has none')})"
    cal = spec.get("calibration", {})
    return (f"prompt check: warns below cosine {spec['threshold']} to the nearest of {spec.get('prototypes')} "
            f"caption prototypes ({spec['encoder'].get('source') or spec['encoder'].get('kind')}); "
            f"{cal.get('pass_rate', 0):.1%} of {cal.get('held_out_captions', '?')} held-out training captions pass")
