"""A pretrained sentence encoder on onnxruntime: prompts -> (B, 1 + max_length, width) context.

numpy, onnxruntime and tokenizers only (the last two imported when an encoder is opened), so the
default model understands free-form prompts on the base install. The folder is written by
`python tools/export_sentence.py` (from sentence-transformers/all-MiniLM-L6-v2):

    text_encoder/
      model.onnx       BertModel: input_ids, attention_mask (B, T) int64 -> last_hidden_state (B, T, width)
      tokenizer.json   the model's own `tokenizers` pipeline (BERT uncased WordPiece, [CLS] ... [SEP])
      config.json      SentenceConfig below: {"kind": "sentence-onnx", "max_length": 32, "width": 384, ...}

The context the UNets cross-attend to, per prompt:

| row          | content                                                                      |
|--------------|------------------------------------------------------------------------------|
| 0            | mean-pooled, L2-normalised sentence embedding (as sentence-transformers) x sentence_scale |
| 1 .. n       | last hidden state of token i - 1: [CLS], the prompt's word pieces, [SEP]     |
| n + 1 .. L   | exactly 0 (padding; L = max_length, n = min(tokens of the prompt, L))         |

The model runs once per batch on up to `pool_max_length` tokens (sentence-transformers'
max_seq_length), so row 0 is the sentence embedding of the whole prompt even when the token rows
are cut to `max_length`; a cut prompt's last token row is then a word piece, not [SEP].
"""

from __future__ import annotations

import math
import os
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from gimdiff_cli.errors import InputError
from gimdiff_cli.jsonfile import read_json_object

KIND = "sentence-onnx"
MODEL, TOKENIZER, CONFIG = "model.onnx", "tokenizer.json", "config.json"
INPUTS, OUTPUT = ("input_ids", "attention_mask"), "last_hidden_state"


def folder_kind(text_dir: str | os.PathLike) -> str:
    """A text encoder folder's kind: KIND when its config.json says so, else "clip" (a
    transformers CLIP config, which has no "kind", or an exported CLIP graph, which has no
    config.json). Torch-free, for both backends."""
    path = Path(text_dir) / CONFIG
    if not path.is_file():
        return "clip"
    kind = read_json_object(path).get("kind", "clip")
    if kind not in ("clip", KIND):
        raise InputError(f"{path}: text encoder kind {kind!r} (want clip or {KIND})")
    return kind


@dataclass(frozen=True)
class SentenceConfig:
    """config.json of an encoder folder; unknown keys are refused so a typo cannot pass silently."""

    max_length: int           # token rows after the sentence row (prompts are cut or padded to it)
    width: int                # the model's hidden size (384 for MiniLM-L6)
    sentence_scale: float     # row 0 = unit sentence vector x this: ~ the median token-state norm, so
                              # neither kind of row dominates the UNets' attention logits
    pool_max_length: int      # tokens the sentence embedding sees (sentence-transformers' max_seq_length)
    kind: str = KIND
    pooling: str = "mean"     # the only pooling implemented (all-MiniLM-L6-v2's 1_Pooling)
    source: str = ""          # where the weights came from, and their licence: for the model card
    license: str = ""
    source_sha256: dict = field(default_factory=dict)  # file name -> sha256 of the source files
    quantization: str = "none"                         # "none" or how the weights were quantised
    checks: dict = field(default_factory=dict)         # the exporter's verification results

    @classmethod
    def from_dict(cls, d: dict, path: Path) -> SentenceConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise InputError(f"{path}: unknown keys {', '.join(unknown)}")
        missing = sorted(f.name for f in fields(cls)
                         if f.name not in d and f.default is MISSING and f.default_factory is MISSING)
        if missing:
            raise InputError(f"{path}: missing keys {', '.join(missing)}")
        if d.get("kind", KIND) != KIND:
            raise InputError(f"{path}: kind is {d['kind']!r}, want {KIND!r}")
        if d.get("pooling", "mean") != "mean":
            raise InputError(f"{path}: pooling is {d['pooling']!r}; only 'mean' is implemented")
        for key in ("max_length", "width", "pool_max_length"):
            if not isinstance(d[key], int) or isinstance(d[key], bool) or d[key] < 1:
                raise InputError(f"{path}: {key} is {d[key]!r}, want a positive integer")
        scale = d["sentence_scale"]
        if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not math.isfinite(scale) or scale <= 0:
            raise InputError(f"{path}: sentence_scale is {scale!r}, want a positive number")
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)


