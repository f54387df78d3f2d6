"""Tiny, randomly initialised Stable-Diffusion-shaped folders for the tests (no downloads).

`write_tiny_sd(path, style)`: style "sd15" (conv projections, one head width, 32-d context,
epsilon prediction, as SD 1.5) or "sd21" (linear projections, per-block head counts, 48-d context,
zero-SNR v-prediction, as the zero-SNR SD 2.1 fine-tunes the paper uses). The writer itself is
the library's (gimdiff_cli/train/tiny_base.py), which `gimdiff train` also uses.
"""

from __future__ import annotations

from pathlib import Path

from gimdiff_cli.train import tiny_base


def write_tiny_sd(path: Path, style: str = "sd15", seed: int = 0) -> Path:
    return tiny_base.write_tiny_sd(path, seed, style=style, sample_size=8)
