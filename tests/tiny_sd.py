"""Tiny, randomly initialised Stable-Diffusion-shaped folders written by the tests (no downloads).

`write_tiny_sd(path, style)` writes a diffusers-format folder: model_index.json, unet/, vae/,
text_encoder/, tokenizer/ (a real CLIP BPE vocabulary of single characters), scheduler/.
style "sd15": conv projections, int attention_head_dim, 32-d context, epsilon prediction (as SD 1.5).
style "sd21": linear projections, per-block head dims, 48-d context, zero-SNR v-prediction
(as the zero-SNR SD 2.1 fine-tunes the paper uses).
"""

from __future__ import annotations

import json
import string
from pathlib import Path

import torch


def tiny_tokenizer_files(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    chars = list(string.ascii_lowercase + string.digits + ",.'-!?")
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in chars:
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    (folder / "tokenizer_config.json").write_text(json.dumps({
        "model_max_length": 77, "bos_token": "<|startoftext|>", "eos_token": "<|endoftext|>",
        "unk_token": "<|endoftext|>", "pad_token": "<|endoftext|>", "do_lower_case": True,
        "tokenizer_class": "CLIPTokenizer"}))
    (folder / "special_tokens_map.json").write_text(json.dumps({
        "bos_token": "<|startoftext|>", "eos_token": "<|endoftext|>", "unk_token": "<|endoftext|>",
        "pad_token": "<|endoftext|>"}))


def write_tiny_sd(path: Path, style: str = "sd15", seed: int = 0) -> Path:
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    torch.manual_seed(seed)
    path = Path(path)
    context = 32 if style == "sd15" else 48
    unet = UNet2DConditionModel(
        sample_size=8, in_channels=4, out_channels=4, layers_per_block=1,
        block_out_channels=(32, 64), down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), cross_attention_dim=context,
        attention_head_dim=8 if style == "sd15" else (2, 4), norm_num_groups=8,
        use_linear_projection=style != "sd15",
    )
    vae = AutoencoderKL(
        in_channels=3, out_channels=3, latent_channels=4, block_out_channels=(16, 32),
        down_block_types=("DownEncoderBlock2D",) * 2, up_block_types=("UpDecoderBlock2D",) * 2,
        norm_num_groups=8, sample_size=16,
    )
    tiny_tokenizer_files(path / "tokenizer")
    vocab = json.loads((path / "tokenizer" / "vocab.json").read_text())
    text = CLIPTextModel(CLIPTextConfig(
        vocab_size=len(vocab), hidden_size=context, intermediate_size=64, num_hidden_layers=2,
        num_attention_heads=4, max_position_embeddings=77, projection_dim=context,
        bos_token_id=0, eos_token_id=1, pad_token_id=1))
    if style == "sd15":
        sched = DDIMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012,
                              prediction_type="epsilon", clip_sample=False, set_alpha_to_one=False)
    else:
        sched = DDIMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012,
                              prediction_type="v_prediction", rescale_betas_zero_snr=True,
                              timestep_spacing="trailing", clip_sample=False, set_alpha_to_one=False)
    unet.save_pretrained(path / "unet")
    vae.save_pretrained(path / "vae")
    text.save_pretrained(path / "text_encoder")
    sched.save_pretrained(path / "scheduler")
    (path / "model_index.json").write_text(json.dumps({
        "_class_name": "StableDiffusionPipeline", "_diffusers_version": "0.43.0",
        "unet": ["diffusers", "UNet2DConditionModel"], "vae": ["diffusers", "AutoencoderKL"],
        "text_encoder": ["transformers", "CLIPTextModel"], "tokenizer": ["transformers", "CLIPTokenizer"],
        "scheduler": ["diffusers", "DDIMScheduler"]}, indent=2))
    return path
