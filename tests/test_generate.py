"""Bundles, init-model and generation with tiny random SD-shaped models (no downloads)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import REPO
from tiny_sd import write_tiny_sd
from gimdiff_cli.errors import InputError
from gimdiff_cli.generate import GenerateRequest, generate
from gimdiff_cli.gim import load_gim
from gimdiff_cli.models.bundle import load_bundle, read_index
from gimdiff_cli.models.init_model import init_model
from gimdiff_cli.runtime import open_backend


@pytest.fixture(scope="module", params=["sd15", "sd21"])
def bundle(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(request.param)
    sd = write_tiny_sd(root / "sd", request.param)
    path, warnings = init_model(sd, root / "bundle")
    return {"sd": sd, "path": path, "warnings": warnings, "style": request.param}


def test_init_model_reads_the_base_and_keeps_its_weights(bundle):
    from diffusers import UNet2DConditionModel

    index = read_index(bundle["path"])
    assert index["backend"] == "torch" and index["latents"]["vae_scale_factor"] == 2
    b = load_bundle(bundle["path"])
    ref = UNet2DConditionModel.from_pretrained(bundle["sd"] / "unet").eval()
    ctx_dim = 32 if bundle["style"] == "sd15" else 48
    x, g = torch.randn(1, 4, 8, 8), torch.randn(1, 4, 8, 8)
    ctx = torch.randn(1, 77, ctx_dim)
    with torch.no_grad():
        pa, pg = b.pair(x, g, torch.tensor([500]), ctx)
        want = ref(x, 500, ctx).sample
    assert torch.allclose(pa, want, atol=1e-5), "the base is the SD folder's UNet, exchange at zero"
    assert pg.shape == g.shape
    assert all(not p.requires_grad for p in b.pair.base.parameters())
    if bundle["style"] == "sd15":
        assert any("predicts 'epsilon'" in w for w in bundle["warnings"])
    else:
        assert bundle["warnings"] == []


def test_generation_is_reproducible_and_seed_dependent(bundle):
    backend = open_backend(bundle["path"])
    req = dict(prompt="a red mushroom", steps=2, resolution=16)
    a = generate(backend, GenerateRequest(seed=1, **req)).gims[0]
    b = generate(backend, GenerateRequest(seed=1, **req)).gims[0]
    c = generate(backend, GenerateRequest(seed=2, **req)).gims[0]
    d = generate(backend, GenerateRequest(seed=1, **{**req, "prompt": "a blue chair"})).gims[0]
    assert np.array_equal(a.albedo, b.albedo) and np.array_equal(a.xyz, b.xyz) and np.array_equal(a.mask, b.mask)
    assert not np.array_equal(a.albedo, c.albedo)
    assert not np.array_equal(a.albedo, d.albedo)
    assert a.resolution == (16, 16) and a.meta["prompt"] == "a red mushroom"


def test_bundle_defaults_set_the_geometry_guidance(bundle):
    # (A fresh pair's geometry stream does not hear the text yet: zero exchange layers, no
    # cross-attention, so the scale's effect shows only in a trained model; here the plumbing.)
    backend = open_backend(bundle["path"])
    req = dict(prompt="a red mushroom", steps=2, resolution=16, seed=3, guidance=4.0)
    explicit = generate(backend, GenerateRequest(geometry_guidance=1.5, **req)).gims[0]
    same = generate(backend, GenerateRequest(**req)).gims[0]
    assert same.meta["geometry_guidance"] == 4.0 and explicit.meta["geometry_guidance"] == 1.5
    backend.settings.setdefault("defaults", {})["geometry_guidance"] = 1.5
    try:
        default = generate(backend, GenerateRequest(**req)).gims[0]
    finally:
        del backend.settings["defaults"]["geometry_guidance"]
    assert default.meta["geometry_guidance"] == 1.5 and np.array_equal(default.xyz, explicit.xyz)


def test_the_guidance_interval_comes_from_the_request_or_the_bundle(bundle):
    backend = open_backend(bundle["path"])
    req = dict(prompt="a red mushroom", steps=3, resolution=16, seed=3, guidance=4.0)
    everywhere = generate(backend, GenerateRequest(**req)).gims[0]
    unguided = generate(backend, GenerateRequest(**{**req, "guidance": 1.0})).gims[0]
    nowhere = generate(backend, GenerateRequest(guidance_interval=(0.0, 1e-9), **req)).gims[0]
    assert np.array_equal(nowhere.albedo, unguided.albedo) and np.array_equal(nowhere.xyz, unguided.xyz)
    assert not np.array_equal(everywhere.albedo, unguided.albedo)
    assert nowhere.meta["guidance_interval"] == [0.0, 1e-9] and "guidance_interval" not in everywhere.meta
    backend.settings.setdefault("defaults", {})["guidance_interval"] = [0.0, 1e-9]
    try:
        default = generate(backend, GenerateRequest(**req)).gims[0]
        # (0, inf) in a request overrides the bundle's interval: guidance at every step again
        override = generate(backend, GenerateRequest(guidance_interval=(0.0, None), **req)).gims[0]
    finally:
        del backend.settings["defaults"]["guidance_interval"]
    assert np.array_equal(default.albedo, unguided.albedo)
    assert np.array_equal(override.albedo, everywhere.albedo) and np.array_equal(override.xyz, everywhere.xyz)
    with pytest.raises(InputError, match="guidance interval"):
        generate(backend, GenerateRequest(guidance_interval=(2.0, 1.0), **req))
    backend.settings["defaults"]["guidance_interval"] = "wide"
    try:
        with pytest.raises(InputError, match="defaults: guidance interval 'wide'"):
            generate(backend, GenerateRequest(**req))
    finally:
        del backend.settings["defaults"]["guidance_interval"]


def _force_mask(bundle_path, sign: float):
    """Make the geometry decoder's mask channel constant: +1 everywhere or -1 everywhere."""
    from safetensors.torch import load_file, save_file

    f = bundle_path / "geometry_vae" / "model.safetensors"
    state = load_file(str(f))
    state["decoder.conv_out.weight"][-1] = 0
    state["decoder.conv_out.bias"][-1] = 100.0 * sign
    save_file(state, str(f))


