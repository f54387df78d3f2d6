"""The collaborative model pair (models/pair.py) and the geometry VAE (models/geometry_vae.py).

Tiny UNets built in-process, shaped like SD 1.5 (conv projection, one head width) and SD 2.1
(linear projection, per-block head counts, upcast attention). CPU, a few seconds in all.
"""

import json

import pytest

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")

from diffusers import UNet2DConditionModel  # noqa: E402
from diffusers.models.attention import BasicTransformerBlock  # noqa: E402
from diffusers.models.autoencoders.vae import DiagonalGaussianDistribution  # noqa: E402

from gimdiff_cli.models import geometry_vae as gv  # noqa: E402
from gimdiff_cli.models.pair import CollaborativeUNet, attach_ip_adapter  # noqa: E402

TINY = dict(
    sample_size=16,
    in_channels=4,
    out_channels=4,
    block_out_channels=(32, 64),
    layers_per_block=1,
    down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
    up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
    norm_num_groups=8,
)
SD15 = dict(TINY, cross_attention_dim=32, attention_head_dim=8, use_linear_projection=False)
SD21 = dict(TINY, cross_attention_dim=48, attention_head_dim=(4, 8), use_linear_projection=True,
            upcast_attention=True)
CONFIGS = {"sd15": SD15, "sd21": SD21}
GEO = 3  # geometry latent channels, deliberately unlike the base's 4


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny models gain nothing from threads, and on a busy 2-core machine intra-op threads
    oversubscribe (this module took ~50 s instead of ~7 s); restored afterwards."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make_pair(name="sd15", seed=0, **kwargs):
    torch.manual_seed(seed)
    base = UNet2DConditionModel(**CONFIGS[name])
    return CollaborativeUNet.from_base(base, GEO, **kwargs)


def inputs(pair, h=16, w=16, batch=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    ctx_dim = pair.base.config.cross_attention_dim
    return (
        torch.randn(batch, 4, h, w, generator=g),
        torch.randn(batch, GEO, h, w, generator=g),
        torch.tensor([10, 700])[:batch],
        torch.randn(batch, 7, ctx_dim, generator=g),
    )


def randomize_communication(pair, seed=2, std=0.05):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in pair.communication.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * std)


def count_blocks(unet):
    return sum(isinstance(m, BasicTransformerBlock) for m in unet.modules())


@pytest.mark.parametrize("name", ["sd15", "sd21"])
@pytest.mark.parametrize("size", [(16, 16), (17, 15)])
def test_zero_exchange_base_equals_diffusers_forward(name, size):
    pair = make_pair(name)
    xb, xg, t, ctx = inputs(pair, *size)
    with torch.no_grad():
        pred_b, pred_g = pair(xb, xg, t, ctx)
        ref_b = pair.base(xb, t, ctx).sample
        ref_g = pair.geometry(xg, t, ctx).sample  # the stripped clone run on its own
    assert pred_b.shape == xb.shape and pred_g.shape == xg.shape
    assert torch.allclose(pred_b, ref_b, atol=1e-6), (pred_b - ref_b).abs().max()
    assert torch.allclose(pred_g, ref_g, atol=1e-6), (pred_g - ref_g).abs().max()


@pytest.mark.parametrize("name", ["sd15", "sd21"])
def test_zero_exchange_geometry_sees_only_its_own_input(name):
    pair = make_pair(name)
    xb, xg, t, ctx = inputs(pair)
    with torch.no_grad():
        _, g1 = pair(xb, xg, t, ctx)
        _, g2 = pair(torch.randn_like(xb), xg, t, torch.randn_like(ctx))
        b3, g3 = pair(xb, torch.randn_like(xg), t, ctx)
        b1, _ = pair(xb, xg, t, ctx)
    assert torch.equal(g1, g2)
    assert not torch.allclose(g1, g3)
    assert torch.equal(b1, b3)  # nor does the base see geometry yet


@pytest.mark.parametrize("name", ["sd15", "sd21"])
def test_nonzero_exchange_works_both_ways(name):
    pair = make_pair(name)
    randomize_communication(pair)
    xb, xg, t, ctx = inputs(pair)
    with torch.no_grad():
        b1, g1 = pair(xb, xg, t, ctx)
        b2, _ = pair(xb, torch.randn_like(xg), t, ctx)  # geometry -> base
        _, g3 = pair(torch.randn_like(xb), xg, t, ctx)  # base -> geometry
        _, g4 = pair(xb, xg, t, torch.randn_like(ctx))  # text -> base -> geometry
    assert (b1 - b2).abs().max() > 1e-4
    assert (g1 - g3).abs().max() > 1e-4
    assert (g1 - g4).abs().max() > 1e-4


