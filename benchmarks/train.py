"""Training throughput: samples/s per stage on the CPU (configs/tiny.yaml) and the SD-size pair on CUDA.

    python benchmarks/train.py [--steps 40] [--gpu-resolution 256] [--gpu-batch 6] [--gpu-config sd21|small]
                               [--default-data runs/default/gims --default-steps 240]

1. CPU, one thread: every stage of configs/tiny.yaml through the real loop (`train`: data loading,
   frozen encoders, forward, backward, AdamW, EMA) on the sample data the repository makes, logged
   in blocks of steps/4; the first block (warm-up) is left out and the best of the others is
   reported (the least disturbed by the rest of the machine, as in _common.best_of).
2. With --latents GIMS (the same folder): the pair stage encoding on the fly, with the exact
   in-memory caches, and reading a `gimdiff precompute` store (train/latents.py).
   With --default-data (a `python -m gimdiff_cli.train.default_data` folder's gims): each stage kind
   of configs/default.yaml at its batch and resolution, as the default model trains (two threads,
   the embedded model as the start bundle), with the exact caches (data.cache_mb, train/cache.py)
   and without; the rate is taken over the steps after the first epoch (when the caches are full
   but for captions not yet drawn).
3. With CUDA: one pair-stage step as `train` runs it (stages.prepare + PairObjective + AdamW,
   bf16 autocast): the SD 2.1 UNet config (random weights, no download) as base and geometry
   clone, SD VAE encoders for albedo and geometry, an SD 2.x-shaped CLIP text encoder; batch 6 per
   GPU (the paper's 48 over 8) at 256 px. Prints samples/s and peak memory, and the estimate of the
   paper's schedule from them. `--gpu-config small --device cpu` runs the same code path on a
   scaled-down model, to check it without a GPU.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from _common import machine, table  # noqa: E402

import torch  # noqa: E402

from _sd21 import SD21_UNET, SD21_VAE  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SD21_TEXT = dict(hidden_size=1024, intermediate_size=4096, num_attention_heads=16, num_hidden_layers=23,
                 max_position_embeddings=77, vocab_size=49408, hidden_act="gelu", projection_dim=512)
SMALL_UNET = dict(SD21_UNET, block_out_channels=(32, 64, 64, 64), attention_head_dim=(1, 2, 2, 2),
                  cross_attention_dim=64, norm_num_groups=16)
SMALL_VAE = dict(SD21_VAE, block_out_channels=(16, 16, 32, 32), norm_num_groups=16)
SMALL_TEXT = dict(SD21_TEXT, hidden_size=64, intermediate_size=128, num_attention_heads=4, num_hidden_layers=2)
# The paper's schedule (section 3.4): (resolution, steps, global batch), on 8 A100s.
PAPER = ((256, 250_000, 48), (768, 100_000, 8))


def cpu_stages(steps: int) -> list[list]:
    from gimdiff_cli.train.config import load_config
    from gimdiff_cli.train.loop import train
    from gimdiff_cli.train.sample_data import make_sample_data

    torch.set_num_threads(1)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        data = make_sample_data(Path(tmp) / "sample")
        cfg = load_config(REPO / "configs" / "tiny.yaml", [
            f"data.path={data['gims']}", f"base.path={data['tiny_sd']}", f"stages.*.steps={steps}",
            f"log_every={steps // 4}", f"checkpoint_every={10 * steps}", "validation=null"])
        train(cfg, Path(tmp) / "run")
        rows = [json.loads(line) for line in (Path(tmp) / "run" / "metrics.jsonl").read_text().splitlines()]
    for i, stage in enumerate(cfg.stages):
        mine = [r for r in rows if r["stage"] == i][1:]  # the first block warms up
        sps = max(r["samples_per_s"] for r in mine)
        out.append([stage.kind, stage.resolution, stage.batch_size, f"{sps:.1f}", f"{1000 * stage.batch_size / sps:.0f}"])
    return out


def default_stages(gims: Path, steps: int) -> list[list]:
    """configs/default.yaml's stage kinds, `steps` each, cached and not: samples/s after one epoch."""
    from gimdiff_cli.models.default import default_model
    from gimdiff_cli.train.config import load_config
    from gimdiff_cli.train.data import read_items
    from gimdiff_cli.train.loop import train

    torch.set_num_threads(2)
    default = REPO / "configs" / "default.yaml"
    common = [f"data.path={gims}", f"base.path={default_model('torch')}", "validation=null",
              f"checkpoint_every={10 * steps}"]
    cfg = load_config(default, common)
    objects = len(read_items(gims))
    kinds = {}
    for stage in cfg.stages:
        kinds.setdefault(stage.kind, stage)
    out = []
    for kind, stage in kinds.items():
        epoch = -(-objects // stage.batch_size)  # steps of the first epoch
        block = max(1, (steps - epoch) // 4)
        rates = []
        for cache_mb in (cfg.data.cache_mb, 0):
            with tempfile.TemporaryDirectory() as tmp:
                one = load_config(default, [*common, f"log_every={block}", f"data.cache_mb={cache_mb}",
                                            f"stages=[{{kind: {kind}, resolution: {stage.resolution}, batch_size: "
                                            f"{stage.batch_size}, steps: {epoch + 4 * block}, lr: {stage.lr}, "
                                            f"warmup: {stage.warmup}}}]"])
                train(one, Path(tmp) / "run")
                rows = [json.loads(line) for line in (Path(tmp) / "run" / "metrics.jsonl").read_text().splitlines()]
            after = [r for r in rows if r["step"] - block >= epoch]
            rates.append(len(after) / sum(1 / r["samples_per_s"] for r in after))  # samples over seconds
        out.append([kind, stage.resolution, stage.batch_size, f"{rates[1]:.1f}", f"{rates[0]:.1f}",
                    f"{rates[0] / rates[1]:.2f}x"])
    return out


def latent_rates(gims: Path, steps: int, threads: int = 2) -> list[list]:
    """configs/default.yaml's pair stage three ways: encoding on the fly (no caches), the exact
    in-memory caches, and a `gimdiff precompute` store (`data.latents`); samples/s of the best
    block after the first (warm-up) one, and the precompute's own time."""
    from gimdiff_cli.models.default import default_model
    from gimdiff_cli.train.config import load_config
    from gimdiff_cli.train.latents import precompute
    from gimdiff_cli.train.loop import train

    torch.set_num_threads(threads)
    default = REPO / "configs" / "default.yaml"
    bundle = default_model("torch")
    stage = next(s for s in load_config(default, [f"data.path={gims}", f"base.path={bundle}"]).stages if s.kind == "pair")
    block = max(1, steps // 5)
    one_stage = (f"stages=[{{kind: pair, resolution: {stage.resolution}, batch_size: {stage.batch_size}, "
                 f"steps: {5 * block}, lr: {stage.lr}, warmup: {stage.warmup}}}]")
    common = [f"data.path={gims}", f"base.path={bundle}", "validation=null", f"checkpoint_every={100 * block}",
              f"log_every={block}", one_stage]
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        precompute(bundle, gims, Path(tmp) / "latents", resolution=stage.resolution, rotations=(0,), contexts=True)
        made = time.perf_counter() - t
        for name, extra in (("on the fly", ["data.cache_mb=0"]), ("in-memory caches", []),
                            ("precomputed", [f"data.latents=[{Path(tmp) / 'latents'}]", "data.cache_mb=0"])):
            run = Path(tmp) / name.replace(" ", "_")
            train(load_config(default, [*common, "data.rotations=[0]", *extra]), run)
            rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()][1:]
            out.append([name, stage.resolution, stage.batch_size, f"{max(r['samples_per_s'] for r in rows):.1f}",
                        f"{made:.0f} s" if name == "precomputed" else ""])
    return out


def gpu_pair(config: str, resolution: int, batch: int, steps: int, device: str, checkpointing: bool) -> dict:
    """Samples/s and peak memory of the pair stage's step at SD 2.1 size (random weights)."""
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    from gimdiff_cli.models.geometry_vae import make_geometry_vae
    from gimdiff_cli.models.pair import CollaborativeUNet
    from gimdiff_cli.text.encoders import CLIPText
    from gimdiff_cli.sampling.schedule import Schedule
    from gimdiff_cli.train import stages
    from gimdiff_cli.train.tiny_base import write_tiny_tokenizer

    unet_cfg, vae_cfg, text_cfg = (SD21_UNET, SD21_VAE, SD21_TEXT) if config == "sd21" else (SMALL_UNET, SMALL_VAE, SMALL_TEXT)
    dev = torch.device(device)
    with tempfile.TemporaryDirectory() as tmp:
        tokenizer = CLIPTokenizer.from_pretrained(str(write_tiny_tokenizer(Path(tmp))), local_files_only=True)
    tokenizer.model_max_length = 77
    albedo_vae = AutoencoderKL(**vae_cfg)
    geometry_vae = make_geometry_vae(dict(albedo_vae.config), geometry_channels=4, latent_channels=4)
    pair = CollaborativeUNet.from_base(UNet2DConditionModel(**unet_cfg), geometry_channels=4)
    text = CLIPText(CLIPTextModel(CLIPTextConfig(**text_cfg)), tokenizer)
    models = stages.Models(pair=pair.to(dev), albedo_vae=albedo_vae.to(dev), geometry_vae=geometry_vae.to(dev),
                           text=CLIPText(text.model.to(dev), tokenizer),
                           schedule=Schedule.from_config({"rescale_betas_zero_snr": True, "prediction_type": "v_prediction",
                                                          "beta_schedule": "scaled_linear", "beta_start": 0.00085,
                                                          "beta_end": 0.012}),
                           index={}, scheduler_config={}, bundle=Path("."), azimuth="cossin")
    objective = stages.objective("pair", models)
    stages.set_gradient_checkpointing("pair", models, checkpointing)
    params = [p for p in objective.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=3e-5, weight_decay=0.01)
    autocast = torch.autocast(dev.type, dtype=torch.bfloat16, enabled=dev.type == "cuda")
    g = torch.Generator().manual_seed(0)
    batch_data = {"geometry": torch.rand(batch, 5, resolution, resolution, generator=g) * 2 - 1,
                  "albedo": torch.rand(batch, 3, resolution, resolution, generator=g) * 2 - 1,
                  "caption": ["a wooden chair with a red cushion"] * batch, "seed": list(range(batch)),
                  "timestep": torch.randint(0, 1000, (batch,), generator=g)}
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats()

    def step():
        with autocast:
            loss, _ = objective(**stages.prepare("pair", models, batch_data, dev))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    for _ in range(2):
        step()
    sync()
    t = time.perf_counter()
    for _ in range(steps):
        step()
    sync()
    seconds = (time.perf_counter() - t) / steps
    peak = torch.cuda.max_memory_allocated() / 2**30 if dev.type == "cuda" else float("nan")
    return {"config": config, "resolution": resolution, "batch": batch, "s_per_step": seconds,
            "samples_per_s": batch / seconds, "peak_gib": peak, "trainable_m": sum(p.numel() for p in params) / 1e6,
            "checkpointing": checkpointing}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=40, help="steps per stage on the CPU")
    ap.add_argument("--gpu-steps", type=int, default=10)
    ap.add_argument("--gpu-resolution", type=int, default=256)
    ap.add_argument("--gpu-batch", type=int, default=6)
    ap.add_argument("--gpu-config", choices=["sd21", "small"], default="sd21")
    ap.add_argument("--gradient-checkpointing", action="store_true")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "none",
                    help="device of the pair benchmark (none: skip it)")
    ap.add_argument("--skip-cpu", action="store_true")
    ap.add_argument("--default-data", type=Path, help="configs/default.yaml's data (runs/default/gims)")
    ap.add_argument("--default-steps", type=int, default=240, help="steps per stage kind, the first epoch included")
    ap.add_argument("--latents", type=Path, help="configs/default.yaml's data: pair samples/s on the fly, cached, precomputed")
    ap.add_argument("--latent-steps", type=int, default=50)
    args = ap.parse_args()
    print(f"machine: {machine()}; torch {torch.__version__}\n")
    if not args.skip_cpu:
        print("CPU, one thread, configs/tiny.yaml stages (sample data, 64 px GIMs pooled to 32 px):\n")
        print(table(["stage", "px", "batch", "samples/s", "ms/step"], cpu_stages(args.steps)))
    if args.default_data:
        print("\nCPU, two threads, configs/default.yaml's stage kinds, samples/s after the first epoch:\n")
        print(table(["stage", "px", "batch", "no caches", "caches (data.cache_mb)", "speed-up"],
                    default_stages(args.default_data, args.default_steps)))
    if args.latents:
        print("\nCPU, two threads, configs/default.yaml's pair stage, samples/s:\n")
        print(table(["encodings", "px", "batch", "samples/s", "precompute"], latent_rates(args.latents, args.latent_steps)))
    if args.device == "none":
        print("\nno CUDA device: the SD-size pair benchmark was not run")
        return
    r = gpu_pair(args.gpu_config, args.gpu_resolution, args.gpu_batch, args.gpu_steps, args.device,
                 args.gradient_checkpointing)
    name = torch.cuda.get_device_name() if args.device.startswith("cuda") else args.device
    print(f"\n{name}: pair stage, {r['config']} ({r['trainable_m']:.0f}M trained), {r['resolution']} px, "
          f"batch {r['batch']}, bf16 autocast, checkpointing {r['checkpointing']}\n")
    print(table(["s/step", "samples/s", "peak GiB"], [[f"{r['s_per_step']:.3f}", f"{r['samples_per_s']:.1f}",
                                                     f"{r['peak_gib']:.1f}"]]))
    if args.gpu_config == "sd21" and args.gpu_resolution == 256:
        steps, batch = PAPER[0][1], PAPER[0][2]
        hours = steps * batch / (8 * r["samples_per_s"]) / 3600
        print(f"\npaper stage 1 (256 px, {steps:,} steps x batch {batch}) on 8 of these GPUs at perfect scaling: "
              f"{hours:.0f} h; stage 2 (768 px) needs its own run: --gpu-resolution 768 --gpu-batch 1 "
              "--gradient-checkpointing")


if __name__ == "__main__":
    main()
