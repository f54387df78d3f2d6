"""Self-conditioning of the geometry branch (models/pair.py, train/stages.py, sampling/streams.py):
the pair reads its own previous x0 estimate; training feeds it a first pass's for half the samples;
sampling feeds each step the previous step's; torch and ONNX bundles carry it alike."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")

from conftest import REPO, whole_and_resumed  # noqa: E402
from tiny_sd import write_tiny_sd  # noqa: E402
from gimdiff_cli.errors import InputError  # noqa: E402
from gimdiff_cli.models.pair import CollaborativeUNet  # noqa: E402
from gimdiff_cli.sampling import with_self_condition  # noqa: E402
from gimdiff_cli.train.config import BaseModelConfig, load_config  # noqa: E402

TINY = REPO / "configs" / "tiny.yaml"
PAIR_STAGE = "stages=[{kind: pair, resolution: 16, batch_size: 4, steps: 6, warmup: 1, lr: 1.0e-3}]"


@pytest.fixture(scope="module")
def sd(tmp_path_factory):
    return write_tiny_sd(tmp_path_factory.mktemp("self_condition") / "sd", "sd21")


@pytest.fixture(scope="module")
def bundle(sd, tmp_path_factory):
    from gimdiff_cli.models.init_model import init_model

    path, _ = init_model(sd, tmp_path_factory.mktemp("self_condition_bundle") / "bundle",
                         geometry_encoding="patch", geometry_self_condition=True)
    return path


def inputs(pair, batch=3, size=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    xa = torch.randn(batch, pair.base.config.in_channels, size, size, generator=g)
    xg = torch.randn(batch, pair.geometry_channels, size, size, generator=g)
    ctx = torch.randn(batch, 5, pair.base.config.cross_attention_dim, generator=g)
    return xa, xg, torch.tensor([3, 400, 900][:batch]), ctx


def trained_exchange(pair):
    """The exchange layers away from zero, as training leaves them: the branches talk."""
    with torch.no_grad():
        for p in pair.communication.parameters():
            p.normal_(0, 0.05)
    return pair


def test_the_pair_reads_its_condition_and_zeros_by_default(bundle):
    from gimdiff_cli.models.bundle import load_bundle

    pair = trained_exchange(load_bundle(bundle).pair)
    g = pair.geometry_channels
    assert pair.geometry_self_condition and pair.geometry.conv_in.in_channels == 2 * g
    assert pair.config["geometry_self_condition"] is True
    xa, xg, t, ctx = inputs(pair)
    with torch.no_grad():
        plain = pair(xa, xg, t, ctx)
        zeros = pair(xa, xg, t, ctx, geometry_condition=torch.zeros_like(xg))
        other = pair(xa, xg, t, ctx, geometry_condition=torch.randn_like(xg))
        twin = CollaborativeUNet.from_config(json.loads(json.dumps(pair.config)))
        twin.load_state_dict(pair.state_dict())
        again = twin(xa, xg, t, ctx, geometry_condition=torch.zeros_like(xg))
    assert torch.equal(plain[1], zeros[1]) and torch.equal(plain[0], zeros[0])
    assert not torch.allclose(plain[1], other[1])  # the condition reaches the geometry prediction
    assert not torch.allclose(plain[0], other[0])  # and, through the exchange, the albedo one
    assert torch.equal(again[1], zeros[1])


def test_a_condition_is_refused_where_it_does_not_fit(bundle, sd, tmp_path):
    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.models.init_model import init_model

    pair = load_bundle(bundle).pair
    xa, xg, t, ctx = inputs(pair)
    with pytest.raises(ValueError, match="geometry_condition has shape"):
        pair(xa, xg, t, ctx, geometry_condition=xg[:, :4])
    plain = CollaborativeUNet.from_base(pair.base, pair.geometry_channels)
    with pytest.raises(ValueError, match="not self-conditioned"):
        plain(xa, xg, t, ctx, geometry_condition=xg)
    with pytest.raises(ValueError, match="in_channels"):  # a config and the flag must agree
        CollaborativeUNet(pair.base, pair.geometry_channels, geometry_config=plain.geometry.config,
                          geometry_self_condition=True)
    with pytest.raises(InputError, match="patch encoding only"):
        init_model(sd, tmp_path / "vae", geometry_self_condition=True)
    from gimdiff_cli.train.stages import start_bundle

    unconditioned, _ = init_model(sd, tmp_path / "plain", geometry_encoding="patch")
    with pytest.raises(InputError, match="not self-conditioned"):  # a config may not disagree with its start bundle
        start_bundle(unconditioned, tmp_path / "run", True, lambda: None, geometry_self_condition=True)
    assert start_bundle(bundle, tmp_path / "run", True, lambda: None, geometry_self_condition=True) == bundle
    with pytest.raises(ValueError, match="geometry_self_condition"):
        BaseModelConfig(path="x", geometry_self_condition=True)  # the VAE encoding's branch predicts v
    assert BaseModelConfig(path="x", geometry_encoding="patch", geometry_self_condition=True).geometry_self_condition


def test_training_draws_half_the_samples_from_their_seeds():
    from gimdiff_cli.train.stages import self_condition_draws

    seeds = list(range(10_000, 12_000))
    draws = self_condition_draws(seeds, "cpu")
    assert draws.dtype == torch.bool and 0.45 < float(draws.float().mean()) < 0.55
    # per sample, whatever the batch it is in
    assert torch.equal(self_condition_draws(seeds[7:9], "cpu"), draws[7:9])


def test_the_objective_conditions_drawn_samples_on_their_own_first_estimate(bundle):
    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.train.stages import PairObjective

    pair = trained_exchange(load_bundle(bundle).pair)
    xa, xg, t, ctx = inputs(pair)
    target_a, target_g = torch.randn_like(xa), torch.randn_like(xg)
    drawn = torch.tensor([True, False, True])
    objective = PairObjective(pair)
    with torch.no_grad():
        loss, _ = objective(xa, xg, t, ctx, target_a, target_g, self_condition=drawn)
        _, first = pair(xa[drawn], xg[drawn], t[drawn], ctx[drawn])
        condition = torch.zeros_like(xg)
        condition[drawn] = first
        pa, pg = pair(xa, xg, t, ctx, geometry_condition=condition)
        want = torch.nn.functional.mse_loss(pa, target_a) + torch.nn.functional.mse_loss(pg, target_g)
        none, _ = objective(xa, xg, t, ctx, target_a, target_g, self_condition=torch.zeros(3, dtype=torch.bool))
        zeros, _ = objective(xa, xg, t, ctx, target_a, target_g)
    assert torch.allclose(loss, want, rtol=1e-5, atol=1e-6)
    assert torch.equal(none, zeros) and not torch.allclose(loss, zeros)
    # the gradient flows through the second pass only (the first estimate is a constant)
    loss, _ = objective(xa, xg, t, ctx, target_a, target_g, self_condition=drawn)
    loss.backward()
    assert float(pair.geometry.conv_in.weight.grad[:, pair.geometry_channels:].abs().sum()) > 0


def test_sampling_hands_each_call_the_previous_geometry_prediction():
    seen = []

    def network(x, t, context, condition):  # a pure function of its inputs, recording the condition
        seen.append(None if condition is None else condition.copy())
        return np.concatenate([x[:, :2] * 0.5, x[:, 2:] * 0.9 + t], axis=1)

    model = with_self_condition(network, split=2)
    x = np.random.default_rng(0).standard_normal((2, 5, 3, 3))
    first = model(x, 10, None)
    first_geometry = first[:, 2:].copy()
    first[:] = 0  # a caller writing into the prediction does not change the kept estimate
    second = model(x * 2, 5, None)[:, 2:]
    assert seen[0] is None
    assert np.array_equal(seen[1], first_geometry)
    assert seen[1].shape == (2, 3, 3, 3)
    # Guidance limited to an interval halves and doubles the batch (guided rows: uncond, then cond):
    third = model(x[1:], 1, None)[:, 2:]  # 2B -> B: the conditional half's estimate
    assert np.array_equal(seen[2], second[1:])
    model(x, 1, None)  # B -> 2B: both halves start from the conditional estimate
    assert np.array_equal(seen[3], np.concatenate([third, third]))
    model(np.concatenate([x, x[:1]]), 1, None)  # any other size: the kept rows do not fit, zeros
    assert seen[4] is None


def test_a_self_conditioned_run_trains_checkpoints_and_resumes_to_the_same_weights(tmp_path):
    from gimdiff_cli.train.sample_data import make_sample_data

    sample = make_sample_data(tmp_path / "sample", resolution=64)
    cfg = load_config(TINY, [f"data.path={sample['gims']}", f"base.path={sample['tiny_sd']}",
                             "base.geometry_encoding=patch", "base.geometry_self_condition=true", PAIR_STAGE,
                             "checkpoint_every=2", "log_every=1", "validation=null"])
    wa, wb = whole_and_resumed(cfg, tmp_path / "a", tmp_path / "b", 3)
    assert sorted(wa) == sorted(wb) and all(torch.equal(wa[k], wb[k]) for k in wa)
    config = json.loads((tmp_path / "a" / "model" / "pair" / "config.json").read_text())
    assert config["geometry_self_condition"] is True
    rows = [json.loads(line) for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["geometry"]) for r in rows if r.get("kind") == "pair")


def test_torch_and_onnx_bundles_generate_alike_and_use_the_condition(tmp_path, bundle):
    from exporters.onnx import export_onnx
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.runtime import open_backend
    from gimdiff_cli.train.checkpoint import write_bundle
    from gimdiff_cli.train.stages import open_models

    models = open_models(bundle, torch.device("cpu"))
    trained_exchange(models.pair)
    write_bundle(tmp_path / "bundle", models, (), 0)
    export_onnx(tmp_path / "bundle", tmp_path / "onnx")
    index = json.loads((tmp_path / "onnx" / "gimdiff_bundle.json").read_text())
    assert index["onnx"]["graphs"]["pair"]["inputs"][-1] == "geometry_condition"
    t, o = open_backend(tmp_path / "bundle"), open_backend(tmp_path / "onnx")
    assert t.self_conditioned and o.self_conditioned
    req = GenerateRequest(prompt="a red mushroom", seed=2, steps=4, resolution=16)
    a, b = generate(t, req).gims[0], generate(o, req).gims[0]
    assert (a.mask != b.mask).mean() < 0.01
    both = a.mask & b.mask
    assert both.any() and np.abs(a.xyz[both] - b.xyz[both]).max() < 1e-3
    t.self_conditioned = o.self_conditioned = False  # the same network fed zeros at every step: another sample
    c, d = generate(t, req).gims[0], generate(o, req).gims[0]
    assert not np.array_equal(a.xyz, c.xyz)
    both = c.mask & d.mask
    assert both.any() and np.abs(c.xyz[both] - d.xyz[both]).max() < 1e-3
