"""The GPU check: what only a GPU can measure, in one script that finishes within 8 minutes on one H100.

    python benchmarks/gpu.py [--out results.json]      # on a CUDA machine
    python benchmarks/gpu.py --dry                      # the same code paths, tiny sizes, on the CPU (a test runs it)

1. **Generation, end to end, at paper size.** An SD-2.1-shaped folder with random weights (UNet,
   VAE and an OpenCLIP-H-shaped text encoder from the configs in _sd21.py / train.py; nothing is
   downloaded) goes through `init-model`, `open_backend` (bf16 on CUDA, SDPA attention, sampler
   state and geometry decoding float32), `generate` at 768 px with 25 DPM-Solver++ steps and
   guidance, mesh extraction and GLB export: seconds per stage. Target: <= 2.5 s for the sampling
   and decoding (the arithmetic floor is about 0.3 s).
2. **Training throughput.** One pair-stage step as `gimdiff train` runs it (benchmarks/train.py
   `gpu_pair`: stages.prepare + PairObjective + AdamW, bf16 autocast) at 256 px (batch 6, the
   paper's 48 over 8 GPUs) and at 768 px (batch 1) with gradient checkpointing: s/step,
   samples/s, peak memory; and the paper's schedule on 8 such GPUs from them.
3. **The tests that need CUDA**: `pytest -m cuda tests/test_cuda.py` (skipped without a GPU).

Prints Markdown tables (for docs/benchmarks.md) and, with --out, writes every number as JSON.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))
from _common import machine, table  # noqa: E402

import torch  # noqa: E402

from _sd21 import SD21_UNET, SD21_VAE  # noqa: E402
from train import PAPER, SD21_TEXT, SMALL_TEXT, SMALL_UNET, SMALL_VAE, gpu_pair  # noqa: E402

REPO = HERE.parent


def write_sd_folder(path: Path, unet: dict, vae: dict, text: dict, seed: int = 0) -> Path:
    """A diffusers SD 2.x folder with random weights from the given configs (zero-SNR v-prediction,
    trailing spacing) and the library's tiny CLIP tokenizer; returns `path`."""
    from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel
    from transformers.utils import logging as hf_logging

    from gimdiff_cli.train.tiny_base import write_tiny_tokenizer

    torch.manual_seed(seed)
    UNet2DConditionModel(**unet).save_pretrained(path / "unet")
    AutoencoderKL(**vae).save_pretrained(path / "vae")
    DDIMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012, clip_sample=False,
                  set_alpha_to_one=False, prediction_type="v_prediction", rescale_betas_zero_snr=True,
                  timestep_spacing="trailing").save_pretrained(path / "scheduler")
    write_tiny_tokenizer(path / "tokenizer")
    hf_logging.disable_progress_bar()  # a table, not progress bars, on stdout
    CLIPTextModel(CLIPTextConfig(**{**text, "bos_token_id": 0, "eos_token_id": 1, "pad_token_id": 1})
                  ).save_pretrained(path / "text_encoder")
    (path / "model_index.json").write_text(json.dumps({
        "_class_name": "StableDiffusionPipeline", "unet": ["diffusers", "UNet2DConditionModel"],
        "vae": ["diffusers", "AutoencoderKL"], "scheduler": ["diffusers", "DDIMScheduler"],
        "text_encoder": ["transformers", "CLIPTextModel"], "tokenizer": ["transformers", "CLIPTokenizer"]}))
    return path


def end_to_end(unet: dict, vae: dict, text: dict, resolution: int, steps: int, device: str) -> dict:
    """Seconds of each stage of `gimdiff generate` for an SD-shaped random model (module docstring)."""
    from exporters.glb import glb_bytes
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.mesh import extract_mesh
    from gimdiff_cli.models.init_model import init_model
    from gimdiff_cli.runtime import open_backend

    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        sd = write_sd_folder(Path(tmp) / "sd", unet, vae, text)
        bundle, _ = init_model(sd, Path(tmp) / "bundle")
        out["build_s"] = time.perf_counter() - t
        t = time.perf_counter()
        backend = open_backend(bundle, device=device)
        sync()
        out["load_s"] = time.perf_counter() - t
        request = GenerateRequest(prompt="a wooden chair with a red cushion", steps=steps, guidance=5.0,
                                  resolution=resolution)
        generate(backend, GenerateRequest(prompt="warm up", steps=2, resolution=resolution))  # kernels, allocator
        sync()
        t = time.perf_counter()
        result = generate(backend, request)
        sync()
        out["generate_s"] = time.perf_counter() - t
        out.update({f"{k}_s": v for k, v in result.timings.items()})
        t = time.perf_counter()
        mesh = extract_mesh(result.gims[0])
        out["extract_s"] = time.perf_counter() - t
        t = time.perf_counter()
        if mesh.parts:
            glb_bytes(mesh)
        out["export_s"] = time.perf_counter() - t
        out["dtype"] = str(backend.dtype).removeprefix("torch.")
        out["geometry_dtype"] = str(result.gims[0].xyz.dtype)
    if device == "cuda":
        out["peak_gib"] = torch.cuda.max_memory_allocated() / 2**30
    return out


