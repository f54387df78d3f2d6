"""A small random Stable-Diffusion-shaped folder for benchmarks: big enough that the UNet's compute
dominates a sampling step, small enough to build in seconds (no downloads).

The library's tiny writer (gimdiff_cli/train/tiny_base.py, zero-SNR v-prediction, linear
projections, a CLIP BPE vocabulary of single characters) with wider blocks: UNet (64, 128), two
layers per block, cross-attention in both levels, 64-d context, a 4-layer text encoder; VAE
(32, 64) (factor 2).
"""

from __future__ import annotations

from pathlib import Path

from gimdiff_cli.train.tiny_base import write_tiny_sd


def write_bench_sd(path: Path, unet_channels=(64, 128), sample_size: int = 32, context: int = 64, seed: int = 0) -> Path:
    """Write the folder at `path` (diffusers layout); the default resolution is 2 * sample_size."""
    return write_tiny_sd(path, seed, style="sd21", context=context, unet_channels=tuple(unet_channels),
                         layers_per_block=2, all_cross_attention=True, vae_channels=(32, 64), text_layers=4,
                         sample_size=sample_size)
