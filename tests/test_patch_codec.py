"""The lossless patch geometry encoding (models/patch_codec.py), its x0-predicting geometry
stream (sampling/streams.py) and its training loss (train/stages.py), on tiny bundles."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")

from conftest import grid_gim  # noqa: E402
from tiny_sd import write_tiny_sd  # noqa: E402
from gimdiff_cli.errors import InputError  # noqa: E402
from gimdiff_cli.gim import to_model_space  # noqa: E402
from gimdiff_cli.models.patch_codec import PatchGeometryCodec, pad_positions  # noqa: E402
from gimdiff_cli.sampling import (Schedule, prediction_to_x0_eps, sample_ddim, sample_dpmpp_2m,  # noqa: E402
                                  sample_to_prediction, with_geometry_prediction)


def model_space_input(gim, azimuth="cossin") -> torch.Tensor:
    """A GIM -> the (1, C + 1, H, W) input the data pipeline makes (mask as +-1 last)."""
    pos = to_model_space(gim.xyz, azimuth)
    pos[~gim.mask] = 0.0
    x = np.concatenate([pos, np.where(gim.mask, 1.0, -1.0)[..., None]], -1).astype(np.float32)
    return torch.from_numpy(x).permute(2, 0, 1)[None]


@pytest.fixture(scope="module")
def patch_bundle(tmp_path_factory):
    from gimdiff_cli.models.init_model import init_model

    root = tmp_path_factory.mktemp("patch")
    path, _ = init_model(write_tiny_sd(root / "sd", "sd21"), root / "bundle", geometry_encoding="patch")
    return path


def test_round_trip_is_exact_inside_the_mask_and_keeps_the_mask():
    gim = grid_gim(32, 40, chart_cols=3, gap=2)
    x = model_space_input(gim)
    codec = PatchGeometryCodec(in_channels=5, patch_size=4)
    posterior = codec.encode(x).latent_dist
    assert tuple(posterior.mean.shape) == (1, 80, 8, 10) and float(posterior.std.abs().max()) == 0.0
    y = codec.decode(posterior.mean).sample
    inside = x[:, -1:] > 0
    assert torch.equal(y[:, -1], x[:, -1])
    assert torch.equal(torch.where(inside, y[:, :-1], 0), x[:, :-1])


def test_latent_cells_are_pixel_aligned_patches():
    x = torch.randn(1, 5, 8, 8)
    x[:, -1] = 1.0
    z = PatchGeometryCodec(patch_size=4, pad=0).encode(x).latent_dist.mean
    # channel c of pixel (i, j) of patch (a, b) sits at latent channel c * 16 + i * 4 + j of cell (a, b)
    for c, i, j, a, b in [(0, 0, 0, 0, 0), (2, 1, 3, 1, 0), (4, 3, 2, 1, 1)]:
        assert z[0, c * 16 + i * 4 + j, a, b] == x[0, c, 4 * a + i, 4 * b + j]


def test_padding_extends_charts_outward_and_never_changes_them():
    gim = grid_gim(16, 24, chart_cols=2, gap=6)
    x = model_space_input(gim)
    inside = (x[:, -1:] > 0).float()
    padded = pad_positions(x[:, :-1], inside, rings=2)
    assert torch.equal(padded * inside, x[:, :-1] * inside)
    cols = torch.arange(24)
    gap = (cols >= 9) & (cols < 15)  # chart 0 is columns 0..8, chart 1 columns 15..23
    near = torch.zeros(24, dtype=torch.bool)
    near[[9, 10, 13, 14]] = True
    assert (padded[0, :, :, near].abs().sum(0) > 0).all(), "two rings on each side are filled"
    assert (padded[0, :, :, gap & ~near] == 0).all(), "beyond the rings: zero"
    # the first ring continues the chart: it is the mean of its valid neighbours (here the
    # last column's values, up to the vertical 3-tap average)
    assert torch.allclose(padded[0, :, 4:-4, 9], x[0, :-1, 4:-4, 8], atol=0.05)


def test_codec_rejects_bad_shapes():
    codec = PatchGeometryCodec()
    with pytest.raises(ValueError, match="multiples of 4"):
        codec.encode(torch.zeros(1, 5, 10, 12))
    with pytest.raises(ValueError, match="want \\(B, 80"):
        codec.decode(torch.zeros(1, 4, 4, 4))


def test_init_model_patch_bundle_saves_loads_and_names_its_prediction(patch_bundle):
    from gimdiff_cli.models.bundle import load_bundle

    index = json.loads((patch_bundle / "gimdiff_bundle.json").read_text())
    factor = index["latents"]["vae_scale_factor"]
    assert index["latents"]["geometry_prediction"] == "sample"
    assert index["latents"]["geometry_channels"] == 5 * factor**2
    b = load_bundle(patch_bundle)
    assert isinstance(b.geometry_vae, PatchGeometryCodec) and b.geometry_vae.config.patch_size == factor
    assert b.pair.geometry.conv_in.in_channels == 5 * factor**2
    assert b.pair.geometry.conv_out.out_channels == 5 * factor**2


def test_sample_prediction_rewrites_exactly_into_v_and_epsilon():
    rng = np.random.default_rng(0)
    x0, x = rng.standard_normal((2, 3, 4, 4)), rng.standard_normal((2, 3, 4, 4))
    for abar in (0.0, 0.3, 0.999):
        alpha, sigma = abar**0.5, (1 - abar) ** 0.5
        for kind in ("v_prediction", "epsilon"):
            if kind == "epsilon" and alpha == 0:
                continue  # epsilon has no x0 at zero SNR, by definition
            pred = sample_to_prediction(x0, x, alpha, sigma, kind)
            back, eps = prediction_to_x0_eps(pred, x, alpha, sigma, kind)
            assert np.allclose(back, x0) and np.allclose(alpha * x0 + sigma * eps, x)
    with pytest.raises(ValueError, match="sigma = 0"):
        sample_to_prediction(x0, x, 1.0, 0.0, "v_prediction")


@pytest.mark.parametrize("sampler", [sample_ddim, sample_dpmpp_2m])
def test_an_x0_stream_that_knows_the_answer_ends_on_it(sampler):
    """A geometry stream that always predicts the same clean sample must end there under every
    sampler, while the other stream's v predictions pass through untouched."""
    schedule = Schedule.from_config({"rescale_betas_zero_snr": True, "prediction_type": "v_prediction",
                                     "timestep_spacing": "trailing"})
    rng = np.random.default_rng(1)
    target = rng.standard_normal((1, 6, 4, 4))
    seen = []

    def pair(x, t, context):
        seen.append(t)
        v_albedo = np.zeros_like(x[:, :2])  # v = 0: x0 = alpha x, a valid prediction to pass through
        return np.concatenate([v_albedo, np.repeat(target, x.shape[0], 0)], axis=1)

    model = with_geometry_prediction(pair, schedule, split=2, geometry_prediction="sample")
    x = rng.standard_normal((1, 8, 4, 4))
    out = sampler(lambda x_, t: model(x_, t, None), x, schedule, schedule.sampling_timesteps(10))
    assert np.allclose(out[:, 2:], target, atol=1e-6)
    assert len(seen) == 10
    assert with_geometry_prediction(pair, schedule, 2, None) is pair
    assert with_geometry_prediction(pair, schedule, 2, "v_prediction") is pair
    with pytest.raises(ValueError, match="geometry prediction"):
        with_geometry_prediction(pair, schedule, 2, "flow")