def mean_pool(hidden: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """hidden (B, T, W) float32, mask (B, T) 0/1 -> (B, W) float32: the mean over real tokens,
    as sentence-transformers' Pooling(mean) (a count clamped at 1e-9, so an all-padding row is 0)."""
    m = mask[..., None].astype(hidden.dtype)
    return (hidden * m).sum(1) / np.maximum(m.sum(1), 1e-9)


def l2_normalise(x: np.ndarray) -> np.ndarray:
    """(B, W) -> (B, W) of unit L2 norm, as torch.nn.functional.normalize (eps 1e-12)."""
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def context_rows(hidden: np.ndarray, mask: np.ndarray, max_length: int, sentence_scale: float) -> np.ndarray:
    """hidden (B, T, W) float32 and mask (B, T) -> context (B, 1 + max_length, W) float32: the
    scaled sentence embedding, then the token states cut or zero-padded to max_length (module
    docstring's table)."""
    b, t, w = hidden.shape
    out = np.zeros((b, 1 + max_length, w), np.float32)
    out[:, 0] = l2_normalise(mean_pool(hidden, mask)) * np.float32(sentence_scale)
    n = min(t, max_length)
    out[:, 1:1 + n] = hidden[:, :n] * mask[:, :n, None]  # padding positions carry states: zero them
    return out


def load_tokenizer(path: Path, max_length: int):
    """tokenizer.json as a `tokenizers.Tokenizer` that cuts to max_length tokens (special tokens
    included) and pads a batch to its longest prompt with the file's pad id (0 if it has none)."""
    from tokenizers import Tokenizer

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: missing")
    try:
        tokenizer = Tokenizer.from_file(str(path))
    except Exception as e:  # tokenizers raises plain Exception on bad JSON
        raise InputError(f"{path}: not a tokenizers file ({str(e).splitlines()[0][:300]})") from None
    # The shipped file pads to a fixed 128 and cuts at 128: replace both with this encoder's choice.
    pad = tokenizer.padding or {}
    tokenizer.enable_truncation(max_length)
    tokenizer.enable_padding(pad_id=pad.get("pad_id", 0), pad_token=pad.get("pad_token", "[PAD]"))
    return tokenizer


class SentenceEncoder:
    """An encoder folder (module docstring) opened as an onnxruntime session.

    width: the model's hidden size; tokens = 1 + max_length context rows per prompt."""

    def __init__(self, folder: str | os.PathLike, device: str = "cpu", threads: int | None = None) -> None:
        import onnxruntime as ort

        from gimdiff_cli.runtime.onnx_session import open_session, pick_providers

        self.path = Path(folder)
        if not self.path.is_dir():
            raise InputError(f"{self.path}: not a folder (want a sentence encoder: {MODEL}, {TOKENIZER}, {CONFIG})")
        config_path = self.path / CONFIG
        self.config = SentenceConfig.from_dict(read_json_object(config_path), config_path)
        self.width, self.max_length = self.config.width, self.config.max_length
        self.tokens = 1 + self.max_length
        self.sentence_scale = float(self.config.sentence_scale)
        self._tokenizer = load_tokenizer(self.path / TOKENIZER, self.config.pool_max_length)
        model = self.path / MODEL
        if not model.is_file():
            raise InputError(f"{model}: missing")
        try:
            self._session = open_session(model, pick_providers(device, ort.get_available_providers()), threads)
        except InputError:  # a bad $GIMDIFF_ORT_* setting says so itself
            raise
        except Exception as e:  # onnxruntime raises its own exception types, one per failure kind
            raise InputError(f"{model}: onnxruntime cannot load it ({str(e).splitlines()[0][:300]})") from None
        inputs = sorted(i.name for i in self._session.get_inputs())
        output = self._session.get_outputs()[0]
        width = output.shape[-1]  # an int, or a name/None where the export left it dynamic
        if inputs != sorted(INPUTS) or output.name != OUTPUT or (isinstance(width, int) and width != self.width):
            raise InputError(f"{model}: has inputs {', '.join(inputs)} and output {output.name} {output.shape}; "
                             f"want {', '.join(INPUTS)} -> {OUTPUT} (B, T, {self.width}) ({config_path.name})")

    def hidden_states(self, prompts: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """prompts -> last hidden states (B, T, width) float32 and attention mask (B, T) int64, with
        T the batch's longest prompt in tokens (at most pool_max_length)."""
        encodings = self._tokenizer.encode_batch(list(prompts))
        ids = np.array([e.ids for e in encodings], np.int64)
        mask = np.array([e.attention_mask for e in encodings], np.int64)
        (hidden,) = self._session.run([OUTPUT], {"input_ids": ids, "attention_mask": mask})
        return hidden.astype(np.float32, copy=False), mask

    def encode(self, prompts: list[str]) -> np.ndarray:
        """prompts (B,) -> context (B, 1 + max_length, width) float32 (module docstring's table).
        "" is a valid prompt (classifier-free guidance's unconditional one): [CLS] [SEP]."""
        if isinstance(prompts, str):
            raise TypeError("encode() takes a list of prompts, not one string")
        if not prompts:
            return np.zeros((0, self.tokens, self.width), np.float32)
        return context_rows(*self.hidden_states(prompts), self.max_length, self.sentence_scale)