def cuda_tests() -> dict:
    """Run tests/test_cuda.py (`-m cuda`) and return its exit code and summary line."""
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-m", "cuda", "-p", "no:cacheprovider",
                        str(REPO / "tests" / "test_cuda.py")], capture_output=True, text=True, cwd=REPO)
    lines = [line for line in r.stdout.splitlines() if line.strip()]
    return {"returncode": r.returncode, "summary": lines[-1] if lines else r.stderr[-500:]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dry", action="store_true", help="tiny sizes on the CPU: check the script, measure nothing")
    ap.add_argument("--out", type=Path, help="also write the numbers as JSON")
    ap.add_argument("--train-steps", type=int, default=10)
    args = ap.parse_args()
    if not args.dry and not torch.cuda.is_available():
        sys.exit("gpu.py: no CUDA device (use --dry to check the script on a CPU)")
    device = "cpu" if args.dry else "cuda"
    if args.dry:  # the small configs of benchmarks/train.py, a 64 px GIM, 2 steps
        unet, vae, text, res, steps = SMALL_UNET, SMALL_VAE, SMALL_TEXT, 64, 2
        trains = [("small", 32, 2, 2, False), ("small", 64, 1, 2, True)]
    else:
        torch.backends.cuda.matmul.allow_tf32 = True
        unet, vae, text, res, steps = SD21_UNET, SD21_VAE, SD21_TEXT, 768, 25
        trains = [("sd21", 256, PAPER[0][2] // 8, args.train_steps, True),
                  ("sd21", 768, PAPER[1][2] // 8, args.train_steps, True)]
    name = torch.cuda.get_device_name() if device == "cuda" else "CPU (dry run: sizes are not the paper's)"
    print(f"machine: {machine()}; {name}; torch {torch.__version__}\n")
    report = {"device": name, "dry": args.dry}

    e2e = end_to_end(unet, vae, text, res, steps, device)
    report["generate"] = e2e
    print(f"1. generate, {'SD-2.1-size' if not args.dry else 'small'} random pair, {res} px, {steps} steps "
          f"(seconds; {e2e['dtype']} UNets, {e2e['geometry_dtype']} geometry):\n")
    keys = [k for k in e2e if k.endswith("_s")]
    print(table([k.removesuffix("_s") for k in keys] + ["peak GiB"],
                [[f"{e2e[k]:.3f}" for k in keys] + [f"{e2e.get('peak_gib', float('nan')):.1f}"]]))

    rows, report["train"] = [], []
    for config, resolution, batch, n, checkpointing in trains:
        r = gpu_pair(config, resolution, batch, n, device, checkpointing)
        report["train"].append(r)
        rows.append([config, resolution, batch, checkpointing, f"{r['s_per_step']:.3f}", f"{r['samples_per_s']:.2f}",
                     f"{r['peak_gib']:.1f}"])
    print("\n2. pair-stage training step, bf16 autocast on CUDA (one GPU):\n")
    print(table(["model", "px", "batch a GPU", "checkpointing", "s/step", "samples/s", "peak GiB"], rows))
    if not args.dry:
        hours = [steps_ * batch_ / (8 * r["samples_per_s"]) / 3600
                 for (_, steps_, batch_), r in zip(PAPER, report["train"])]
        report["paper_hours_8_gpus"] = hours
        print(f"\nthe paper's schedule on 8 such GPUs at perfect scaling: 256 px {hours[0]:.0f} h, 768 px {hours[1]:.0f} h")

    report["cuda_tests"] = cuda_tests()
    print(f"\n3. tests/test_cuda.py: {report['cuda_tests']['summary']}")
    if args.out:
        args.out.write_text(json.dumps(report, indent=1, default=str))


if __name__ == "__main__":
    main()
