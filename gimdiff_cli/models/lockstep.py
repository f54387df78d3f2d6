"""Lock-step forward of two paired diffusers UNets, block by block (the internals of pair.py).

Every function here mirrors one diffusers forward (diffusers 0.43 source: `UNet2DConditionModel`,
`CrossAttnDownBlock2D`, `DownBlock2D`, `UNetMidBlock2DCrossAttn`, `CrossAttnUpBlock2D`,
`UpBlock2D`, `Transformer2DModel` (continuous input), `BasicTransformerBlock` (norm_type
"layer_norm")) for two networks at once, calling the networks' own submodules, and inserts the
communication layer after each block's self-attention. With zero communication weights each branch
computes exactly what its own UNet's forward computes.

Mask arguments (`attention_mask`, `encoder_attention_mask`) are not supported: SD 1.x/2.x
pipelines never pass them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
from diffusers.models.attention import BasicTransformerBlock, _chunked_feed_forward
from diffusers.models.transformers.transformer_2d import Transformer2DModel
from diffusers.models.unets.unet_2d_blocks import CrossAttnDownBlock2D, CrossAttnUpBlock2D, UNetMidBlock2DCrossAttn
from diffusers.utils.torch_utils import apply_freeu

SUPPORTED = (
    "down blocks CrossAttnDownBlock2D/DownBlock2D, mid block UNetMidBlock2DCrossAttn (or none), "
    "up blocks CrossAttnUpBlock2D/UpBlock2D, no class/addition/timestep-cond embeddings, "
    "attention_type 'default', layer_norm transformer blocks (SD 1.x/2.x UNets)"
)


def check_supported(unet: Any, role: str) -> None:
    """Raise ValueError naming every config value the lock-step forward does not mirror."""
    from diffusers import UNet2DConditionModel

    if not isinstance(unet, UNet2DConditionModel):
        raise TypeError(f"{role} UNet: want a diffusers UNet2DConditionModel, got {type(unet).__name__}")
    cfg = unet.config
    bad = []
    for name in cfg.down_block_types:
        if name not in ("CrossAttnDownBlock2D", "DownBlock2D"):
            bad.append(f"down_block_types contains {name!r}")
    for name in cfg.up_block_types:
        if name not in ("CrossAttnUpBlock2D", "UpBlock2D"):
            bad.append(f"up_block_types contains {name!r}")
    if cfg.mid_block_type not in (None, "UNetMidBlock2DCrossAttn"):
        bad.append(f"mid_block_type={cfg.mid_block_type!r}")
    for key in ("class_embed_type", "num_class_embeds", "addition_embed_type", "time_cond_proj_dim"):
        if cfg.get(key) is not None:
            bad.append(f"{key}={cfg.get(key)!r}")
    # The IP-Adapter loader sets encoder_hid_dim_type='ip_image_proj' as an attribute.
    hid_type = getattr(cfg, "encoder_hid_dim_type", None)
    if hid_type not in (None, "ip_image_proj") or (hid_type is None and cfg.get("encoder_hid_dim") is not None):
        bad.append(f"encoder_hid_dim_type={hid_type!r} (encoder_hid_dim={cfg.get('encoder_hid_dim')!r})")
    if cfg.get("dual_cross_attention"):
        bad.append("dual_cross_attention=True")
    only = cfg.get("only_cross_attention")
    if any(only if isinstance(only, (list, tuple)) else [only]):
        bad.append(f"only_cross_attention={only!r}")
    if cfg.get("attention_type", "default") != "default":
        bad.append(f"attention_type={cfg.get('attention_type')!r}")
    for name, module in unet.named_modules():
        if isinstance(module, Transformer2DModel) and not module.is_input_continuous:
            bad.append(f"{name} is not a continuous-input Transformer2DModel")
        if isinstance(module, BasicTransformerBlock) and (
            module.norm_type != "layer_norm" or module.only_cross_attention or hasattr(module, "fuser")
        ):
            bad.append(f"{name} has norm_type={module.norm_type!r} / only_cross_attention / a GLIGEN fuser")
    if bad:
        raise ValueError(f"{role} UNet is not supported by CollaborativeUNet: {'; '.join(bad)}. Supported: {SUPPORTED}")


def transformer_blocks(unet: Any) -> list[BasicTransformerBlock]:
    """The UNet's BasicTransformerBlocks in forward order: down blocks, mid block, up blocks."""
    stages = list(unet.down_blocks) + ([unet.mid_block] if unet.mid_block is not None else []) + list(unet.up_blocks)
    return [blk for stage in stages for attn in getattr(stage, "attentions", []) for blk in attn.transformer_blocks]


