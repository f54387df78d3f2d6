"""A lossless geometry encoding: space-to-depth patches of model-space positions and the mask.

The paper encodes geometry images with a VAE (section 3.1), a choice made for 768 px, where a
pixel is a small share of a part. At the default model's 64 px a VAE that is trainable on a CPU
moves positions by about one neighbour spacing, as thick as a chair leg (issue 14), so the two
sides of a thin part cross. This codec loses nothing instead:

    encode: (B, G + 1, H, W) -> (B, (G + 1) p^2, H / p, W / p)   pixel_unshuffle, after padding
    decode: the inverse                                          pixel_shuffle

| latent channel          | content                                                            |
|-------------------------|--------------------------------------------------------------------|
| c p^2 + i p + j         | channel c of pixel (i, j) of the p x p patch (torch's pixel_unshuffle order) |
| c < G                   | model-space position (docs/format.md), chart positions padded outward |
| c = G                   | chart mask, +1 inside and -1 outside (decoded as > 0)              |

With p equal to the albedo VAE's factor the latents stay pixel-aligned with the albedo latents,
which the Collaborative Control exchange needs (one token per latent pixel in both streams).

**Padding.** Outside the mask, positions are filled from the chart pixels around them, `pad`
rings outward (each ring the mean of its valid 3x3 neighbours, as texture padding does), then 0.
A diffusion model that grows a chart by a pixel then grows it in place, continuing the surface,
instead of reaching for an arbitrary background value: the VAE's failure mode of a pixel wrongly
marked inside getting a position from nowhere (a long face) has no target to learn here.

**No posterior.** `encode` returns a DiagonalGaussianDistribution with zero std (diffusers'
`deterministic=True`), so training code written for a VAE (posterior mean + std x eps) runs
unchanged and draws exactly the encoding. Positions lie in [-1, 1] and the mask is +-1, the
range pixel-space diffusion models use; `scaling_factor` (1 unless `init-model --geometry-scale`
sets it) multiplies them before diffusion, as a VAE's does. Below 1 it lowers the patches'
signal-to-noise ratio at every timestep by its square (input scaling, Chen 2023, "On the
importance of noise scheduling for diffusion models"): a 4x4 patch of a smooth surface is so
redundant that at scale 1 a chart layout is still legible at t = 900 of 1000 (one call on a
noised real GIM recovers its mask at IoU 0.69), the second of 20 sampling steps
(docs/default-model.md).

The model that denoises these latents predicts the clean sample (x0), not v: for patches of
pixels, v-prediction learned nothing usable in a prototype, x0-prediction did (issue 14; Li and
He 2025, "Back to Basics"). The bundle records it as `latents.geometry_prediction = "sample"`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from diffusers.configuration_utils import ConfigMixin, register_to_config
from diffusers.models.autoencoders.vae import DecoderOutput, DiagonalGaussianDistribution
from diffusers.models.modeling_outputs import AutoencoderKLOutput
from diffusers.models.modeling_utils import ModelMixin

ENCODING = "patch"  # the config's "encoding", how bundles tell this codec from an AutoencoderKL


class PatchGeometryCodec(ModelMixin, ConfigMixin):
    """Space-to-depth geometry codec with the AutoencoderKL interface gimdiff uses
    (`encode(x).latent_dist`, `decode(z).sample`, `config.scaling_factor`, `config.shift_factor`,
    `config.latent_channels`, `config.in_channels`). No parameters."""

    config_name = "config.json"

    @register_to_config
    def __init__(self, in_channels: int = 5, patch_size: int = 4, pad: int = 4, scaling_factor: float = 1.0,
                 shift_factor: float = 0.0, encoding: str = ENCODING, latent_channels: int | None = None,
                 out_channels: int | None = None):
        super().__init__()
        if in_channels < 2 or patch_size < 1 or pad < 0:
            raise ValueError(f"in_channels={in_channels} (want >= 2: positions + mask), patch_size={patch_size} "
                             f"(want >= 1), pad={pad} (want >= 0)")
        want = in_channels * patch_size**2
        if latent_channels not in (None, want) or out_channels not in (None, in_channels):
            raise ValueError(f"latent_channels={latent_channels}, out_channels={out_channels}: a {patch_size}x"
                             f"{patch_size} patch codec of {in_channels} channels has {want} and {in_channels}")
        self.register_to_config(latent_channels=want, out_channels=in_channels)

    @property
    def scale_factor(self) -> int:
        return int(self.config.patch_size)

    def enable_gradient_checkpointing(self) -> None:  # nothing to checkpoint; keeps the VAE interface
        pass

    def disable_gradient_checkpointing(self) -> None:
        pass

    def encode(self, x: torch.Tensor, return_dict: bool = True):
        """x: (B, G + 1, H, W) model-space positions and the +-1 mask, H and W multiples of p ->
        AutoencoderKLOutput whose latent_dist has mean (B, (G + 1) p^2, H / p, W / p), std 0."""
        p = int(self.config.patch_size)
        if x.ndim != 4 or x.shape[1] != self.config.in_channels or x.shape[2] % p or x.shape[3] % p:
            raise ValueError(f"x has shape {tuple(x.shape)}, want (B, {self.config.in_channels}, H, W) with H, W "
                             f"multiples of {p}")
        inside = (x[:, -1:] > 0).to(x.dtype)
        positions = pad_positions(x[:, :-1], inside, int(self.config.pad))
        z = F.pixel_unshuffle(torch.cat([positions, x[:, -1:]], dim=1), p)
        dist = DiagonalGaussianDistribution(torch.cat([z, torch.zeros_like(z)], dim=1), deterministic=True)
        return AutoencoderKLOutput(latent_dist=dist) if return_dict else (dist,)

    def decode(self, z: torch.Tensor, return_dict: bool = True):
        """z: (B, (G + 1) p^2, h, w) -> DecoderOutput with sample (B, G + 1, h p, w p)."""
        if z.ndim != 4 or z.shape[1] != self.config.latent_channels:
            raise ValueError(f"z has shape {tuple(z.shape)}, want (B, {self.config.latent_channels}, h, w)")
        image = F.pixel_shuffle(z, int(self.config.patch_size))
        return DecoderOutput(sample=image) if return_dict else (image,)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(x).latent_dist.mean).sample


def pad_positions(positions: torch.Tensor, inside: torch.Tensor, rings: int) -> torch.Tensor:
    """Fill `rings` pixel rings around the charts with the mean of their valid 3x3 neighbours.

    positions: (B, G, H, W) model space; inside: (B, 1, H, W) {0, 1}. Pixels inside keep their
    values exactly; pixels beyond the last ring are 0. A ring pixel between two charts takes the
    mean of both (it lies in a gap, where only a mask error would read it)."""
    valid = inside
    out = positions * inside
    for _ in range(rings):
        total = F.avg_pool2d(out, 3, stride=1, padding=1, divisor_override=1)
        count = F.avg_pool2d(valid, 3, stride=1, padding=1, divisor_override=1)
        ring = (count > 0).to(out.dtype) * (1 - valid)
        out = out + ring * total / count.clamp_min(1)
        valid = valid + ring
    return out


def is_patch_config(config) -> bool:
    """True for a PatchGeometryCodec config (a dict or diffusers FrozenDict)."""
    return dict(config).get("encoding") == ENCODING


def geometry_codec_from_config(config: dict):
    """The geometry component of a bundle from its config.json: this codec or an AutoencoderKL."""
    if is_patch_config(config):
        return PatchGeometryCodec.from_config(config)
    from diffusers import AutoencoderKL

    return AutoencoderKL.from_config(config)
