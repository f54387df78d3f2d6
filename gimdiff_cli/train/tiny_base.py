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


def write_tiny_sd(path: str | Path, seed: int = 0) -> Path:
    """Write the tiny SD-shaped folder at `path` (replacing its components) and return the path."""
    import torch
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    path = Path(path)
    torch.manual_seed(seed)
    unet = UNet2DConditionModel(
        sample_size=16, in_channels=4, out_channels=4, layers_per_block=1,
        block_out_channels=(32, 64), down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), cross_attention_dim=CONTEXT_WIDTH,
        attention_head_dim=(2, 4), norm_num_groups=8, use_linear_projection=True,
    )
    vae = AutoencoderKL(
        in_channels=3, out_channels=3, latent_channels=4, block_out_channels=(16, 32),
        down_block_types=("DownEncoderBlock2D",) * 2, up_block_types=("UpDecoderBlock2D",) * 2,
        norm_num_groups=8, sample_size=32,
    )
    write_tiny_tokenizer(path / "tokenizer")
    vocab = json.loads((path / "tokenizer" / "vocab.json").read_text())
    text = CLIPTextModel(CLIPTextConfig(
        vocab_size=len(vocab), hidden_size=CONTEXT_WIDTH, intermediate_size=64, num_hidden_layers=2,
        num_attention_heads=4, max_position_embeddings=77, projection_dim=CONTEXT_WIDTH,
        bos_token_id=0, eos_token_id=1, pad_token_id=1))
    sched = DDIMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012,
                          prediction_type="v_prediction", rescale_betas_zero_snr=True,
                          timestep_spacing="trailing", clip_sample=False, set_alpha_to_one=False)
    unet.save_pretrained(path / "unet")
    vae.save_pretrained(path / "vae")
    from transformers.utils import logging as hf_logging

    bar = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()  # library code prints nothing
    try:
        text.save_pretrained(path / "text_encoder")
    finally:
        if bar:
            hf_logging.enable_progress_bar()
    sched.save_pretrained(path / "scheduler")
    (path / "model_index.json").write_text(json.dumps({
        "_class_name": "StableDiffusionPipeline", "_diffusers_version": "0.43.0",
        "unet": ["diffusers", "UNet2DConditionModel"], "vae": ["diffusers", "AutoencoderKL"],
        "text_encoder": ["transformers", "CLIPTextModel"], "tokenizer": ["transformers", "CLIPTokenizer"],
        "scheduler": ["diffusers", "DDIMScheduler"]}, indent=2))
    return path
