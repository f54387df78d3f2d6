"""The geometry VAE: an SD-style AutoencoderKL over model-space positions plus the chart mask.

GIMDiffusion section 3.1: "we add a channel to represent the multi-chart mask and modify the loss
function accordingly. Otherwise, we follow the VAE training procedure from StableDiffusion1.5".

| channel            | content (docs/format.md, "Model space")                       | range     |
|--------------------|---------------------------------------------------------------|-----------|
| 0 .. G-1           | positions in model space (`cossin`: G = 4, `angle`: G = 3)    | [-1, 1]   |
| G (the last one)   | chart mask: +1 inside a chart, -1 outside; decoded as `> 0`   | +-1       |

The architecture copies the base (SD) VAE's config, blocks and widths, changing only the in/out
channels (G + 1) and the latent channels, so both VAEs downsample by the same factor and the albedo
and geometry latents stay pixel-aligned (the two UNets exchange features per token).

Loss choices (`geometry_vae_loss`), and why:
- Positions: L1, as SD's VAE recipe, but only inside the target mask: background positions carry
  no information (extraction reads the mask) and fitting them would spend capacity on a constant.
- Mask: L1 on the +-1 channel by default (same space as the input, threshold 0, exactly zero for a
  perfect reconstruction); `mask_loss="bce"` reads the channel as a logit instead (BCE with
  logits, same threshold), for steeper gradients near the decision boundary.
- Boundaries: pixels within `boundary_radius` (2) px of a chart boundary, on either side, get weight
  `1 + boundary_weight` in both terms. The band is dilate(mask) and not erode(mask), both by a
  (2r+1)^2 max-pool; the image border is not a boundary. This is what keeps chart edges sharp:
  a smooth decoder otherwise blurs the mask edge and pulls edge positions toward the background.
  Only mask edges are seen: two charts that touch without a gap share no boundary here.
- KL: `posterior.kl()` (summed over latent elements), weight 1e-6 as in SD's KL-f8 recipe, with the
  same normalisation as LDM (reconstruction summed over channels, both divided by pixels).
- Left out: LPIPS (an ImageNet RGB network says nothing about positions) and the patch GAN (a
  training-loop concern; add it on top of this loss when training at scale).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
import torch.nn.functional as F

__all__ = ["GeometryVAELoss", "geometry_vae_loss", "make_geometry_vae", "vae_scale_factor"]

# The base VAE's scaling_factor (0.18215 for SD) normalises *its* latents; geometry latents need
# their own, measured after training as 1 / std(latents). 1.0 until then.
_UNMEASURED_SCALING = 1.0


def vae_scale_factor(config: Any) -> int:
    """Pixels per latent pixel of an AutoencoderKL config: 2 ** (number of blocks - 1), as diffusers;
    of a patch codec's config (models/patch_codec.py): its patch size."""
    if hasattr(config, "get") and config.get("patch_size"):
        return int(config.get("patch_size"))
    blocks = config.get("block_out_channels") if hasattr(config, "get") else None
    if not blocks:
        keys = sorted(config) if hasattr(config, "keys") else type(config).__name__
        raise ValueError(f"VAE config has no block_out_channels: got {keys}")
    return 2 ** (len(blocks) - 1)


def latent_shape(vae, resolution: int) -> tuple[int, int, int]:
    """(channels, h, w) of the latents `vae` (an AutoencoderKL or a patch codec) makes of a
    resolution x resolution image."""
    f = vae_scale_factor(vae.config)
    return (int(vae.config.latent_channels), resolution // f, resolution // f)


def make_geometry_vae(base_vae_config: dict, geometry_channels: int = 4, latent_channels: int = 4):
    """A fresh AutoencoderKL for geometry images, shaped like the base VAE.

    `geometry_channels` counts position channels (4 for `cossin`, 3 for `angle`); the VAE sees one
    more, the chart mask. `latent_channels` is what the geometry UNet branch denoises.
    """
    from diffusers import AutoencoderKL

    cfg = {k: v for k, v in dict(base_vae_config).items() if not k.startswith("_")}
    if not cfg.get("block_out_channels") or len(cfg.get("down_block_types", ())) != len(cfg["block_out_channels"]):
        raise ValueError(
            "base VAE config needs block_out_channels and as many down_block_types: got "
            f"block_out_channels={cfg.get('block_out_channels')!r}, down_block_types={cfg.get('down_block_types')!r}"
        )
    if geometry_channels < 1 or latent_channels < 1:
        raise ValueError(f"geometry_channels={geometry_channels}, latent_channels={latent_channels}: want >= 1")
    cfg.update(
        in_channels=geometry_channels + 1,
        out_channels=geometry_channels + 1,
        latent_channels=latent_channels,
        scaling_factor=_UNMEASURED_SCALING,
        shift_factor=None,
        latents_mean=None,
        latents_std=None,
    )
    return AutoencoderKL.from_config(cfg)


def boundary_band(mask: torch.Tensor, radius: int = 2) -> torch.Tensor:
    """(B, 1, H, W) {0, 1} mask -> (B, 1, H, W) {0, 1}: pixels within `radius` px of a chart edge."""
    k = 2 * radius + 1
    dilated = F.max_pool2d(mask, k, stride=1, padding=radius)
    eroded = -F.max_pool2d(-mask, k, stride=1, padding=radius)
    return dilated - eroded


class GeometryVAELoss(NamedTuple):
    """The total loss and its (already weighted) terms, each a scalar tensor."""

    loss: torch.Tensor
    positions: torch.Tensor
    mask: torch.Tensor
    kl: torch.Tensor


def geometry_vae_loss(
    recon: torch.Tensor,
    target: torch.Tensor,
    posterior: Any = None,
    mask_weight: float = 1.0,
    boundary_weight: float = 2.0,
    kl_weight: float = 1e-6,
    boundary_radius: int = 2,
    mask_loss: str = "l1",
) -> GeometryVAELoss:
    """Reconstruction + boundary + KL loss for the geometry VAE (choices in the module docstring).

    recon, target : (B, G + 1, H, W) float, positions then the mask channel (target mask is +-1).
    posterior     : diffusers DiagonalGaussianDistribution of the encoding, or None for no KL.
    """
    if recon.shape != target.shape or target.ndim != 4 or target.shape[1] < 2:
        raise ValueError(f"recon {tuple(recon.shape)} and target {tuple(target.shape)}: want equal (B, G + 1, H, W)")
    if mask_loss not in ("l1", "bce"):
        raise ValueError(f"mask_loss={mask_loss!r}: want 'l1' or 'bce'")
    b, _, h, w = target.shape
    pixels = b * h * w
    inside = (target[:, -1:] > 0).to(target.dtype)
    weight = 1.0 + boundary_weight * boundary_band(inside, boundary_radius)

    pos_err = (recon[:, :-1] - target[:, :-1]).abs().sum(dim=1, keepdim=True)
    positions = (weight * inside * pos_err).sum() / pixels

    if mask_loss == "l1":
        mask_err = (recon[:, -1:] - target[:, -1:]).abs()
    else:
        mask_err = F.binary_cross_entropy_with_logits(recon[:, -1:], inside, reduction="none")
    mask = mask_weight * (weight * mask_err).sum() / pixels

    kl = recon.new_zeros(()) if posterior is None else kl_weight * posterior.kl().sum() / pixels
    return GeometryVAELoss(positions + mask + kl, positions, mask, kl)
