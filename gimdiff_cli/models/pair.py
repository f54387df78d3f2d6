"""Collaborative Control as GIMDiffusion uses it: a frozen text-to-image UNet and a geometry clone.

Implements the model of GIMDiffusion section 3.2 (Boss et al., "Collaborative Control"): a frozen,
pretrained SD 1.x/2.x UNet (the *base*, albedo latents) and an architectural clone trained from
scratch (the *geometry* branch, geometry-VAE latents), run in lock step and joined at every
BasicTransformerBlock by a zero-initialised, bidirectional, per-token linear exchange placed right
after self-attention (method notes, section 1):

    h_b' = h_b + W_gb([h_b; h_g])        h_g' = h_g + W_bg([h_b; h_g])     (both from the old values)

| tensor                  | shape                          | meaning                                  |
|-------------------------|--------------------------------|------------------------------------------|
| `sample_albedo`         | (B, base in_channels, h, w)    | noisy SD-VAE latents of the albedo atlas |
| `sample_geometry`       | (B, geometry_channels, h, w)   | noisy geometry-VAE latents (same h, w)   |
| `geometry_condition`    | (B, geometry_channels, h, w)   | self-conditioned pairs only: the branch's previous x0 estimate, or zeros (None) |
| `timestep`              | scalar or (B,)                 | shared by both branches                  |
| `encoder_hidden_states` | (B, tokens, cross_attention_dim) | text context; reaches the base only    |
| `added_cond_kwargs`     | {"image_embeds": [(B, n, d)]}  | IP-Adapter image embeds (base only)      |

With zero exchange weights (the initial state) the base output equals `base(...).sample` exactly and
the geometry output depends on the geometry input alone.

**Self-conditioning** (`geometry_self_condition`, Chen et al. 2022, "Analog Bits", section 3.2):
the geometry branch also reads its own previous estimate of the clean sample, concatenated to its
noisy input (conv_in takes 2 x geometry_channels). Training feeds it zeros, or for a random half
of the samples the branch's own x0 from a first, gradient-free pass (train/stages.py); sampling
feeds each step the previous step's prediction (sampling/streams.py `with_self_condition`). For
x0-predicting (patch) branches, whose output is that estimate.

**Width** (`geometry_width`, an extension of the paper's clone): the geometry branch may be a whole
number of times wider than the base, every block and layer kept, so that it pairs block for block;
each exchange layer then maps the base's C channels and the branch's width x C between the two.
Width 1 is the clone, with the same parameters and state-dict shapes as before the option existed.
"""

from __future__ import annotations

import json
from typing import Any

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from gimdiff_cli.models import lockstep
from gimdiff_cli.models.pixel_head import GeometryPixelHead

__all__ = ["CollaborativeUNet", "CommunicationLayer", "attach_ip_adapter"]

CONFIG_FORMAT = "gimdiff.collaborative_unet/1"