def cli(*args, env=None):
    e = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    return subprocess.run([sys.executable, "-m", "gimdiff_cli", *map(str, args)], capture_output=True,
                          text=True, env=e, timeout=600)


def test_generate_command_writes_meshes_gims_and_previews(tmp_path, gltf_validate):
    sd = write_tiny_sd(tmp_path / "sd", "sd21")
    path, _ = init_model(sd, tmp_path / "bundle")
    _force_mask(path, +1.0)
    out = cli("generate", "a red mushroom", "-o", tmp_path / "m.glb", "--steps", "2", "--resolution", "16",
              "--num-samples", "2", "--save-gim", tmp_path / "m.npz", "--preview", tmp_path / "m.png",
              env={"GIMDIFF_MODEL": str(path)})
    assert out.returncode == 0, out.stderr
    names = sorted(os.path.basename(p) for p in out.stdout.splitlines())
    assert names == ["m_000.glb", "m_000.npz", "m_000.png", "m_001.glb", "m_001.npz", "m_001.png"]
    gim = load_gim(tmp_path / "m_000.npz")
    assert gim.mask.all() and len(gim.chart_ids) == 1
    for report in gltf_validate(tmp_path / "m_000.glb", tmp_path / "m_001.glb"):
        assert report["errors"] == 0, report


def test_empty_surface_still_saves_the_gim_and_fails(tmp_path):
    sd = write_tiny_sd(tmp_path / "sd", "sd21")
    path, _ = init_model(sd, tmp_path / "bundle")
    _force_mask(path, -1.0)
    out = cli("generate", "x", "--model", path, "-o", tmp_path / "m.glb", "--steps", "1", "--resolution", "16",
              "--save-gim", tmp_path / "m.npz")
    assert out.returncode == 1 and "no surface survived" in out.stderr and "Traceback" not in out.stderr
    assert load_gim(tmp_path / "m.npz").valid_pixels == 0
    assert not (tmp_path / "m.glb").exists()


