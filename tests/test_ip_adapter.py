"""IP-Adapter on the base: a tiny random adapter and CLIP vision encoder written by the test."""

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import save_file

from test_models_pair import tiny_ip_adapter_state_dict
from tiny_sd import write_tiny_sd
from gimdiff_cli.errors import InputError
from gimdiff_cli.generate import GenerateRequest, generate
from gimdiff_cli.models.init_model import init_model
from gimdiff_cli.runtime import open_backend


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    root = tmp_path_factory.mktemp("ip")
    bundle, _ = init_model(write_tiny_sd(root / "sd", "sd15"), root / "bundle")
    backend = open_backend(bundle)
    nested = tiny_ip_adapter_state_dict(backend.bundle.pair.base, clip_dim=16)
    flat = {f"{head}.{k}": v.contiguous() for head, d in nested.items() for k, v in d.items()}
    (root / "ip").mkdir()
    save_file(flat, str(root / "ip" / "ip-adapter.safetensors"))
    torch.manual_seed(0)
    enc = CLIPVisionModelWithProjection(CLIPVisionConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                                                         num_attention_heads=2, image_size=32, patch_size=8,
                                                         projection_dim=16))
    enc.save_pretrained(root / "ip" / "image_encoder")
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (40, 50, 3), dtype=np.uint8)).save(root / "style.png")
    Image.fromarray(np.full((40, 50, 3), 200, np.uint8)).save(root / "style2.png")
    return root, bundle


def test_style_image_steers_the_albedo_and_leaves_geometry_weights_alone(setup):
    root, bundle = setup
    req = dict(prompt="a mug", steps=2, resolution=16, seed=3)
    plain = generate(open_backend(bundle), GenerateRequest(**req)).gims[0]
    backend = open_backend(bundle)
    before = {k: v.clone() for k, v in backend.bundle.pair.geometry.state_dict().items()}
    style = backend.attach_style(root / "ip" / "ip-adapter.safetensors", root / "style.png")
    assert style.shape == (1, 1, 16)
    styled = generate(backend, GenerateRequest(style=style, **req)).gims[0]
    other = generate(backend, GenerateRequest(style=backend.attach_style(
        root / "ip" / "ip-adapter.safetensors", root / "style2.png"), **req)).gims[0]
    assert not np.array_equal(plain.albedo, styled.albedo)
    assert not np.array_equal(styled.albedo, other.albedo), "the image matters, not just the adapter"
    after = backend.bundle.pair.geometry.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert all(not p.requires_grad for p in backend.bundle.pair.base.parameters())


def test_bad_adapter_files_are_named(setup, tmp_path):
    root, bundle = setup
    backend = open_backend(bundle)
    save_file({"something.weight": torch.zeros(2)}, str(tmp_path / "bad.safetensors"))
    with pytest.raises(InputError, match="bad.safetensors: unexpected tensor"):
        backend.attach_style(tmp_path / "bad.safetensors", root / "style.png")
    (tmp_path / "not.png").write_bytes(b"nope")
    with pytest.raises(InputError, match="not.png: cannot read as an image"):
        backend.attach_style(root / "ip" / "ip-adapter.safetensors", tmp_path / "not.png")
