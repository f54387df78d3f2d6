"""Text encoders behind one small interface: `encode(prompts) -> (B, tokens, width)` embeddings.

`CLIPText` is a Stable Diffusion folder's own CLIP text encoder and tokenizer (SD 1.x: CLIP
ViT-L, 768-d; SD 2.x: OpenCLIP ViT-H, 1024-d), giving the last hidden state as SD's UNet expects.
`SentenceText` is the embedded default model's pretrained sentence encoder (all-MiniLM-L6-v2 as an
int8 ONNX graph, text/sentence.py), which runs in onnxruntime on both backends: one folder
(`model.onnx`, `tokenizer.json`, `config.json` with "kind": "sentence-onnx") serves as both the
text_encoder and the tokenizer component. `open_text_encoder` picks by that config.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import torch

from gimdiff_cli.errors import InputError
from gimdiff_cli.models.weights import load_weights, read_config
from gimdiff_cli.text.sentence import KIND as SENTENCE_KIND, folder_kind as text_kind

__all__ = ["SENTENCE_KIND", "CLIPText", "SentenceText", "TextEncoder", "open_text_encoder", "text_kind"]


class TextEncoder(Protocol):
    width: int

    def encode(self, prompts: list[str]) -> torch.Tensor:
        """prompts -> (B, tokens, width) float embeddings on the encoder's device."""


def open_text_encoder(text_dir: Path, tokenizer_dir: Path | None, device: str = "cpu",
                      dtype: torch.dtype = torch.float32) -> "CLIPText | SentenceText":
    """The text encoder a component folder holds (`text_kind`)."""
    if text_kind(text_dir) == SENTENCE_KIND:
        return SentenceText(text_dir, device=device, dtype=dtype)
    if tokenizer_dir is None:
        raise InputError(f"{text_dir}: a CLIP text encoder needs its tokenizer folder")
    return CLIPText.from_folders(text_dir, tokenizer_dir, device=device, dtype=dtype)


class SentenceText:
    """A sentence-onnx folder's encoder for torch callers: onnxruntime inside, torch tensors out.
    It is frozen by construction (no torch parameters); `folder` is what bundles copy."""

    def __init__(self, folder: Path, device: str = "cpu", dtype: torch.dtype = torch.float32) -> None:
        from gimdiff_cli.text.sentence import SentenceEncoder

        self.folder = Path(folder)
        self.encoder = SentenceEncoder(self.folder)
        self.width = int(self.encoder.width)
        self.tokens = int(self.encoder.tokens)
        self.device, self.dtype = device, dtype

    def encode(self, prompts: list[str]) -> torch.Tensor:
        """prompts -> (B, tokens, width) on the encoder's device and dtype."""
        return torch.from_numpy(self.encoder.encode(list(prompts))).to(device=self.device, dtype=self.dtype)


class CLIPText:
    """A CLIP text model and its tokenizer; prompts are padded or cut to 77 tokens."""

    max_length = 77

    def __init__(self, model, tokenizer) -> None:
        self.model = model.eval().requires_grad_(False)
        self.tokenizer = tokenizer
        self.width = int(model.config.hidden_size)

    @classmethod
    def from_folders(cls, text_dir: Path, tokenizer_dir: Path, device: str = "cpu",
                     dtype: torch.dtype = torch.float32) -> "CLIPText":
        from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

        config = read_config(text_dir)
        model = CLIPTextModel(CLIPTextConfig(**{k: v for k, v in config.items() if not k.startswith("_")}))
        load_weights(model, text_dir)
        for name in ("vocab.json", "merges.txt"):
            if not (Path(tokenizer_dir) / name).is_file():
                raise InputError(f"{Path(tokenizer_dir) / name}: missing")
        # transformers 5 ignores CLIPTokenizer(vocab_file=...) silently: load from the folder.
        tokenizer = CLIPTokenizer.from_pretrained(str(tokenizer_dir), local_files_only=True)
        tokenizer.model_max_length = cls.max_length  # unset configs come back as a huge integer
        return cls(model.to(device=device, dtype=dtype), tokenizer)

    @torch.no_grad()
    def encode(self, prompts: list[str]) -> torch.Tensor:
        ids = self.tokenizer(list(prompts), padding="max_length", max_length=self.max_length,
                             truncation=True, return_tensors="pt").input_ids
        return self.model(ids.to(self.model.device)).last_hidden_state
