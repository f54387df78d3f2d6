"""Training loss for the albedo (base) VAE, for bases that come without a trained one.

A real Stable Diffusion base brings its own trained VAE, frozen like the rest of it. A tiny base
made from scratch (train/tiny_base.py, the embedded default model) has a random one, which a
`albedo_vae` stage trains before the base UNet learns its latents.

- Reconstruction: L1 on sRGB in [-1, 1], summed over channels, as SD's VAE recipe. Pixels inside
  a chart, or within `margin` pixels of one (bilinear texture lookups at chart edges read them),
  weigh 1; the rest of the atlas only `outside_weight`: extraction never reads it.
- KL: `posterior.kl()` with weight 1e-6, as geometry_vae_loss (same normalisation).
- No LPIPS or GAN: flat colours and simple patterns on small atlases need neither.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
import torch.nn.functional as F


class AlbedoVAELoss(NamedTuple):
    loss: torch.Tensor
    albedo: torch.Tensor
    kl: torch.Tensor


def albedo_vae_loss(recon: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, posterior: Any = None,
                    margin: int = 1, outside_weight: float = 0.1, kl_weight: float = 1e-6) -> AlbedoVAELoss:
    """recon, target: (B, 3, H, W) in [-1, 1]; mask: (B, 1, H, W), > 0 inside charts."""
    if recon.shape != target.shape or target.ndim != 4 or mask.shape != (target.shape[0], 1, *target.shape[2:]):
        raise ValueError(f"recon {tuple(recon.shape)}, target {tuple(target.shape)}, mask {tuple(mask.shape)}: "
                         "want (B, 3, H, W) twice and (B, 1, H, W)")
    b, _, h, w = target.shape
    pixels = b * h * w
    inside = (mask > 0).to(target.dtype)
    near = F.max_pool2d(inside, 2 * margin + 1, stride=1, padding=margin) if margin > 0 else inside
    weight = outside_weight + (1.0 - outside_weight) * near
    albedo = (weight * (recon - target).abs().sum(dim=1, keepdim=True)).sum() / pixels
    kl = recon.new_zeros(()) if posterior is None else kl_weight * posterior.kl().sum() / pixels
    return AlbedoVAELoss(albedo + kl, albedo, kl)
