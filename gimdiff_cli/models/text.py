"""Text encoders behind one small interface: `encode(prompts) -> (B, tokens, width)` embeddings.

`CLIPText` is a Stable Diffusion folder's own CLIP text encoder and tokenizer (SD 1.x: CLIP
ViT-L, 768-d; SD 2.x: OpenCLIP ViT-H, 1024-d), giving the last hidden state as SD's UNet expects.
The default model (issue 7) plugs its own encoder in behind the same interface.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import torch

from gimdiff_cli.errors import InputError
from gimdiff_cli.models.weights import load_weights, read_config


class TextEncoder(Protocol):
    width: int

    def encode(self, prompts: list[str]) -> torch.Tensor:
        """prompts -> (B, tokens, width) float embeddings on the encoder's device."""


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