class CommunicationLayer(nn.Module):
    """One bidirectional exchange on [h_base; h_geometry], zero-init: per token, Linear(Cb + Cg -> Cb)
    into the base and Linear(Cb + Cg -> Cg) into the geometry branch (Cg = Cb for a clone; a wider
    geometry branch, `geometry_width`, has Cg = width x Cb)."""

    def __init__(self, dim: int, geometry_dim: int | None = None):
        super().__init__()
        geometry_dim = dim if geometry_dim is None else int(geometry_dim)
        self.geometry_to_base = nn.Linear(dim + geometry_dim, dim)  # W_gb
        self.base_to_geometry = nn.Linear(dim + geometry_dim, geometry_dim)  # W_bg
        for layer in (self.geometry_to_base, self.base_to_geometry):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, h_base: torch.Tensor, h_geometry: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, C), (B, N, C) -> both updated; computed in the layers' dtype, returned in each input's."""
        both = torch.cat([h_base, h_geometry], dim=-1).to(self.geometry_to_base.weight.dtype)
        return (
            h_base + self.geometry_to_base(both).to(h_base.dtype),
            h_geometry + self.base_to_geometry(both).to(h_geometry.dtype),
        )


def _plain(config: Any) -> dict:
    """A diffusers FrozenDict as a JSON-ready dict (tuples become lists)."""
    return json.loads(json.dumps(dict(config)))


def geometry_config_from_base(base_config: Any, geometry_channels: int, self_condition: bool = False,
                              width: int = 1) -> dict:
    """The geometry clone's UNet config: the base's, with geometry-latent in/out channels (twice as
    many in with `self_condition`: the noisy latent and the previous x0 estimate) and, for `width`
    > 1, every block `width` times as wide (the same blocks, layers and attention heads: the
    exchange layers map between the two widths)."""
    width = int(width)
    if width < 1:
        raise ValueError(f"geometry width {width}: want a whole number >= 1")
    cfg = {k: v for k, v in _plain(base_config).items() if not k.startswith("_")}
    cfg.update(in_channels=geometry_channels * (2 if self_condition else 1), out_channels=geometry_channels,
               encoder_hid_dim=None, encoder_hid_dim_type=None)
    if width != 1:
        cfg["block_out_channels"] = [int(c) * width for c in cfg["block_out_channels"]]
    return cfg


def _strip_cross_attention(unet: nn.Module) -> None:
    """Remove attn2/norm2 from every BasicTransformerBlock: text then reaches geometry via the base only."""
    for blk in lockstep.transformer_blocks(unet):
        blk.attn2 = None
        blk.norm2 = None


class CollaborativeUNet(nn.Module):
    """The GIMDiffusion model pair: frozen `base` UNet + trainable `geometry` clone + `communication`.

    Build it with `from_base(base_unet, geometry_channels)` (fresh geometry branch) or
    `from_config(pair.config)` (architecture only; load a state dict afterwards). Only
    `trainable_parameters()` (geometry + communication) should go to the optimiser; the base stays
    frozen and in eval mode, also under `train()`.
    """

    def __init__(
        self,
        base: nn.Module,
        geometry_channels: int = 4,
        geometry_cross_attention: bool = False,
        geometry_config: dict | None = None,
        gradient_checkpointing: bool = False,
        geometry_head: dict | None = None,
        geometry_self_condition: bool = False,
        geometry_width: int = 1,
    ):
        super().__init__()
        from diffusers import UNet2DConditionModel

        lockstep.check_supported(base, "base")
        inputs = geometry_channels * (2 if geometry_self_condition else 1)
        if geometry_config is None:
            geometry_config = geometry_config_from_base(base.config, geometry_channels, geometry_self_condition,
                                                        geometry_width)
        elif geometry_width != 1:
            raise ValueError("geometry_width is for a fresh geometry branch; a geometry_config holds its own widths")
        elif geometry_config.get("in_channels") != inputs or geometry_config.get("out_channels") != geometry_channels:
            raise ValueError(
                f"geometry config has in_channels={geometry_config.get('in_channels')!r} and out_channels="
                f"{geometry_config.get('out_channels')!r}, want {inputs} and {geometry_channels} (geometry_channels="
                f"{geometry_channels}, self-conditioned: {bool(geometry_self_condition)})"
            )
        geometry = UNet2DConditionModel.from_config(geometry_config)
        lockstep.check_supported(geometry, "geometry")
        if not geometry_cross_attention:
            _strip_cross_attention(geometry)
        if lockstep.structure(base) != lockstep.structure(geometry):
            raise ValueError("geometry config does not pair with the base: block types or layer counts differ")

        self.base = base.requires_grad_(False).eval()
        self.geometry = geometry
        self.communication = nn.ModuleList(
            CommunicationLayer(b.dim, g.dim)
            for b, g in zip(lockstep.transformer_blocks(base), lockstep.transformer_blocks(geometry)))
        self.geometry_channels = int(geometry_channels)
        self.geometry_cross_attention = bool(geometry_cross_attention)
        self.geometry_self_condition = bool(geometry_self_condition)
        self.gradient_checkpointing = bool(gradient_checkpointing)
        # New modules follow the base's device; their dtype stays float32 (trainable). `.to()` moves all.
        device = next(base.parameters()).device
        self.geometry_head: GeometryPixelHead | None = None
        if geometry_head is not None:
            self.add_geometry_head(**geometry_head)
        self.geometry.to(device)
        self.communication.to(device)

    def add_geometry_head(self, width: int, patch_size: int, channels: int | None = None,
                          time_dim: int | None = None) -> GeometryPixelHead:
        """Grow a zero-initialised pixel head (models/pixel_head.py) onto the geometry branch: the
        pair's predictions stay what they were until the head is trained. For x0-predicting patch
        branches only: channels (default geometry_channels / patch_size^2) are pixel channels."""
        if self.geometry_head is not None:
            raise ValueError("the geometry branch already has a pixel head")
        per_pixel = channels if channels is not None else self.geometry_channels // patch_size**2
        if per_pixel * patch_size**2 != self.geometry_channels:
            raise ValueError(f"a {patch_size}x{patch_size} pixel head does not fit {self.geometry_channels} geometry "
                             "channels (want channels x patch_size^2)")
        emb = time_dim or self.geometry.time_embedding.linear_2.out_features
        head = GeometryPixelHead(per_pixel, patch_size, width, emb)
        self.geometry_head = head.to(next(self.geometry.parameters()).device)
        return self.geometry_head

    # -- construction and description ---------------------------------------------------------

    @classmethod
    def from_base(
        cls, base_unet: nn.Module, geometry_channels: int, geometry_cross_attention: bool = False, **kwargs
    ) -> "CollaborativeUNet":
        """Pair a pretrained base UNet with a freshly initialised geometry clone (zero exchange)."""
        return cls(base_unet, geometry_channels, geometry_cross_attention, **kwargs)

    @classmethod
    def from_config(cls, config: dict, **kwargs) -> "CollaborativeUNet":
        """Rebuild the architecture from `pair.config` (weights random: load a state dict next)."""
        from diffusers import UNet2DConditionModel

        required = {"format", "base", "geometry", "geometry_channels", "geometry_cross_attention"}
        unknown = set(config) - required - {"num_communication_layers", "geometry_head", "geometry_self_condition"}
        missing = required - set(config)
        if config.get("format") != CONFIG_FORMAT or unknown or missing:
            raise ValueError(
                f"not a CollaborativeUNet config: format={config.get('format')!r} (want {CONFIG_FORMAT!r}), "
                f"unknown keys {sorted(unknown)}, missing keys {sorted(missing)}"
            )
        pair = cls(
            UNet2DConditionModel.from_config(config["base"]),
            geometry_channels=config["geometry_channels"],
            geometry_cross_attention=config["geometry_cross_attention"],
            geometry_config=config["geometry"],
            geometry_head=config.get("geometry_head"),
            geometry_self_condition=config.get("geometry_self_condition", False),
            **kwargs,
        )
        if len(pair.communication) != config.get("num_communication_layers", len(pair.communication)):
            raise ValueError(
                f"config says {config['num_communication_layers']} communication layers, "
                f"the architecture has {len(pair.communication)}"
            )
        return pair

    @property
    def config(self) -> dict:
        """JSON-ready description: enough for `from_config` to rebuild the same architecture."""
        base = _plain(self.base.config)
        if base.get("encoder_hid_dim_type") == "ip_image_proj":  # an attached IP-Adapter is not architecture
            base["encoder_hid_dim_type"] = None
        return {
            "format": CONFIG_FORMAT,
            "base": base,
            "geometry": _plain(self.geometry.config),
            "geometry_channels": self.geometry_channels,
            "geometry_cross_attention": self.geometry_cross_attention,
            "num_communication_layers": len(self.communication),
            **({"geometry_head": self.geometry_head.config} if self.geometry_head is not None else {}),
            **({"geometry_self_condition": True} if self.geometry_self_condition else {}),
        }

    def trainable_parameters(self) -> list[nn.Parameter]:
        """The parameters training updates: the geometry branch (and its pixel head) and the exchange."""
        head = list(self.geometry_head.parameters()) if self.geometry_head is not None else []
        return list(self.geometry.parameters()) + head + list(self.communication.parameters())

    def train(self, mode: bool = True) -> "CollaborativeUNet":
        """Set train/eval mode; the frozen base always stays in eval mode."""
        super().train(mode)
        self.base.eval()
        return self

    def enable_gradient_checkpointing(self, enabled: bool = True) -> None:
        """Recompute each paired resnet / transformer block in backward instead of storing activations."""
        self.gradient_checkpointing = enabled

    # -- forward --------------------------------------------------------------------------------

    def _run(self, fn, *args):
        if self.gradient_checkpointing and torch.is_grad_enabled():
            return checkpoint(fn, *args, use_reentrant=False)
        return fn(*args)

    @staticmethod
    def _time_embedding(unet: nn.Module, sample: torch.Tensor, timestep: Any) -> torch.Tensor:
        """UNet2DConditionModel.forward step 1 for configs without class/addition embeddings."""
        emb = unet.time_embedding(unet.get_time_embed(sample=sample, timestep=timestep), None)
        return unet.time_embed_act(emb) if unet.time_embed_act is not None else emb

    @staticmethod
    def _post_process(unet: nn.Module, h: torch.Tensor) -> torch.Tensor:
        if unet.conv_norm_out is not None:
            h = unet.conv_act(unet.conv_norm_out(h))
        return unet.conv_out(h)

    def _check_inputs(self, sample_albedo: torch.Tensor, sample_geometry: torch.Tensor,
                      geometry_condition: torch.Tensor | None) -> None:
        want_b, want_g = self.base.config.in_channels, self.geometry_channels
        if geometry_condition is not None:
            if not self.geometry_self_condition:
                raise ValueError("geometry_condition given, but this pair is not self-conditioned")
            if tuple(geometry_condition.shape) != tuple(sample_geometry.shape):
                raise ValueError(f"geometry_condition has shape {tuple(geometry_condition.shape)}, want "
                                 f"sample_geometry's {tuple(sample_geometry.shape)}")
        if sample_albedo.ndim != 4 or sample_albedo.shape[1] != want_b:
            raise ValueError(f"sample_albedo has shape {tuple(sample_albedo.shape)}, want (B, {want_b}, H, W)")
        if sample_geometry.ndim != 4 or sample_geometry.shape[1] != want_g:
            raise ValueError(f"sample_geometry has shape {tuple(sample_geometry.shape)}, want (B, {want_g}, H, W)")
        if sample_albedo.shape[0] != sample_geometry.shape[0] or sample_albedo.shape[2:] != sample_geometry.shape[2:]:
            raise ValueError(
                f"sample_albedo {tuple(sample_albedo.shape)} and sample_geometry {tuple(sample_geometry.shape)} "
                "must share batch size and (H, W): the two latents are pixel-aligned"
            )

    def forward(
        self,
        sample_albedo: torch.Tensor,
        sample_geometry: torch.Tensor,
        timestep: torch.Tensor | float | int,
        encoder_hidden_states: torch.Tensor,
        added_cond_kwargs: dict[str, Any] | None = None,
        cross_attention_kwargs: dict[str, Any] | None = None,
        geometry_condition: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One lock-step step of both UNets -> (pred_albedo, pred_geometry), each in its input's shape.

        Mirrors UNet2DConditionModel.forward (diffusers 0.43) for SD 1.x/2.x configs, per branch;
        `added_cond_kwargs["image_embeds"]` feeds the base's IP-Adapter processors only.
        geometry_condition: a self-conditioned pair's previous x0 estimate, like sample_geometry;
        None reads as zeros (the first step, and half of training).
        """
        self._check_inputs(sample_albedo, sample_geometry, geometry_condition)
        kwargs = dict(cross_attention_kwargs or {})
        if "gligen" in kwargs:
            raise ValueError("cross_attention_kwargs['gligen'] is not supported by CollaborativeUNet")
        base, geo = self.base, self.geometry

        # By default sizes are multiples of 2**num_upsamplers; otherwise each upsampler is told its size.
        factor = 2**base.num_upsamplers
        forward_upsample_size = any(dim % factor != 0 for dim in sample_albedo.shape[-2:])
        upsample_size = None

        if base.config.center_input_sample:
            sample_albedo = 2 * sample_albedo - 1.0
        noisy_geometry = sample_geometry  # what the pixel head sees, as the caller gave it
        if geo.config.center_input_sample:
            sample_geometry = 2 * sample_geometry - 1.0
        if self.geometry_self_condition:
            condition = torch.zeros_like(sample_geometry) if geometry_condition is None else geometry_condition
            sample_geometry = torch.cat([sample_geometry, condition.to(sample_geometry.dtype)], dim=1)

        # 1. time (shared timestep, own embedding per branch); 1.5 contexts
        step = lockstep.Step(
            emb_b=self._time_embedding(base, sample_albedo, timestep),
            emb_g=self._time_embedding(geo, sample_geometry, timestep),
            # (text, [image_embeds]) when an IP-Adapter is attached, exactly as the base would build it
            ctx_b=base.process_encoder_hidden_states(encoder_hidden_states, added_cond_kwargs or {}),
            ctx_g=encoder_hidden_states if self.geometry_cross_attention else None,
            kwargs=kwargs,
            comms=iter(self.communication),
            run=self._run,
        )

        # 2. pre-process; the skip connections start with conv_in's output
        hb, hg = base.conv_in(sample_albedo), geo.conv_in(sample_geometry)
        res_b, res_g = (hb,), (hg,)

        # 3. down
        for blk_b, blk_g in zip(base.down_blocks, geo.down_blocks):
            hb, hg, rb, rg = lockstep.paired_down(blk_b, blk_g, hb, hg, step)
            res_b, res_g = res_b + rb, res_g + rg

        # 4. mid
        if base.mid_block is not None:
            hb, hg = lockstep.paired_mid(base.mid_block, geo.mid_block, hb, hg, step)

        # 5. up: each block pops len(resnets) skip connections
        for i, (blk_b, blk_g) in enumerate(zip(base.up_blocks, geo.up_blocks)):
            n = len(blk_b.resnets)
            skips_b, res_b = res_b[-n:], res_b[:-n]
            skips_g, res_g = res_g[-n:], res_g[:-n]
            if i < len(base.up_blocks) - 1 and forward_upsample_size:
                upsample_size = res_b[-1].shape[2:]
            hb, hg = lockstep.paired_up(blk_b, blk_g, hb, hg, skips_b, skips_g, upsample_size, step)

        if next(step.comms, None) is not None:
            raise RuntimeError("internal error: not every communication layer was used")

        # 6. post-process (and the geometry branch's pixel head, when it has one)
        pred_g = self._post_process(geo, hg)
        if self.geometry_head is not None:
            pred_g = self.geometry_head(pred_g, noisy_geometry, step.emb_g)
        return self._post_process(base, hb), pred_g