def test_generate_without_a_model_uses_the_embedded_one(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "GIMDIFF_MODEL"}
    out = subprocess.run([sys.executable, "-m", "gimdiff_cli", "generate", "a red mug", "-o", str(tmp_path / "m.glb")],
                         capture_output=True, text=True, env={**env, "PYTHONPATH": str(REPO)}, timeout=120)
    shipped = REPO / "gimdiff_cli" / "assets" / "default_model" / "onnx" / "gimdiff_bundle.json"
    if shipped.is_file():
        assert out.returncode == 0, out.stderr[-2000:]
        assert out.stdout.splitlines() == [str(tmp_path / "m.glb")] and "default_model/onnx" in out.stderr
    else:
        assert out.returncode == 1 and "embedded default model is missing" in out.stderr, out.stderr


def test_bundle_problems_are_named(tmp_path):
    sd = write_tiny_sd(tmp_path / "sd", "sd15")
    path, _ = init_model(sd, tmp_path / "bundle")
    (path / "albedo_vae" / "model.safetensors").unlink()
    with pytest.raises(InputError, match="albedo_vae/model.safetensors: missing"):
        load_bundle(path)
    path, _ = init_model(sd, tmp_path / "bundle2")
    config = json.loads((path / "geometry_vae" / "config.json").read_text())
    config["latent_channels"] = 8
    (path / "geometry_vae" / "config.json").write_text(json.dumps(config))
    with pytest.raises(InputError, match=r"geometry_vae/model.safetensors: .* has shape"):
        load_bundle(path)
    with pytest.raises(InputError, match="gimdiff_bundle.json: missing"):
        read_index(sd)
    # A base folder with only pickled weights is refused, never unpickled.
    (sd / "unet" / "diffusion_pytorch_model.safetensors").rename(sd / "unet" / "diffusion_pytorch_model.bin")
    with pytest.raises(InputError, match="only pickle weights"):
        init_model(sd, tmp_path / "bundle3")


def test_charts_smaller_than_a_latent_cell_are_dropped():
    from gimdiff_cli.generate import to_gim

    geometry = np.zeros((32, 32, 5), np.float32)
    geometry[..., -1] = -1.0
    geometry[2:12, 2:12, -1] = 1.0    # a 100-pixel chart
    geometry[20:23, 20:23, -1] = 1.0  # a 9-pixel speck
    albedo = np.zeros((32, 32, 3), np.uint8)
    kept = to_gim(albedo, geometry, "cossin", meta={}, min_chart_pixels=16)
    assert kept.valid_pixels == 100 and len(kept.chart_ids) == 1
    every = to_gim(albedo, geometry, "cossin", meta={}, min_chart_pixels=0)
    assert every.valid_pixels == 109 and len(every.chart_ids) == 2


def test_bf16_unets_keep_a_float32_sampler_state_and_decode_positions_in_float32(bundle):
    """--dtype bfloat16 (issue 16): only the UNets run in bf16. The sampler state, the guidance
    arithmetic and the geometry decoding stay float32, so the result is nearer the float32 one than
    a bf16 state would be."""
    fp32, bf16 = open_backend(bundle["path"], dtype="float32"), open_backend(bundle["path"], dtype="bfloat16")
    assert bf16.dtype == torch.bfloat16 and bf16.bundle.geometry_vae.dtype == torch.float32
    req = GenerateRequest(prompt="a red mushroom", seed=3, steps=4, resolution=16)
    a = generate(fp32, req).gims[0]
    b = generate(bf16, req).gims[0]
    x = bf16.initial_noise((1, 8, 8, 8), 0)
    assert x.dtype == torch.float32
    out = bf16.pair(x, 999, bf16.encode_text([""]))
    assert out.dtype == torch.float32
    # the same latents decode to the same positions on both
    _, g32 = fp32.decode(x)
    _, g16 = bf16.decode(x)
    np.testing.assert_array_equal(g32, g16)
    both = a.mask & b.mask
    assert both.any() and (a.mask != b.mask).mean() < 0.1
    # bf16 rounds at ~3 significant digits; whole-pipeline differences stay well under that of the state itself
    assert np.abs(a.xyz[both] - b.xyz[both]).mean() < 0.05
