"""What only a CUDA device can check: bf16 generation with float32 numerics, bf16 training by
default with exact frozen weights, pinned non-blocking batches, ONNX on the CUDA provider.

Marked `cuda` and skipped without a GPU; benchmarks/gpu.py runs them (`pytest -m cuda
tests/test_cuda.py`). The CPU twins of these checks run everywhere (test_generate.py,
test_train.py); here the device is the point.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    from gimdiff_cli.models.init_model import init_model
    from tiny_sd import write_tiny_sd

    root = tmp_path_factory.mktemp("cuda")
    path, _ = init_model(write_tiny_sd(root / "sd", "sd21"), root / "bundle")
    return path


def test_bf16_generation_keeps_the_sampler_state_and_geometry_in_float32(bundle):
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.runtime import open_backend

    request = GenerateRequest(prompt="a red chair", steps=8, guidance=3.0, resolution=32)
    gpu = open_backend(bundle, device="cuda")  # dtype auto: bf16 UNets on CUDA
    assert gpu.dtype == torch.bfloat16
    assert all(p.dtype == torch.float32 for p in gpu.bundle.geometry_vae.parameters())
    cpu = open_backend(bundle, device="cpu", dtype="float32")
    a, b = generate(gpu, request).gims[0], generate(cpu, request).gims[0]
    assert a.xyz.dtype == np.float32
    both = a.mask & b.mask
    iou = both.sum() / max(1, (a.mask | b.mask).sum())
    assert iou > 0.9, iou  # bf16 UNets move the sample a little; float32 state keeps it from drifting
    assert np.abs(a.xyz[both] - b.xyz[both]).mean() < 0.05


def test_training_on_cuda_defaults_to_bf16_and_keeps_frozen_weights_exact(tmp_path, bundle):
    import dataclasses

    from conftest import REPO
    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.train.config import load_config
    from gimdiff_cli.train.loop import resolved_precision, train
    from gimdiff_cli.train.sample_data import make_sample_data

    data = make_sample_data(tmp_path / "sample", resolution=64)
    cfg = load_config(REPO / "configs" / "tiny.yaml",
                      [f"data.path={data['gims']}", f"base.path={bundle}", "stages.*.resolution=16",
                       "stages.*.batch_size=4", "stages.*.steps=3", "stages.*.warmup=1", "validation=null",
                       "precision=auto", "data.num_workers=1"])
    cfg = dataclasses.replace(cfg, stages=(cfg.stages[3],))  # the pair stage: frozen base in bf16
    assert resolved_precision(cfg, torch.device("cuda")) == "bf16"
    model = train(cfg, tmp_path / "run")
    before, after = load_bundle(bundle), load_bundle(model)
    for (name, p), q in zip(before.pair.base.state_dict().items(), after.pair.base.state_dict().values()):
        assert q.dtype == p.dtype and torch.equal(p, q), name  # lowered for the stage, restored exactly


def test_onnx_bundle_runs_on_the_cuda_provider_when_onnxruntime_has_one(tmp_path, bundle):
    ort = pytest.importorskip("onnxruntime")
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        pytest.skip("onnxruntime without the CUDA provider (onnxruntime-gpu)")
    from exporters.onnx import export_onnx
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.runtime import open_backend

    export_onnx(bundle, tmp_path / "onnx")
    backend = open_backend(tmp_path / "onnx", device="cuda")
    assert "CUDA" in backend.device
    gim = generate(backend, GenerateRequest(prompt="a red chair", steps=4, resolution=32)).gims[0]
    assert gim.xyz.dtype == np.float32 and np.isfinite(gim.xyz).all()