def structure(unet: Any) -> list[tuple]:
    """What must agree between the two branches for them to pair: block types and layer counts
    (not widths: the exchange layers map between the branches' widths)."""
    stages = list(unet.down_blocks) + ([unet.mid_block] if unet.mid_block is not None else []) + list(unet.up_blocks)
    return [
        (type(s).__name__, len(s.resnets), [len(a.transformer_blocks) for a in getattr(s, "attentions", [])])
        for s in stages
    ]


@dataclass
class Step:
    """What every paired stage needs: per-branch time embeddings, contexts, processor kwargs."""

    emb_b: torch.Tensor
    emb_g: torch.Tensor
    ctx_b: Any  # tensor, or (text, [image_embeds]) for the base's IP-Adapter processors
    ctx_g: torch.Tensor | None
    kwargs: dict
    comms: Iterator[torch.nn.Module]
    run: Callable  # run(fn, *args): a plain call, or torch.utils.checkpoint around it


def _self_attention(block: BasicTransformerBlock, x: torch.Tensor, kwargs: dict) -> torch.Tensor:
    """norm1 -> attn1 -> residual (the first part of BasicTransformerBlock.forward, layer_norm)."""
    n = block.norm1(x)
    if block.pos_embed is not None:
        n = block.pos_embed(n)
    x = block.attn1(n, encoder_hidden_states=None, attention_mask=None, **kwargs) + x
    return x.squeeze(1) if x.ndim == 4 else x


def _cross_attention_ff(block: BasicTransformerBlock, x: torch.Tensor, ctx: Any, kwargs: dict) -> torch.Tensor:
    """norm2 -> attn2 -> residual (when attn2 exists) -> norm3 -> ff -> residual."""
    if block.attn2 is not None:
        n = block.norm2(x)
        if block.pos_embed is not None:
            n = block.pos_embed(n)
        x = block.attn2(n, encoder_hidden_states=ctx, attention_mask=None, **kwargs) + x
    n = block.norm3(x)
    if block._chunk_size is not None:
        ff = _chunked_feed_forward(block.ff, n, block._chunk_dim, block._chunk_size)
    else:
        ff = block.ff(n)
    x = ff + x
    return x.squeeze(1) if x.ndim == 4 else x


def _paired_block(blk_b, blk_g, comm, xb, xg, ctx_b, ctx_g, kwargs):
    """One paired BasicTransformerBlock: both self-attentions, the exchange, the rest of both."""
    xb = _self_attention(blk_b, xb, kwargs)
    xg = _self_attention(blk_g, xg, kwargs)
    xb, xg = comm(xb, xg)
    return _cross_attention_ff(blk_b, xb, ctx_b, kwargs), _cross_attention_ff(blk_g, xg, ctx_g, kwargs)


def _tokens_in(t2d: Transformer2DModel, h: torch.Tensor) -> torch.Tensor:
    """Transformer2DModel._operate_on_continuous_inputs: GroupNorm, proj_in (conv or linear), tokens."""
    b, _, height, width = h.shape
    h = t2d.norm(h)
    if not t2d.use_linear_projection:
        h = t2d.proj_in(h)
        return h.permute(0, 2, 3, 1).reshape(b, height * width, h.shape[1])
    h = h.permute(0, 2, 3, 1).reshape(b, height * width, h.shape[1])
    return t2d.proj_in(h)