def test_one_communication_layer_per_transformer_block():
    for name in CONFIGS:
        pair = make_pair(name)
        n = count_blocks(pair.base)
        assert n == 4  # down 1, mid 1, up 2
        assert len(pair.communication) == n
        assert pair.communication[0].geometry_to_base.in_features == 2 * 32
    # An SD 1.x-shaped topology (4 levels, 2 layers per block) at tiny width: 6 down, 1 mid, 9 up.
    sd_shape = dict(SD15, block_out_channels=(8, 8, 16, 16), layers_per_block=2,
                    down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
                    up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3)
    pair = CollaborativeUNet.from_base(UNet2DConditionModel(**sd_shape), 4)
    assert count_blocks(pair.base) == len(pair.communication) == 16
    xb, xg = torch.randn(1, 4, 16, 16), torch.randn(1, 4, 16, 16)
    ctx = torch.randn(1, 5, 32)
    with torch.no_grad():
        assert torch.equal(pair(xb, xg, 5, ctx)[0], pair.base(xb, 5, ctx).sample)


def test_base_is_frozen_and_stays_in_eval():
    pair = make_pair()
    trainable = {id(p) for p in pair.trainable_parameters()}
    assert all(not p.requires_grad for p in pair.base.parameters())
    assert not trainable & {id(p) for p in pair.base.parameters()}
    assert trainable == {id(p) for p in pair.geometry.parameters()} | {id(p) for p in pair.communication.parameters()}
    pair.train()
    assert not pair.base.training and pair.geometry.training and pair.communication.training
    assert all(not m.training for m in pair.base.modules())


def test_gradients_from_step_zero():
    """With zero-init exchange: W_bg's input [h_b; h_g] is non-zero, so a geometry loss reaches it at
    once; W_gb only moves the base, which reaches the geometry output through the (zero) W_bg of
    later blocks, so its gradient from a geometry-only loss is zero until W_bg is not; an albedo loss
    reaches W_gb directly."""
    pair = make_pair()
    pair.train()
    xb, xg, t, ctx = inputs(pair)
    pred_b, pred_g = pair(xb, xg, t, ctx)
    pred_g.square().mean().backward()
    assert all(c.base_to_geometry.weight.grad.abs().max() > 0 for c in pair.communication)
    gb = [c.geometry_to_base.weight.grad for c in pair.communication]
    assert all(g is None or g.abs().max() == 0 for g in gb)  # None: autograd saw no path at all
    assert all(p.grad is None for p in pair.base.parameters())
    assert any(p.grad is not None and p.grad.abs().max() > 0 for p in pair.geometry.parameters())

    pair.zero_grad()
    pred_b, _ = pair(xb, xg, t, ctx)
    pred_b.square().mean().backward()
    assert all(c.geometry_to_base.weight.grad.abs().max() > 0 for c in pair.communication)

    # once W_bg is non-zero, a geometry loss reaches W_gb too (except in the last block, whose
    # base update only reaches the albedo output)
    randomize_communication(pair)
    pair.zero_grad()
    pair(xb, xg, t, ctx)[1].square().mean().backward()
    assert all(c.geometry_to_base.weight.grad.abs().max() > 0 for c in pair.communication[:-1])


def test_geometry_cross_attention_is_optional():
    pair = make_pair()
    geo_blocks = [b for b in pair.geometry.modules() if isinstance(b, BasicTransformerBlock)]
    assert geo_blocks and all(b.attn2 is None and b.norm2 is None for b in geo_blocks)
    assert not any(".attn2." in k for k in pair.geometry.state_dict())

    pair_x = make_pair(geometry_cross_attention=True)
    assert all(b.attn2 is not None for b in pair_x.geometry.modules() if isinstance(b, BasicTransformerBlock))
    xb, xg, t, ctx = inputs(pair_x)
    with torch.no_grad():
        _, g1 = pair_x(xb, xg, t, ctx)
        _, g2 = pair_x(xb, xg, t, torch.randn_like(ctx))
        assert torch.allclose(g1, pair_x.geometry(xg, t, ctx).sample, atol=1e-6)
    assert not torch.allclose(g1, g2)  # with its own cross-attention, text reaches geometry directly


@pytest.mark.parametrize("name", ["sd15", "sd21"])
def test_gradient_checkpointing_gives_same_outputs_and_gradients(name):
    results = []
    for ckpt in (False, True):
        pair = make_pair(name, gradient_checkpointing=ckpt)
        randomize_communication(pair)
        pair.train()
        xb, xg, t, ctx = inputs(pair, 17, 15)
        pred_b, pred_g = pair(xb, xg, t, ctx)
        (pred_b.square().mean() + pred_g.square().mean()).backward()
        grads = [p.grad.clone() for p in pair.trainable_parameters()]
        results.append((pred_b.detach(), pred_g.detach(), grads))
    (b0, g0, gr0), (b1, g1, gr1) = results
    assert torch.allclose(b0, b1, atol=1e-6) and torch.allclose(g0, g1, atol=1e-6)
    assert all(torch.allclose(a, b, atol=1e-6, rtol=1e-5) for a, b in zip(gr0, gr1))