def pair_inputs(models, t, **prepare):
    """A 16 x 16 two-chart GIM, three captions, timesteps t -> (gim, `stages.prepare` pair inputs
    (`prepare`: its keyword arguments), the codec's unscaled latent of the batch)."""
    from gimdiff_cli.train import stages

    gim = grid_gim(16, 16, chart_cols=2, gap=2)
    batch = {"geometry": model_space_input(gim).repeat(3, 1, 1, 1), "albedo": torch.zeros(3, 3, 16, 16),
             "caption": ["a box", "", "a ball"], "seed": [0, 1, 2], "timestep": t}
    inputs = stages.prepare("pair", models, batch, torch.device("cpu"), **prepare)
    return gim, inputs, models.geometry_vae.encode(batch["geometry"]).latent_dist.mean


def test_pair_training_on_patches_targets_x0_with_clamped_weights(patch_bundle):
    from gimdiff_cli.train import stages

    models = stages.open_models(patch_bundle, torch.device("cpu"))
    assert models.geometry_prediction == "sample"
    t = torch.tensor([models.schedule.num_train_timesteps - 1, 500, 0])
    w = stages.sample_loss_weight(models, t)
    assert w[0] == pytest.approx(1.0) and w[2] == pytest.approx(stages.SAMPLE_LOSS_CAP)
    assert 1.0 < w[1] <= stages.SAMPLE_LOSS_CAP
    _, inputs, z = pair_inputs(models, t)
    assert torch.equal(inputs["target_g"], z)  # x0 itself (scale 1, shift 0)
    assert torch.equal(inputs["weight_g"], w)
    loss, parts = stages.objective("pair", models)(**inputs)
    assert torch.isfinite(loss) and parts["geometry"] > 0
    with pytest.raises(InputError, match="nothing to train"):
        stages.objective("vae", models)


