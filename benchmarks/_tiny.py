"""A small random Stable-Diffusion-shaped folder for benchmarks: big enough that the UNet's compute
dominates a sampling step, small enough to build in seconds (no downloads).

Like tests/tiny_sd.py's "sd21" style (zero-SNR v-prediction, linear projections, a CLIP BPE
vocabulary of single characters), with wider blocks: UNet block_out_channels (64, 128), two layers
per block, cross-attention in both levels, 64-d context; VAE (32, 64) (factor 2).
"""

from __future__ import annotations

import json
import string
from pathlib import Path


def write_bench_sd(path: Path, unet_channels=(64, 128), sample_size: int = 32, context: int = 64, seed: int = 0) -> Path:
    """Write the folder at `path` (diffusers layout); the default resolution is 2 * sample_size."""
    import torch
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    torch.manual_seed(seed)
    path = Path(path)
    levels = len(unet_channels)
    unet = UNet2DConditionModel(
        sample_size=sample_size, in_channels=4, out_channels=4, layers_per_block=2,
        block_out_channels=tuple(unet_channels), down_block_types=("CrossAttnDownBlock2D",) * levels,
        up_block_types=("CrossAttnUpBlock2D",) * levels, cross_attention_dim=context,
        attention_head_dim=tuple(c // 32 for c in unet_channels), norm_num_groups=32, use_linear_projection=True,
    )
    vae = AutoencoderKL(
        in_channels=3, out_channels=3, latent_channels=4, block_out_channels=(32, 64),
        down_block_types=("DownEncoderBlock2D",) * 2, up_block_types=("UpDecoderBlock2D",) * 2,
        norm_num_groups=16, sample_size=2 * sample_size,
    )
    tok = path / "tokenizer"
    tok.mkdir(parents=True, exist_ok=True)
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in string.ascii_lowercase + string.digits + ",.'-!?":
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    (tok / "vocab.json").write_text(json.dumps(vocab))
    (tok / "merges.txt").write_text("#version: 0.2\n")
    special = {"bos_token": "<|startoftext|>", "eos_token": "<|endoftext|>", "unk_token": "<|endoftext|>",
               "pad_token": "<|endoftext|>"}
    (tok / "tokenizer_config.json").write_text(json.dumps({"model_max_length": 77, **special,
                                                           "tokenizer_class": "CLIPTokenizer"}))
    (tok / "special_tokens_map.json").write_text(json.dumps(special))
    text = CLIPTextModel(CLIPTextConfig(
        vocab_size=len(vocab), hidden_size=context, intermediate_size=4 * context, num_hidden_layers=4,
        num_attention_heads=4, max_position_embeddings=77, projection_dim=context,
        bos_token_id=0, eos_token_id=1, pad_token_id=1))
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
