"""A tiny, randomly initialised Stable-Diffusion-shaped folder to train from (no downloads).

`write_tiny_sd(path)` writes a diffusers-format folder: model_index.json, unet/, vae/,
text_encoder/, tokenizer/ (a real CLIP BPE vocabulary of single characters, so any lower-case
caption tokenises), scheduler/. It is shaped like the zero-SNR SD 2.1 fine-tunes the paper uses
(linear projections, per-block head counts, v-prediction, zero terminal SNR, trailing spacing),
only a few hundred thousand parameters strong. `gimdiff train` turns such a folder into a bundle
with `init-model`; its base UNet is the one a "base" stage trains from scratch (configs/tiny.yaml).
"""

from __future__ import annotations

import json
import string
from pathlib import Path

CONTEXT_WIDTH = 48  # text embedding width (SD 2.x uses 1024, SD 1.x 768)


def write_tiny_tokenizer(folder: Path) -> Path:
    """A CLIP tokenizer whose vocabulary is the single characters (and their end-of-word forms)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in string.ascii_lowercase + string.digits + ",.'-!?":
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    special = {"bos_token": "<|startoftext|>", "eos_token": "<|endoftext|>", "unk_token": "<|endoftext|>",
               "pad_token": "<|endoftext|>"}
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    (folder / "tokenizer_config.json").write_text(json.dumps(
        {"model_max_length": 77, "do_lower_case": True, "tokenizer_class": "CLIPTokenizer", **special}))
    (folder / "special_tokens_map.json").write_text(json.dumps(special))
    return folder


def write_tiny_sd(path: str | Path, seed: int = 0, *, style: str = "sd21", context: int | None = None,
                  unet_channels: tuple[int, ...] = (32, 64), layers_per_block: int = 1, all_cross_attention: bool = False,
                  vae_channels: tuple[int, ...] = (16, 32), text_layers: int = 2, sample_size: int = 16,
                  text_encoder: str | Path | None = None, head_width: int = 16) -> Path:
    """Write a tiny SD-shaped folder at `path` (replacing its components) and return the path.

    style "sd21": linear projections, per-block head counts, zero-SNR v-prediction (the default,
    and what `gimdiff train` trains from); "sd15": conv projections, one head width, epsilon
    prediction (as SD 1.5). `context` defaults to 48 (sd21) or 32 (sd15). The other arguments
    size the UNet (`all_cross_attention` puts cross-attention in every level; `head_width`
    channels per attention head), the VAE and the text encoder, for benchmarks that want compute
    to dominate. `text_encoder`: a sentence-onnx folder (text/encoders.py) to copy in as the
    pretrained text encoder instead of a random CLIP one (the default model's); the context width
    is then its width, and no tokenizer folder is written.
    """
    import torch
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel

    if style not in ("sd15", "sd21"):
        raise ValueError(f"style {style!r}: want sd15 or sd21")
    path = Path(path)
    torch.manual_seed(seed)
    if text_encoder is not None:
        from gimdiff_cli.text.sentence import SentenceConfig

        context = SentenceConfig.from_dict(json.loads((Path(text_encoder) / "config.json").read_text()),
                                           Path(text_encoder) / "config.json").width
    context = context or (CONTEXT_WIDTH if style == "sd21" else 32)
    levels = len(unet_channels)
    down = ("CrossAttnDownBlock2D",) * levels if all_cross_attention else ("CrossAttnDownBlock2D",) * (levels - 1) + ("DownBlock2D",)
    up = ("CrossAttnUpBlock2D",) * levels if all_cross_attention else ("UpBlock2D",) + ("CrossAttnUpBlock2D",) * (levels - 1)
    unet = UNet2DConditionModel(
        sample_size=sample_size, in_channels=4, out_channels=4, layers_per_block=layers_per_block,
        block_out_channels=tuple(unet_channels), down_block_types=down, up_block_types=up,
        cross_attention_dim=context, norm_num_groups=min(32, unet_channels[0] // 4),
        attention_head_dim=8 if style == "sd15" else tuple(max(1, c // head_width) for c in unet_channels),
        use_linear_projection=style == "sd21",
    )
    vae = AutoencoderKL(
        in_channels=3, out_channels=3, latent_channels=4, block_out_channels=tuple(vae_channels),
        down_block_types=("DownEncoderBlock2D",) * len(vae_channels), up_block_types=("UpDecoderBlock2D",) * len(vae_channels),
        norm_num_groups=min(32, vae_channels[0] // 2), sample_size=sample_size * 2 ** (len(vae_channels) - 1),
    )
    common = dict(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012, clip_sample=False,
                  set_alpha_to_one=False)
    if style == "sd21":
        sched = DDIMScheduler(prediction_type="v_prediction", rescale_betas_zero_snr=True,
                              timestep_spacing="trailing", **common)
    else:
        sched = DDIMScheduler(prediction_type="epsilon", **common)
    unet.save_pretrained(path / "unet")
    vae.save_pretrained(path / "vae")
    sched.save_pretrained(path / "scheduler")
    components = {"unet": ["diffusers", "UNet2DConditionModel"], "vae": ["diffusers", "AutoencoderKL"],
                  "scheduler": ["diffusers", "DDIMScheduler"]}
    if text_encoder is not None:
        import shutil

        shutil.rmtree(path / "text_encoder", ignore_errors=True)
        shutil.rmtree(path / "tokenizer", ignore_errors=True)
        shutil.copytree(text_encoder, path / "text_encoder")
        components["text_encoder"] = ["gimdiff", "SentenceEncoder"]
    else:
        _write_tiny_clip(path, context, text_layers)
        components.update(text_encoder=["transformers", "CLIPTextModel"], tokenizer=["transformers", "CLIPTokenizer"])
    (path / "model_index.json").write_text(json.dumps({
        "_class_name": "StableDiffusionPipeline", "_diffusers_version": "0.43.0", **components}, indent=2))
    return path


def _write_tiny_clip(path: Path, context: int, text_layers: int) -> None:
    """A random CLIP text encoder over the single-character tokenizer."""
    from transformers import CLIPTextConfig, CLIPTextModel

    write_tiny_tokenizer(path / "tokenizer")
    vocab = json.loads((path / "tokenizer" / "vocab.json").read_text())
    text = CLIPTextModel(CLIPTextConfig(
        vocab_size=len(vocab), hidden_size=context, intermediate_size=2 * context, num_hidden_layers=text_layers,
        num_attention_heads=4, max_position_embeddings=77, projection_dim=context,
        bos_token_id=0, eos_token_id=1, pad_token_id=1))
    from transformers.utils import logging as hf_logging

    bar = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()  # library code prints nothing
    try:
        text.save_pretrained(path / "text_encoder")
    finally:
        if bar:
            hf_logging.enable_progress_bar()