def tiny_ip_adapter_state_dict(unet, clip_dim=16, seed=3):
    """A random IP-Adapter in diffusers' format, keyed as diffusers' own tests build it."""
    g = torch.Generator().manual_seed(seed)
    cross = unet.config.cross_attention_dim
    ip, key_id = {}, 1
    for name in unet.attn_processors:
        if name.endswith("attn1.processor"):
            continue
        hidden = unet.get_submodule(name[: -len(".processor")]).to_q.out_features
        ip[f"{key_id}.to_k_ip.weight"] = torch.randn(hidden, cross, generator=g) * 0.2
        ip[f"{key_id}.to_v_ip.weight"] = torch.randn(hidden, cross, generator=g) * 0.2
        key_id += 2
    image_proj = {
        "proj.weight": torch.randn(4 * cross, clip_dim, generator=g) * 0.2,
        "proj.bias": torch.randn(4 * cross, generator=g) * 0.2,
        "norm.weight": torch.ones(cross),
        "norm.bias": torch.zeros(cross),
    }
    return {"image_proj": image_proj, "ip_adapter": ip}


def test_ip_adapter_acts_on_base_only():
    pair = make_pair()
    xb, xg, t, ctx = inputs(pair)
    geo_before = {k: v.clone() for k, v in pair.geometry.state_dict().items()}
    geo_procs = {k: type(v) for k, v in pair.geometry.attn_processors.items()}
    with torch.no_grad():
        plain_b, plain_g = pair(xb, xg, t, ctx)

    attach_ip_adapter(pair, tiny_ip_adapter_state_dict(pair.base))
    assert all(not p.requires_grad for p in pair.base.parameters())
    assert {k: type(v) for k, v in pair.geometry.attn_processors.items()} == geo_procs
    assert all(torch.equal(v, geo_before[k]) for k, v in pair.geometry.state_dict().items())
    assert pair.geometry.encoder_hid_proj is None

    embeds = [torch.randn(2, 1, 16)]
    with torch.no_grad():
        b1, g1 = pair(xb, xg, t, ctx, added_cond_kwargs={"image_embeds": embeds})
        b2, _ = pair(xb, xg, t, ctx, added_cond_kwargs={"image_embeds": [torch.randn(2, 1, 16)]})
        ref = pair.base(xb, t, ctx, added_cond_kwargs={"image_embeds": embeds}).sample
    assert torch.allclose(b1, ref, atol=1e-6)
    assert (b1 - plain_b).abs().max() > 1e-4 and (b1 - b2).abs().max() > 1e-4
    assert torch.equal(g1, plain_g)
    with pytest.raises(ValueError, match="image_embeds"):
        pair(xb, xg, t, ctx)
    with pytest.raises(ValueError, match="image_proj"):
        attach_ip_adapter(pair, {"ip_adapter": {}})


def test_config_rebuilds_the_same_pair():
    pair = make_pair("sd21")
    randomize_communication(pair)
    cfg = json.loads(json.dumps(pair.config))
    assert cfg["geometry_channels"] == GEO and cfg["geometry_cross_attention"] is False
    again = CollaborativeUNet.from_config(cfg)
    again.load_state_dict(pair.state_dict())
    xb, xg, t, ctx = inputs(pair, 17, 15)
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(pair(xb, xg, t, ctx), again(xb, xg, t, ctx)))
    with pytest.raises(ValueError, match="unknown keys"):
        CollaborativeUNet.from_config(dict(cfg, extra=1))
    with pytest.raises(ValueError, match="missing keys"):
        CollaborativeUNet.from_config({k: v for k, v in cfg.items() if k != "geometry"})


@pytest.mark.parametrize("name", ["sd15", "sd21"])
def test_a_wider_geometry_branch_pairs_block_for_block(name):
    pair = make_pair(name, geometry_width=2)
    assert list(pair.geometry.config.block_out_channels) == [64, 128]
    assert len(pair.communication) == count_blocks(pair.base) == count_blocks(pair.geometry)
    first = pair.communication[0]
    assert (first.geometry_to_base.in_features, first.geometry_to_base.out_features) == (32 + 64, 32)
    assert (first.base_to_geometry.in_features, first.base_to_geometry.out_features) == (32 + 64, 64)
    xb, xg, t, ctx = inputs(pair)
    with torch.no_grad():  # zero exchange: each branch is itself, the base exactly the pretrained UNet
        pred_b, pred_g = pair(xb, xg, t, ctx)
        assert torch.allclose(pred_b, pair.base(xb, t, ctx).sample, atol=1e-6)
        assert torch.allclose(pred_g, pair.geometry(xg, t, ctx).sample, atol=1e-6)
    randomize_communication(pair)
    with torch.no_grad():
        b1, g1 = pair(xb, xg, t, ctx)
        b2, _ = pair(xb, torch.randn_like(xg), t, ctx)
        _, g3 = pair(torch.randn_like(xb), xg, t, ctx)
    assert (b1 - b2).abs().max() > 1e-4 and (g1 - g3).abs().max() > 1e-4
    again = CollaborativeUNet.from_config(json.loads(json.dumps(pair.config)))
    again.load_state_dict(pair.state_dict())
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(pair(xb, xg, t, ctx), again(xb, xg, t, ctx)))
    with pytest.raises(ValueError, match="whole number"):
        make_pair(name, geometry_width=0)
    with pytest.raises(ValueError, match="holds its own widths"):
        CollaborativeUNet(pair.base, GEO, geometry_config=pair.config["geometry"], geometry_width=2)


