"""The geometry branch's pixel head (models/pixel_head.py): grown onto a trained pair it changes
nothing until trained; a `geometry_head` stage grows, trains, checkpoints and resumes it; the
bundle carries it through torch and ONNX."""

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
from gimdiff_cli.models.pixel_head import GeometryPixelHead  # noqa: E402
from gimdiff_cli.train.config import load_config  # noqa: E402

TINY = REPO / "configs" / "tiny.yaml"
# A patch-encoded run: a pair stage without, then one with a head (no `vae` stage: patches have nothing to train).
STAGES = ("stages=[{kind: pair, resolution: 16, batch_size: 4, steps: 4, warmup: 1, lr: 1.0e-3},"
          " {kind: pair, resolution: 16, batch_size: 4, steps: 6, warmup: 1, lr: 1.0e-3, geometry_head: 8}]")


@pytest.fixture(scope="module")
def patch_pair(tmp_path_factory):
    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.models.init_model import init_model

    root = tmp_path_factory.mktemp("head")
    path, _ = init_model(write_tiny_sd(root / "sd", "sd21"), root / "bundle", geometry_encoding="patch")
    return load_bundle(path)


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    from gimdiff_cli.train.sample_data import make_sample_data

    return make_sample_data(tmp_path_factory.mktemp("head_data") / "sample", resolution=64)


def patch_size(bundle) -> int:
    """The patch codec's p (the tiny bases' VAE factor), which a pixel head must match."""
    return int(bundle.geometry_vae.config.patch_size)


def inputs(pair, batch=2, size=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    xa = torch.randn(batch, pair.base.config.in_channels, size, size, generator=g)
    xg = torch.randn(batch, pair.geometry_channels, size, size, generator=g)
    ctx = torch.randn(batch, 5, pair.base.config.cross_attention_dim, generator=g)
    return xa, xg, torch.tensor([3, 700][:batch]), ctx


def test_a_grown_head_changes_no_prediction_until_trained(patch_pair):
    pair = CollaborativeUNet.from_config(patch_pair.pair.config)
    pair.load_state_dict(patch_pair.pair.state_dict())
    with torch.no_grad():
        for p in pair.communication.parameters():  # a trained exchange: the branches talk
            p.normal_(0, 0.05)
        before = pair(*inputs(pair))
        head = pair.add_geometry_head(width=8, patch_size=patch_size(patch_pair))
        after = pair(*inputs(pair))
    assert torch.equal(before[0], after[0]) and torch.equal(before[1], after[1])
    assert set(pair.config["geometry_head"]) == {"channels", "patch_size", "width", "time_dim"}
    assert {id(p) for p in head.parameters()} <= {id(p) for p in pair.trainable_parameters()}
    with pytest.raises(ValueError, match="already has"):
        pair.add_geometry_head(width=8, patch_size=patch_size(patch_pair))


def test_the_head_is_wired_in_and_rebuilt_from_the_config(patch_pair):
    pair = CollaborativeUNet.from_config(patch_pair.pair.config)
    pair.add_geometry_head(width=8, patch_size=patch_size(patch_pair))
    xa, xg, t, ctx = inputs(pair)
    pa, pg = pair(xa, xg, t, ctx)
    pg.square().mean().backward()
    assert float(pair.geometry_head.conv_out.weight.grad.abs().sum()) > 0  # the loss reaches the head
    with torch.no_grad():
        pair.geometry_head.conv_out.weight.normal_(0, 0.1)
        twin = CollaborativeUNet.from_config(json.loads(json.dumps(pair.config)))
        twin.load_state_dict(pair.state_dict())
        a, b = pair(xa, xg, t, ctx), twin(xa, xg, t, ctx)
        plain = CollaborativeUNet.from_config(patch_pair.pair.config)
        plain.load_state_dict({k: v for k, v in pair.state_dict().items() if not k.startswith("geometry_head.")})
        c = plain(xa, xg, t, ctx)
    assert torch.equal(a[1], b[1])
    assert not torch.allclose(a[1], c[1])  # the trained head moves the prediction
    assert torch.equal(a[0], c[0])  # and never the base's: it sits after the exchange, on the geometry output


def test_a_head_needs_patch_channels():
    with pytest.raises(ValueError, match="want all >= 1"):
        GeometryPixelHead(5, 4, 0, 16)
    x = torch.randn(1, 80, 3, 3)
    head = GeometryPixelHead(5, 4, 8, 16)
    assert torch.equal(head(x, torch.randn_like(x), torch.randn(1, 16)), x)  # zero-initialised output


def test_geometry_head_is_a_pair_stage_option(tmp_path):
    with pytest.raises(InputError, match="geometry_head"):
        load_config(TINY, ["stages.0.geometry_head=8"])  # stage 0 is the tiny config's vae stage
    assert load_config(TINY, ["stages.3.geometry_head=8"]).stages[3].geometry_head == 8


def test_a_head_stage_grows_trains_and_resumes_to_the_same_weights(tmp_path, sample):
    from gimdiff_cli.train.loop import train

    cfg = load_config(TINY, [f"data.path={sample['gims']}", f"base.path={sample['tiny_sd']}",
                             "base.geometry_encoding=patch", STAGES, "checkpoint_every=2", "log_every=1",
                             "validation=null"])
    # stopped mid head stage: the head must be grown again before its weights load
    wa, wb = whole_and_resumed(cfg, tmp_path / "a", tmp_path / "b", 7)
    assert sorted(wa) == sorted(wb) and any(k.startswith("pair.geometry_head.") for k in wa)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert float(wa["pair.geometry_head.conv_out.weight"].abs().max()) > 0  # trained away from zero
    config = json.loads((tmp_path / "a" / "model" / "pair" / "config.json").read_text())
    assert config["geometry_head"]["width"] == 8

    # A checkpoint with a head does not load into a config whose stages grow none.
    with pytest.raises(InputError, match="geometry_head"):
        no_head = load_config(TINY, [f"data.path={sample['gims']}", f"base.path={sample['tiny_sd']}",
                                     "base.geometry_encoding=patch", STAGES.replace(", geometry_head: 8", ""),
                                     "validation=null"])
        train(no_head, tmp_path / "b", resume=True)


def test_a_bundle_with_a_head_generates_alike_in_torch_and_onnx(tmp_path, patch_pair):
    from exporters.onnx import export_onnx
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.models.init_model import init_model
    from gimdiff_cli.runtime import open_backend
    from gimdiff_cli.train.checkpoint import write_bundle
    from gimdiff_cli.train.stages import open_models

    path, _ = init_model(write_tiny_sd(tmp_path / "sd", "sd21"), tmp_path / "init", geometry_encoding="patch")
    models = open_models(path, torch.device("cpu"))
    with torch.no_grad():
        models.pair.add_geometry_head(width=8, patch_size=patch_size(models)).conv_out.weight.normal_(0, 0.05)
    write_bundle(tmp_path / "bundle", models, (), 0)
    assert load_bundle(tmp_path / "bundle").pair.geometry_head.width == 8
    export_onnx(tmp_path / "bundle", tmp_path / "onnx")
    t, o = open_backend(tmp_path / "bundle"), open_backend(tmp_path / "onnx")
    req = GenerateRequest(prompt="a red mushroom", seed=2, steps=3, resolution=16)
    a, b = generate(t, req).gims[0], generate(o, req).gims[0]
    assert (a.mask != b.mask).mean() < 0.01
    both = a.mask & b.mask
    assert both.any() and np.abs(a.xyz[both] - b.xyz[both]).max() < 1e-3
