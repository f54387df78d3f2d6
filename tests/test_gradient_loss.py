"""The position-gradient term of the geometry loss (`geometry_gradient_loss`, train/stages.py):
what it measures in pixel space, and that a pair stage adds it to the x0 loss it logs apart."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")

import torch.nn.functional as F  # noqa: E402

from conftest import REPO  # noqa: E402
from gimdiff_cli.errors import InputError  # noqa: E402
from gimdiff_cli.train.config import load_config  # noqa: E402
from gimdiff_cli.train.stages import position_gradient_error  # noqa: E402

TINY = REPO / "configs" / "tiny.yaml"
P = 4  # patch size


def gim_pixels(batch=2, size=16, seed=0) -> torch.Tensor:
    """(B, 5, size, size): 4 smooth position channels and a +-1 mask of two rectangular charts."""
    g = torch.Generator().manual_seed(seed)
    v, u = torch.meshgrid(torch.linspace(-1, 1, size), torch.linspace(-1, 1, size), indexing="ij")
    pos = torch.stack([u, v, u * v, u + v]) * 0.5 + 0.1 * torch.randn(4, 1, 1, generator=g)
    mask = -torch.ones(1, size, size)
    mask[:, 2:7, 2:14] = 1
    mask[:, 10:14, 3:9] = 1
    return torch.cat([pos, mask]).expand(batch, -1, -1, -1).clone()


def latents(pixels: torch.Tensor, p: int = P) -> torch.Tensor:
    return F.pixel_unshuffle(pixels, p)


def test_zero_for_the_target_and_for_a_shift_positive_for_a_bend():
    x = gim_pixels()
    assert torch.equal(position_gradient_error(latents(x), latents(x), P), torch.zeros(2))
    shifted = x.clone()
    shifted[:, :4] += 0.3  # the whole surface moved: no neighbour difference changes
    assert float(position_gradient_error(latents(shifted), latents(x), P).abs().max()) < 1e-10
    bent = x.clone()
    bent[:, 2, 2:7, 13] += 0.2  # the last column of the first chart folded out of its plane
    err = position_gradient_error(latents(bent), latents(x), P)
    # 5 pixels, each with one changed pair to its left neighbour inside the chart, 0.2^2 each, over 256 pixels
    assert torch.allclose(err, torch.full((2,), 5 * 0.04 / 256))


def test_pairs_leaving_a_chart_and_the_mask_channel_do_not_count():
    x = gim_pixels()
    outside = x.clone()
    outside[:, :4, 8, :] += 5.0  # row 8 lies between the charts
    outside[:, :4, 2:7, 14] -= 3.0  # the column just right of the first chart
    outside[:, 4] *= 0.5  # the prediction's mask values are the x0 loss's business
    assert torch.equal(position_gradient_error(latents(outside), latents(x), P), torch.zeros(2))


def test_a_bend_costs_more_than_the_same_error_spread_as_a_shift():
    """What the term is for: per pixel the two predictions are equally far from the target (the x0
    MSE cannot tell them apart), but one keeps the surface's shape and the other folds it."""
    x = gim_pixels(batch=1)
    chart = x[:, 4:5] > 0
    shift, fold = x.clone(), x.clone()
    shift[:, 1:2] += 0.1 * chart
    checker = (torch.arange(16).view(1, 1, 16, 1) + torch.arange(16).view(1, 1, 1, 16)) % 2 * 2 - 1
    fold[:, 1:2] += 0.1 * checker * chart
    assert torch.allclose(F.mse_loss(latents(shift), latents(x)), F.mse_loss(latents(fold), latents(x)))
    assert float(position_gradient_error(latents(shift), latents(x), P)) < 1e-10
    assert float(position_gradient_error(latents(fold), latents(x), P)) > 0.01


def test_a_pair_stage_option_that_needs_x0_patches(tmp_path):
    with pytest.raises(InputError, match="geometry_gradient_loss"):
        load_config(TINY, ["stages.0.geometry_gradient_loss=1.0"])  # the tiny config's vae stage
    with pytest.raises(InputError, match="geometry_gradient_loss"):
        load_config(TINY, ["stages.3.geometry_gradient_loss=-1"])
    assert load_config(TINY, ["stages.3.geometry_gradient_loss=0.5"]).stages[3].geometry_gradient_loss == 0.5


def test_the_pair_objective_adds_the_term_to_the_loss_not_to_the_logged_x0_term(tmp_path):
    from tiny_sd import write_tiny_sd

    from gimdiff_cli.models.init_model import init_model
    from gimdiff_cli.train import stages

    path, _ = init_model(write_tiny_sd(tmp_path / "sd", "sd21"), tmp_path / "bundle", geometry_encoding="patch")
    models = stages.open_models(path, torch.device("cpu"))
    p = int(models.geometry_vae.config.patch_size)  # the tiny base's VAE factor
    size = 16 // p
    x = gim_pixels(batch=2, size=16)
    target_g = latents(x, p)
    g = torch.Generator().manual_seed(0)
    xa = torch.randn(2, models.pair.base.config.in_channels, size, size, generator=g)
    xg = target_g + 0.5 * torch.randn(target_g.shape, generator=g)
    ctx = torch.randn(2, 5, models.pair.base.config.cross_attention_dim, generator=g)
    t = torch.tensor([10, 400])
    kwargs = dict(xa=xa, xg=xg, t=t, ctx=ctx, target_a=torch.zeros_like(xa), target_g=target_g,
                  weight_g=stages.sample_loss_weight(models, t))
    plain_loss, plain = stages.objective("pair", models)(**kwargs)
    objective = stages.objective("pair", models, gradient_weight=2.0)
    loss, logs = objective(**kwargs)
    assert torch.equal(logs["geometry"], plain["geometry"]) and torch.equal(logs["albedo"], plain["albedo"])
    with torch.no_grad():
        _, pg = models.pair(xa, xg, t, ctx)
    extra = 2.0 * (position_gradient_error(pg.float(), target_g, p) * kwargs["weight_g"]).mean()
    assert float(extra) > 0
    assert torch.allclose(loss, plain_loss + extra, rtol=1e-5)
    loss.backward()  # the term reaches the geometry branch
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in models.pair.geometry.parameters())