def test_the_x0_weight_cap_is_a_pair_stage_option(patch_bundle, tmp_path):
    """`geometry_loss_cap`: min(1 / sigma^2, cap) with the stage's cap, through `prepare`; pair
    stages of x0-predicting branches only; the config's default is the module's."""
    from gimdiff_cli.models.init_model import init_model
    from gimdiff_cli.train import stages
    from gimdiff_cli.train.config import StageConfig, load_config

    models = stages.open_models(patch_bundle, torch.device("cpu"))
    t = torch.tensor([models.schedule.num_train_timesteps - 1, 500, 0])
    inverse_var = 1.0 / (1.0 - float(models.schedule.alphas_cumprod[0]))
    assert inverse_var > 100  # t = 0 is far above both caps
    w = stages.sample_loss_weight(models, t, cap=100.0)
    assert w[0] == pytest.approx(1.0) and w[2] == pytest.approx(100.0)
    _, default, _ = pair_inputs(models, t)
    _, capped, _ = pair_inputs(models, t, loss_cap=100.0)
    assert torch.equal(capped["weight_g"], w)
    assert float(default["weight_g"][-1]) == pytest.approx(stages.SAMPLE_LOSS_CAP)
    assert StageConfig(kind="pair").geometry_loss_cap == stages.SAMPLE_LOSS_CAP

    tiny = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"
    assert load_config(tiny, ["stages.3.geometry_loss_cap=50"]).stages[3].geometry_loss_cap == 50
    for bad in ("stages.3.geometry_loss_cap=0.5", "stages.0.geometry_loss_cap=50"):  # below 1; a vae stage
        with pytest.raises(InputError, match="geometry_loss_cap"):
            load_config(tiny, [bad])
    stages.objective("pair", models, loss_cap=50.0)  # x0 patches: fine
    vae_bundle, _ = init_model(write_tiny_sd(tmp_path / "sd", "sd21"), tmp_path / "vae_bundle")
    with pytest.raises(InputError, match="geometry_loss_cap needs the patch"):
        stages.objective("pair", stages.open_models(vae_bundle, torch.device("cpu")), loss_cap=50.0)


def test_a_patch_bundle_exports_to_onnx_and_generates_the_same(patch_bundle, tmp_path):
    from exporters.onnx import export_onnx
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.runtime import open_backend

    export_onnx(patch_bundle, tmp_path / "onnx")
    t, o = open_backend(patch_bundle), open_backend(tmp_path / "onnx")
    assert o.settings["latents"]["geometry_prediction"] == "sample"
    req = GenerateRequest(prompt="a red mushroom", seed=2, steps=3, resolution=16)
    a, b = generate(t, req).gims[0], generate(o, req).gims[0]
    assert (a.mask != b.mask).mean() < 0.01
    both = a.mask & b.mask
    assert both.any() and np.abs(a.xyz[both] - b.xyz[both]).max() < 1e-3