def attach_ip_adapter(pair: CollaborativeUNet, state_dict: dict | list[dict], scale: float = 1.0) -> None:
    """Load diffusers-format IP-Adapter weights ({"image_proj": ..., "ip_adapter": ...}) into the base only.

    Uses the base's own `UNet2DConditionLoadersMixin._load_ip_adapter_weights`, which swaps the base's
    cross-attention processors for IP-Adapter ones and installs the image projection as
    `encoder_hid_proj`; the forward then passes `added_cond_kwargs={"image_embeds": [...]}` through
    `process_encoder_hidden_states`, as UNet2DConditionModel.forward does. The geometry branch (no
    cross-attention by default) is untouched. The adapter weights are frozen like the rest of the base.
    """
    dicts = state_dict if isinstance(state_dict, list) else [state_dict]
    for i, sd in enumerate(dicts):
        if not isinstance(sd, dict) or not {"image_proj", "ip_adapter"} <= set(sd):
            keys = sorted(sd) if isinstance(sd, dict) else type(sd).__name__
            raise ValueError(f"IP-Adapter state dict {i}: want keys 'image_proj' and 'ip_adapter', got {keys}")
    from diffusers.utils import logging as diffusers_logging

    verbosity = diffusers_logging.get_verbosity()
    diffusers_logging.set_verbosity_error()  # the loader warns about its own dtype cast to the same dtype
    try:
        pair.base._load_ip_adapter_weights(dicts, low_cpu_mem_usage=False)
    finally:
        diffusers_logging.set_verbosity(verbosity)
    pair.base.requires_grad_(False).eval()
    for proc in pair.base.attn_processors.values():
        if hasattr(proc, "to_k_ip"):
            proc.scale = [float(scale)] * len(dicts)