def _tokens_out(t2d: Transformer2DModel, x: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
    """Transformer2DModel._get_output_for_continuous_inputs: proj_out, back to (B, C, H, W), residual."""
    b, _, height, width = residual.shape
    if not t2d.use_linear_projection:
        x = x.reshape(b, height, width, x.shape[-1]).permute(0, 3, 1, 2).contiguous()
        x = t2d.proj_out(x)
    else:
        x = t2d.proj_out(x)
        x = x.reshape(b, height, width, x.shape[-1]).permute(0, 3, 1, 2).contiguous()
    return x + residual


def paired_transformer(t_b, t_g, hb, hg, step: Step) -> tuple[torch.Tensor, torch.Tensor]:
    """Transformer2DModel.forward (continuous input) for both branches, exchanging in every block."""
    xb, xg = _tokens_in(t_b, hb), _tokens_in(t_g, hg)
    for blk_b, blk_g in zip(t_b.transformer_blocks, t_g.transformer_blocks):
        xb, xg = step.run(_paired_block, blk_b, blk_g, next(step.comms), xb, xg, step.ctx_b, step.ctx_g, step.kwargs)
    return _tokens_out(t_b, xb, hb), _tokens_out(t_g, xg, hg)


def _paired_resnet(res_b, res_g, hb, hg, emb_b, emb_g):
    return res_b(hb, emb_b), res_g(hg, emb_g)


def paired_down(blk_b, blk_g, hb, hg, step: Step):
    """CrossAttnDownBlock2D / DownBlock2D forward for both branches -> (hb, hg, res_b, res_g)."""
    res_b, res_g = (), ()
    attentions = blk_b.attentions if isinstance(blk_b, CrossAttnDownBlock2D) else [None] * len(blk_b.resnets)
    for i, attn_b in enumerate(attentions):
        hb, hg = step.run(_paired_resnet, blk_b.resnets[i], blk_g.resnets[i], hb, hg, step.emb_b, step.emb_g)
        if attn_b is not None:
            hb, hg = paired_transformer(attn_b, blk_g.attentions[i], hb, hg, step)
        res_b, res_g = res_b + (hb,), res_g + (hg,)
    if blk_b.downsamplers is not None:
        for down_b, down_g in zip(blk_b.downsamplers, blk_g.downsamplers):
            hb, hg = down_b(hb), down_g(hg)
        res_b, res_g = res_b + (hb,), res_g + (hg,)
    return hb, hg, res_b, res_g


def paired_mid(blk_b: UNetMidBlock2DCrossAttn, blk_g, hb, hg, step: Step):
    """UNetMidBlock2DCrossAttn forward for both branches."""
    hb, hg = step.run(_paired_resnet, blk_b.resnets[0], blk_g.resnets[0], hb, hg, step.emb_b, step.emb_g)
    for i, attn_b in enumerate(blk_b.attentions):
        hb, hg = paired_transformer(attn_b, blk_g.attentions[i], hb, hg, step)
        hb, hg = step.run(_paired_resnet, blk_b.resnets[i + 1], blk_g.resnets[i + 1], hb, hg, step.emb_b, step.emb_g)
    return hb, hg


def _skip(block, h, res_tuple):
    """Pop one skip connection, apply FreeU when the block has it enabled, concatenate."""
    res, res_tuple = res_tuple[-1], res_tuple[:-1]
    if all(getattr(block, k, None) for k in ("s1", "s2", "b1", "b2")):
        h, res = apply_freeu(block.resolution_idx, h, res, s1=block.s1, s2=block.s2, b1=block.b1, b2=block.b2)
    return torch.cat([h, res], dim=1), res_tuple


def paired_up(blk_b, blk_g, hb, hg, res_b, res_g, upsample_size, step: Step):
    """CrossAttnUpBlock2D / UpBlock2D forward for both branches."""
    attentions = blk_b.attentions if isinstance(blk_b, CrossAttnUpBlock2D) else [None] * len(blk_b.resnets)
    for i, attn_b in enumerate(attentions):
        hb, res_b = _skip(blk_b, hb, res_b)
        hg, res_g = _skip(blk_g, hg, res_g)
        hb, hg = step.run(_paired_resnet, blk_b.resnets[i], blk_g.resnets[i], hb, hg, step.emb_b, step.emb_g)
        if attn_b is not None:
            hb, hg = paired_transformer(attn_b, blk_g.attentions[i], hb, hg, step)
    if blk_b.upsamplers is not None:
        for up_b, up_g in zip(blk_b.upsamplers, blk_g.upsamplers):
            hb, hg = up_b(hb, upsample_size), up_g(hg, upsample_size)
    return hb, hg
