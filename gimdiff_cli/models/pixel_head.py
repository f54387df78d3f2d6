"""A full-resolution output head for a geometry branch that predicts x0 patches (issue 14).

With the patch codec (patch_codec.py) every latent pixel of the geometry branch holds a p x p
patch: 80 channels at p = 4, squeezed through the branch's 32-channel top level and a 3x3
`conv_out`. Measured on the default model (training objects, noise at t = 20, where the sample is
nearly given): the branch's x0 is off by about one neighbour spacing, no better than a 3x3 box
filter of the noisy input, and a one-step denoise of real GIMs at the last sampling step already
costs 1-NNA 51 -> 77 %. The detail is lost in the bottleneck, not in the noise.

This head puts a short path at pixel resolution around the bottleneck: the branch's x0 and the
noisy input, both unpatched to (B, C, p h, p w), go through three 3x3 convolutions, modulated by
the branch's time embedding, and the result is added to the branch's x0:

    x0 = x0_branch + unshuffle(conv3(silu(conv2(silu(film(conv1([shuffle(x0_branch); shuffle(x_t)]), emb))))))

`conv3` starts at zero, so adding a head to a trained pair leaves its predictions unchanged: a
head can be grown onto a pair at any stage (train/stages.py `grow`). Cost at 64 px and width 24:
about 40 M multiply-adds a sample, a fraction of the geometry branch's.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class GeometryPixelHead(nn.Module):
    """Refine an x0 prediction of patch latents at pixel resolution.

    channels: pixel channels of the patch codec (positions + mask, 5 for cossin); patch_size: p;
    width: hidden channels; time_dim: the branch's time-embedding size. forward(x0, x_t, emb):
    x0, x_t (B, channels p^2, h, w) latents, emb (B, time_dim) -> refined x0, same shape."""

    def __init__(self, channels: int, patch_size: int, width: int, time_dim: int):
        super().__init__()
        if min(channels, patch_size, width, time_dim) < 1:
            raise ValueError(f"channels={channels}, patch_size={patch_size}, width={width}, time_dim={time_dim}: "
                             "want all >= 1")
        self.channels, self.patch_size, self.width = int(channels), int(patch_size), int(width)
        self.conv_in = nn.Conv2d(2 * channels, width, 3, padding=1)
        self.film = nn.Linear(time_dim, 2 * width)  # per-channel scale and shift from the noise level
        self.conv_mid = nn.Conv2d(width, width, 3, padding=1)
        self.conv_out = nn.Conv2d(width, channels, 3, padding=1)
        nn.init.zeros_(self.conv_out.weight)
        nn.init.zeros_(self.conv_out.bias)

    @property
    def config(self) -> dict:
        return {"channels": self.channels, "patch_size": self.patch_size, "width": self.width,
                "time_dim": self.film.in_features}

    def forward(self, x0: torch.Tensor, x_t: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        p = self.patch_size
        h = self.conv_in(torch.cat([F.pixel_shuffle(x0, p), F.pixel_shuffle(x_t.to(x0.dtype), p)], dim=1))
        scale, shift = self.film(F.silu(emb.to(h.dtype)))[:, :, None, None].chunk(2, dim=1)
        h = F.silu(h * (1 + scale) + shift)
        h = F.silu(self.conv_mid(h))
        return x0 + F.pixel_unshuffle(self.conv_out(h), p)