def test_a_scaled_patch_encoding_trains_on_scaled_x0_and_decodes_back(tmp_path):
    """base.geometry_scale: the codec multiplies the patches before diffusion (input scaling); the
    loss is still on model-space x0 (weights divided by the scale squared), and both backends
    divide it out again when decoding."""
    from exporters.onnx import export_onnx
    from gimdiff_cli.models.init_model import init_model
    from gimdiff_cli.runtime import open_backend
    from gimdiff_cli.train import stages

    scale = 0.25
    bundle, _ = init_model(write_tiny_sd(tmp_path / "sd", "sd21"), tmp_path / "bundle", geometry_encoding="patch",
                           geometry_scale=scale)
    models = stages.open_models(bundle, torch.device("cpu"))
    assert models.geometry_vae.config.scaling_factor == scale
    # a config's geometry_scale cannot silently disagree with a bundle it starts from
    assert stages.start_bundle(bundle, tmp_path / "run", True, lambda: None, geometry_scale=scale) == bundle
    with pytest.raises(InputError, match="scaling_factor 0.25"):
        stages.start_bundle(bundle, tmp_path / "run", True, lambda: None, geometry_scale=0.5)
    t = torch.tensor([999, 500, 0])
    gim, inputs, z = pair_inputs(models, t)
    geometry = model_space_input(gim)
    assert torch.equal(inputs["target_g"], z * scale)
    assert float(inputs["target_g"].abs().max()) == pytest.approx(scale)  # the +-1 mask, scaled
    unscaled = (1.0 / (1.0 - torch.tensor(models.schedule.alphas_cumprod, dtype=torch.float64)[t])).clamp_max(
        stages.SAMPLE_LOSS_CAP)
    assert torch.allclose(inputs["weight_g"], (unscaled / scale**2).float())

    export_onnx(bundle, tmp_path / "onnx")
    albedo = torch.zeros(1, int(models.pair.base.config.in_channels), *z.shape[-2:])
    x = torch.cat([albedo, z[:1] * scale], dim=1)
    for backend, latent in ((open_backend(bundle), x), (open_backend(tmp_path / "onnx"), x.numpy())):
        _, decoded = backend.decode(latent)
        inside = gim.mask
        assert np.allclose(decoded[0][..., -1], np.where(inside, 1.0, -1.0), atol=1e-3)
        assert np.allclose(decoded[0][inside][:, :-1], geometry[0, :-1].permute(1, 2, 0).numpy()[inside], atol=1e-3)


def test_a_geometry_scale_is_for_patches_only(tmp_path):
    from gimdiff_cli.models.init_model import init_model
    from gimdiff_cli.train.config import BaseModelConfig

    with pytest.raises(ValueError, match="only for geometry_encoding 'patch'"):
        BaseModelConfig(path="x", geometry_scale=0.5)
    with pytest.raises(ValueError, match="positive"):
        BaseModelConfig(path="x", geometry_encoding="patch", geometry_scale=0.0)
    assert BaseModelConfig(path="x", geometry_encoding="patch", geometry_scale=0.5).geometry_scale == 0.5
    with pytest.raises(InputError, match="patch encoding only"):
        init_model(write_tiny_sd(tmp_path / "sd", "sd21"), tmp_path / "b", geometry_scale=0.5)


def test_init_model_cli_takes_a_geometry_scale(tmp_path):
    from click.testing import CliRunner

    from gimdiff_cli.cli import main

    sd = write_tiny_sd(tmp_path / "sd", "sd21")
    runner = CliRunner()
    out = runner.invoke(main, ["init-model", "--base", str(sd), "-o", str(tmp_path / "b"), "--geometry-encoding",
                               "patch", "--geometry-scale", "0.5"])
    assert out.exit_code == 0, out.output
    assert json.loads((tmp_path / "b" / "geometry_vae" / "config.json").read_text())["scaling_factor"] == 0.5
    bad = runner.invoke(main, ["init-model", "--base", str(sd), "-o", str(tmp_path / "c"), "--geometry-scale", "0.5"])
    assert bad.exit_code != 0 and "patch encoding only" in bad.output and not (tmp_path / "c").exists()
    assert runner.invoke(main, ["init-model", "--base", str(sd), "-o", str(tmp_path / "d"), "--geometry-encoding",
                                "patch", "--geometry-scale", "0"]).exit_code == 2