def test_unsupported_bases_and_inputs_are_rejected():
    with pytest.raises(ValueError, match="class_embed_type"):
        CollaborativeUNet.from_base(UNet2DConditionModel(**SD15, class_embed_type="timestep"), GEO)
    with pytest.raises(ValueError, match="mid_block_type"):
        CollaborativeUNet.from_base(UNet2DConditionModel(**SD15, mid_block_type="UNetMidBlock2DSimpleCrossAttn"), GEO)
    with pytest.raises(TypeError, match="UNet2DConditionModel"):
        CollaborativeUNet.from_base(torch.nn.Linear(2, 2), GEO)
    pair = make_pair()
    xb, xg, t, ctx = inputs(pair)
    with pytest.raises(ValueError, match="sample_geometry"):
        pair(xb, xg[:, :2], t, ctx)
    with pytest.raises(ValueError, match="pixel-aligned"):
        pair(xb, xg[..., :8], t, ctx)


TINY_VAE = dict(
    in_channels=3, out_channels=3, latent_channels=4, layers_per_block=1, norm_num_groups=8,
    block_out_channels=(8, 16, 16),
    down_block_types=("DownEncoderBlock2D",) * 3, up_block_types=("UpDecoderBlock2D",) * 3,
    _class_name="AutoencoderKL",
)


def test_geometry_vae_shapes_follow_the_base():
    vae = gv.make_geometry_vae(TINY_VAE, geometry_channels=4, latent_channels=3)
    f = gv.vae_scale_factor(vae.config)
    assert f == gv.vae_scale_factor(TINY_VAE) == 4
    assert vae.config.in_channels == vae.config.out_channels == 5
    x = torch.randn(2, 5, 32, 24)
    with torch.no_grad():
        posterior = vae.encode(x).latent_dist
        z = posterior.sample()
        out = vae.decode(z).sample
    assert z.shape == (2, 3, 32 // f, 24 // f)
    assert out.shape == x.shape
    with pytest.raises(ValueError, match="block_out_channels"):
        gv.make_geometry_vae({"in_channels": 3})


def _gim(seed=0):
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(2, 5, 16, 16, generator=g) * 2 - 1
    mask = -torch.ones(2, 1, 16, 16)
    mask[:, :, 3:12, 4:13] = 1.0
    target[:, -1:] = mask
    target[:, :-1] *= (mask > 0)
    return target


def test_geometry_vae_loss_zero_when_perfect_positive_otherwise():
    target = _gim()
    zero_kl = DiagonalGaussianDistribution(torch.zeros(2, 8, 4, 4))  # mean 0, logvar 0
    terms = gv.geometry_vae_loss(target.clone(), target, zero_kl)
    assert terms.loss.item() == 0.0 and terms.kl.item() == 0.0

    worse = target.clone()
    worse[:, 0, 6, 8] += 0.5  # an interior position
    assert gv.geometry_vae_loss(worse, target, zero_kl).positions > 0
    outside = target.clone()
    outside[:, 0, 0, 0] += 0.5  # a background position: no information, no loss
    assert gv.geometry_vae_loss(outside, target).loss == 0
    kl = DiagonalGaussianDistribution(torch.randn(2, 8, 4, 4))
    assert gv.geometry_vae_loss(target, target, kl).kl > 0

    # the same mask error costs more on a chart boundary than far from one
    edge, far = target.clone(), target.clone()
    edge[:, -1, 3, 8] = 0.0  # on the chart's top edge
    far[:, -1, 7, 8] = 0.0  # the chart's centre
    assert gv.geometry_vae_loss(edge, target).mask > gv.geometry_vae_loss(far, target).mask
    logits = target.clone()
    logits[:, -1] *= 50.0
    assert gv.geometry_vae_loss(logits, target, mask_loss="bce").mask < 1e-6
    assert gv.geometry_vae_loss(target * 0, target, mask_loss="bce").mask > 0
