"""IP-Adapter (Ye et al. 2023) on the frozen base: a style image steers the albedo.

Reads the diffusers/h94 layout from local files only:

    ip-adapter_sd15.safetensors     flat keys "image_proj.*" and "ip_adapter.*"
    image_encoder/                  config.json + model.safetensors (CLIPVisionModelWithProjection)

(the encoder folder is found next to the weights file or one level up, or given explicitly).
The geometry branch has no cross-attention, so the adapter acts on the base alone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from gimdiff_cli.errors import InputError
from gimdiff_cli.models.weights import load_weights, read_config

CLIP_MEAN = np.array([0.48145466, 0.4578275, 0.40821073], np.float32)
CLIP_STD = np.array([0.26862954, 0.26130258, 0.27577711], np.float32)


def read_ip_adapter(weights: Path) -> dict:
    """The adapter's safetensors as {"image_proj": {...}, "ip_adapter": {...}}."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    weights = Path(weights)
    if not weights.is_file() or weights.suffix != ".safetensors":
        raise InputError(f"{weights}: want an IP-Adapter .safetensors file")
    try:
        flat = load_file(str(weights))
    except (SafetensorError, OSError) as e:
        raise InputError(f"{weights}: not a readable safetensors file ({e})") from None
    nested: dict[str, dict] = {"image_proj": {}, "ip_adapter": {}}
    for key, value in flat.items():
        head, _, rest = key.partition(".")
        if head not in nested:
            raise InputError(f"{weights}: unexpected tensor {key!r} (want image_proj.* and ip_adapter.*)")
        nested[head][rest] = value
    if not nested["image_proj"] or not nested["ip_adapter"]:
        raise InputError(f"{weights}: holds no {'image_proj' if not nested['image_proj'] else 'ip_adapter'} tensors")
    return nested


def find_image_encoder(weights: Path, given: Path | None = None) -> Path:
    candidates = [given] if given else [Path(weights).parent / "image_encoder", Path(weights).parent.parent / "image_encoder"]
    for c in candidates:
        if c is not None and (c / "config.json").is_file():
            return c
    raise InputError(f"{candidates[0]}: no image encoder (want config.json + model.safetensors of a CLIP vision model)")


class ImageEncoder:
    """CLIPVisionModelWithProjection with CLIP's own preprocessing (resize, centre crop, normalise)."""

    def __init__(self, folder: Path, device: str, dtype: torch.dtype) -> None:
        from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

        config = {k: v for k, v in read_config(folder).items() if not k.startswith("_")}
        model = CLIPVisionModelWithProjection(CLIPVisionConfig(**config))
        load_weights(model, folder)
        self.model = model.to(device=device, dtype=dtype).eval().requires_grad_(False)
        self.size = int(model.config.image_size)

    def pixels(self, image_path: Path) -> torch.Tensor:
        from PIL import Image, UnidentifiedImageError

        try:
            img = Image.open(image_path).convert("RGB")
        except (OSError, UnidentifiedImageError) as e:
            raise InputError(f"{image_path}: cannot read as an image ({e})") from None
        scale = self.size / min(img.size)
        img = img.resize((max(self.size, round(img.width * scale)), max(self.size, round(img.height * scale))),
                         Image.BICUBIC)
        left, top = (img.width - self.size) // 2, (img.height - self.size) // 2
        arr = np.asarray(img.crop((left, top, left + self.size, top + self.size)), np.float32) / 255.0
        arr = (arr - CLIP_MEAN) / CLIP_STD
        return torch.from_numpy(arr.transpose(2, 0, 1))[None]

    @torch.no_grad()
    def embed(self, image_path: Path) -> torch.Tensor:
        """-> (1, 1, projection_dim) image embeddings, as diffusers' IP-Adapter pipelines pass them."""
        p = self.pixels(image_path).to(self.model.device, self.model.dtype)
        return self.model(pixel_values=p).image_embeds[:, None]
