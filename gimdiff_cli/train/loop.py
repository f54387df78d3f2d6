"""`train(cfg, run_dir)`: the training loop, readable in one sitting (docs/training.md).

Under torchrun (RANK / LOCAL_RANK / WORLD_SIZE set) every process runs this same function: DDP
over NCCL on CUDA or gloo on the CPU, each rank on its own slice of every batch (data.py), rank 0
alone writing metrics, checkpoints and the bundle. Per stage: an objective (stages.py), AdamW, a
warmup + constant/cosine learning rate that is a pure function of the step, gradient accumulation
(DDP syncs only on the last micro-batch), bf16 autocast, global-norm clipping, an EMA of the
trained weights that replaces them when the stage ends. All randomness is derived from (seed,
stage, sample position), so a run resumed from a checkpoint continues exactly as it would have.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from pathlib import Path
from typing import Callable

import torch

from gimdiff_cli.errors import InputError
from gimdiff_cli.train import cache
from gimdiff_cli.train import checkpoint as ckpt
from gimdiff_cli.train import stages
from gimdiff_cli.train.config import StageConfig, TrainConfig, differences
from gimdiff_cli.train.data import SampleStream, micro_batch_size, micro_batches, read_items
from gimdiff_cli.train.latents import LatentStore

METRICS = "metrics.jsonl"


class Dist:
    """The process group as torchrun describes it in the environment (a single process otherwise)."""

    def __init__(self, device_kind: str):
        self.rank = int(os.environ.get("RANK", 0))
        self.local_rank = int(os.environ.get("LOCAL_RANK", 0))
        self.world = int(os.environ.get("WORLD_SIZE", 1))
        cuda = device_kind == "cuda" or (device_kind == "auto" and torch.cuda.is_available())
        if device_kind == "cuda" and not torch.cuda.is_available():
            raise InputError("device: cuda, but no CUDA device is available")
        self.device = torch.device(f"cuda:{self.local_rank}" if cuda else "cpu")
        if cuda:
            torch.cuda.set_device(self.device)
        if self.world > 1 and not torch.distributed.is_initialized():
            torch.distributed.init_process_group("nccl" if cuda else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()

    def sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.world > 1:
            torch.distributed.all_reduce(t)
        return t

    def gather(self, obj) -> list:
        if self.world == 1:
            return [obj]
        out = [None] * self.world
        torch.distributed.all_gather_object(out, obj)
        return out

    def close(self) -> None:
        if self.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


class EMA:
    """Exponential moving average of parameters, decay warmed up as min(decay, (1 + n) / (10 + n))."""

    def __init__(self, named: list[tuple[str, torch.nn.Parameter]], decay: float):
        self.names = [n for n, _ in named]
        self.params = [p for _, p in named]
        self.shadow = [p.detach().clone() for p in self.params]
        self.decay, self.updates = decay, 0

    @torch.no_grad()
    def update(self) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        torch._foreach_lerp_(self.shadow, [p.detach() for p in self.params], 1.0 - d)

    @torch.no_grad()
    def copy_to_params(self) -> None:
        for s, p in zip(self.shadow, self.params):
            p.copy_(s)

    @contextlib.contextmanager
    def applied(self):
        """The averaged weights in the parameters for the block, the live ones back after it."""
        live = [p.detach().clone() for p in self.params]
        self.copy_to_params()
        try:
            yield
        finally:
            with torch.no_grad():
                for p, x in zip(self.params, live):
                    p.copy_(x)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "updates": self.updates, "shadow": dict(zip(self.names, self.shadow))}

    def load_state_dict(self, state: dict) -> None:
        self.updates = int(state["updates"])
        for s, name in zip(self.shadow, self.names):
            s.copy_(state["shadow"][name])


def lr_at(stage: StageConfig, step: int) -> float:
    """Linear warmup over `warmup` steps, then constant or cosine down to 10% at the stage's end."""
    if step < stage.warmup:
        return stage.lr * (step + 1) / (stage.warmup + 1)
    if stage.lr_schedule == "constant":
        return stage.lr
    progress = (step - stage.warmup) / max(1, stage.steps - stage.warmup)
    return stage.lr * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0))))


def train(cfg: TrainConfig, run_dir: str | os.PathLike, *, resume: bool = False,
          callback: Callable[[dict], None] | None = None) -> Path:
    """Run every stage of `cfg` into `run_dir`; returns RUN_DIR/model (the trained bundle).

    `callback(event)` (rank 0 only) gets dicts with "type": "message" (text), "start" (step,
    total_steps), "step" (step, total_steps, stage, kind, loss: the last logged), "log" (the
    metrics row), "checkpoint" (path), "done" (model).
    """
    dist = Dist(cfg.device)
    emit = callback if (callback and dist.main) else (lambda event: None)
    try:
        return _train(cfg, Path(run_dir), resume, emit, dist)
    finally:
        dist.close()


def _train(cfg: TrainConfig, run_dir: Path, resume: bool, emit, dist: Dist) -> Path:
    if dist.device.type == "cuda":
        torch.set_float32_matmul_precision("high")  # TF32 for the float32 parts
    if not resume and ckpt.latest_checkpoint(run_dir) is not None:
        raise InputError(f"{run_dir}: already holds checkpoints; pass --resume to continue, or choose another --output")
    items = read_items(cfg.data.path)
    latest = ckpt.latest_checkpoint(run_dir) if resume else None
    dist.barrier()  # every rank has looked before rank 0 writes anything
    if dist.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        ckpt.remove_temporaries(run_dir)
        (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    bundle = stages.start_bundle(Path(cfg.base.path), run_dir, dist.main, dist.barrier,
                                 cfg.base.geometry_cross_attention, cfg.seed, cfg.base.geometry_encoding,
                                 cfg.base.geometry_scale, geometry_self_condition=cfg.base.geometry_self_condition,
                                 geometry_width=cfg.base.geometry_width)
    models = stages.open_models(bundle, dist.device)
    kinds = [s.kind for s in cfg.stages]
    stage_i, stage_step, state = 0, 0, None
    if latest is not None:
        weights, state = ckpt.load_checkpoint(latest)
        if [s["kind"] for s in state["config"]["stages"]][: state["stage"] + 1] != kinds[: state["stage"] + 1]:
            raise InputError(f"{latest}: the run's stages were {[s['kind'] for s in state['config']['stages']]}, "
                             f"the config now has {kinds}: resume with the run's stages")
        stages.grow(models, cfg.stages[: state["stage"] + 1], cfg.seed)
        stages.load_mutable_weights(models, weights, str(latest))
        for name in stages.VAE_KINDS.values():  # checkpoints before albedo_vae stages existed hold no albedo entry
            if name in state:
                models.module(name).register_to_config(**state[name])
        ckpt.set_rng_state(state["rng"])
        stage_i, stage_step = state["stage"], state["stage_step"]
        changed = differences(state["config"], cfg.to_dict())
        if state["stage_done"]:
            stage_i, stage_step, state = stage_i + 1, 0, None
        emit({"type": "message", "text": f"resuming from {latest} (step {ckpt.step_of(latest)})"})
        if changed:
            emit({"type": "message", "text": f"warning: the config differs from the checkpoint's in {', '.join(changed)}"})
    elif resume:
        emit({"type": "message", "text": f"{run_dir}: no checkpoint yet, starting from step 0"})
    if dist.main:
        ckpt.truncate_rows(run_dir / METRICS, ckpt.step_of(latest) if latest else 0)
    offsets = [sum(s.steps for s in cfg.stages[:i]) for i in range(len(cfg.stages))]
    emit({"type": "start", "step": (offsets[stage_i] if stage_i < len(kinds) else cfg.total_steps) + stage_step,
          "total_steps": cfg.total_steps})
    for i in range(stage_i, len(cfg.stages)):
        _run_stage(cfg, i, offsets[i], models, items, run_dir, dist, emit, stage_step if i == stage_i else 0,
                   state if i == stage_i else None)
    model_dir = run_dir / "model"
    if dist.main:
        ckpt.write_bundle(model_dir, models, cfg.stages, cfg.seed)
    dist.barrier()
    emit({"type": "done", "model": str(model_dir)})
    return model_dir


def latent_store(cfg: TrainConfig, i: int, models: stages.Models, items) -> LatentStore | None:
    """The `data.latents` store at stage i's resolution, checked against the run, when the stage
    encodes (base, pair) and one is configured; else None (the stage encodes on the fly)."""
    stage = cfg.stages[i]
    if stage.kind not in ("base", "pair"):
        return None
    stores = [LatentStore(path) for path in cfg.data.latents]
    store = next((s for s in stores if s.resolution == stage.resolution), None)
    if store is not None:
        store.check(models, items, cfg.data.path, tuple(cfg.data.rotations), f"stages.{i}", stage.kind,
                    cfg.data.albedo_background)
    return store


def _run_stage(cfg: TrainConfig, i: int, offset: int, models: stages.Models, items, run_dir: Path, dist: Dist,
               emit, start: int, state: dict | None) -> None:
    stage = cfg.stages[i]
    micro = micro_batch_size(stage.batch_size, dist.world, stage.grad_accum, f"stages.{i}")
    factor = stages.vae_scale_factor(models.geometry_vae.config)
    if stage.resolution % factor:
        raise InputError(f"stages.{i}: resolution {stage.resolution} is not a multiple of the VAE factor {factor}")
    stages.grow(models, cfg.stages[: i + 1], cfg.seed)
    objective = stages.objective(stage.kind, models, stage.decoder_only, stage.geometry_gradient_loss,
                                 stage.geometry_loss_cap)
    stages.set_gradient_checkpointing(stage.kind, models, cfg.gradient_checkpointing)
    named = [(n, p) for n, p in objective.named_parameters() if p.requires_grad]
    params = [p for _, p in named]
    optimizer = make_optimizer(params, stage, cfg.zero and dist.world > 1)
    ema = EMA(named, cfg.ema.decay) if cfg.ema.enabled else None
    if state is not None:
        if state["param_names"] != [n for n, _ in named]:
            raise InputError(f"{run_dir}: the checkpoint's parameters do not match stage {i} ({stage.kind})")
        optimizer.load_state_dict(state["optimizer"])
        if ema is not None and state["ema"] is not None:
            ema.load_state_dict(state["ema"])
    model = objective
    if dist.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
        DDP._set_params_and_buffers_to_ignore_for_model(model, frozen)  # no broadcast of the frozen base
        # Gradients as views into DDP's buckets: no second copy of them (3.5 GB at SD 2.1 size).
        model = DDP(model, device_ids=[dist.local_rank] if dist.device.type == "cuda" else None,
                    gradient_as_bucket_view=True)
    if cfg.compile:  # after DDP, as PyTorch documents: DDP's bucketing then splits the compiled graph
        model = torch.compile(model)
    bf16 = resolved_precision(cfg, dist.device) == "bf16"
    autocast = torch.autocast(dist.device.type, dtype=torch.bfloat16, enabled=bf16)
    restore_frozen = stages.lower_frozen(stage.kind, models, torch.bfloat16 if bf16 else torch.float32)
    stream = SampleStream(tuple(items), cfg.seed, i, cfg.data.rotations, cfg.caption_dropout,
                          models.schedule.num_train_timesteps)
    budget = cfg.data.cache_mb * 2**20
    store = latent_store(cfg, i, models, items)
    # Sized on the whole stage (not what is left of it), so that a resumed run caches alike.
    encodings, reserved = cache.plan(stage.kind, models.text, models.vaes,
                                     {c for item in items for c in item.captions}, len(items),
                                     len(set(cfg.data.rotations)), stage.resolution,
                                     stage.steps * stage.batch_size // dist.world, budget,
                                     store.provides if store else frozenset())
    loader = micro_batches(stream, stage.resolution, models.azimuth, start_step=start, steps=stage.steps,
                           rank=dist.rank, world=dist.world, grad_accum=stage.grad_accum,
                           batch_size=stage.batch_size, num_workers=cfg.data.num_workers,
                           cache_bytes=(budget - reserved) // max(1, cfg.data.num_workers), latents=store,
                           pin_memory=dist.device.type == "cuda", albedo_background=cfg.data.albedo_background,
                           bleed_target=stage.bleed_target)
    batches = iter(loader)
    parts = stages.PARTS[stage.kind]
    # Sums since the last metrics row: loss, parts, grad norm, steps (saved in checkpoints, so that a
    # resumed run writes the same rows).
    acc = torch.zeros(len(parts) + 3, dtype=torch.float64, device=dist.device)
    if state is not None and dist.main:
        acc += state["log_sums"].to(dist.device)
    last_loss, t_log, n_log = None, time.perf_counter(), 0
    emit({"type": "message", "text": f"stage {i} ({stage.kind}): steps {start}..{stage.steps} at "
          f"{stage.resolution} px, batch {stage.batch_size} ({dist.world} x {stage.grad_accum} x {micro})"
          + (f", reading latents from {store.folder}" if store else "")
          + (f", caching {encodings.describe()} ({reserved / 2**20:.0f} MiB)" if reserved else "")})
    for step in range(start, stage.steps):
        lr = lr_at(stage, step)
        for group in optimizer.param_groups:
            group["lr"] = lr
        for j in range(stage.grad_accum):
            sync = j == stage.grad_accum - 1 or dist.world == 1
            with (contextlib.nullcontext() if sync else model.no_sync()), autocast:
                inputs = stages.prepare(stage.kind, models, next(batches), dist.device, encodings,
                                        stage.geometry_loss_cap)
                loss, part = model(**inputs)
            (loss / stage.grad_accum).backward()
            acc[0] += loss.detach().double() / stage.grad_accum
            for k, name in enumerate(parts):
                acc[1 + k] += part[name].double() / stage.grad_accum
        norm = torch.nn.utils.clip_grad_norm_(params, stage.grad_clip if stage.grad_clip > 0 else float("inf"))
        acc[-2] += norm.double()
        acc[-1] += 1
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if ema is not None:
            ema.update()
        n_log += 1
        g = offset + step + 1
        last_step = step + 1 == stage.steps
        if g % cfg.log_every == 0 or last_step:
            total = dist.sum(acc.clone()).tolist()
            n = total[-1]  # steps x ranks
            elapsed = time.perf_counter() - t_log
            row = {"step": g, "stage": i, "kind": stage.kind, "stage_step": step + 1, "loss": total[0] / n,
                   "lr": lr, "samples_per_s": stage.batch_size * n_log / elapsed,
                   **{name: total[1 + k] / n for k, name in enumerate(parts)},
                   "grad_norm": total[-2] / n, "time": time.time()}
            last_loss = row["loss"]
            acc.zero_()
            n_log, t_log = 0, time.perf_counter()
            if dist.main:
                ckpt.append_row(run_dir / METRICS, row)
            emit({"type": "log", "row": row})
        if cfg.validation and stage.kind == "pair" and (g % cfg.validation.every == 0 or last_step):
            _validate(cfg, models, run_dir, dist, ema, g, stage.resolution)
            objective.train()
        if g % cfg.checkpoint_every == 0 and not last_step:
            _checkpoint(cfg, models, run_dir, dist, emit, g, i, step + 1, False, optimizer, ema, named, acc)
        emit({"type": "step", "step": g, "total_steps": cfg.total_steps, "stage": i, "kind": stage.kind,
              "loss": last_loss})
    # End of stage: the average replaces the weights, a VAE measures its latent scale, checkpoint.
    del batches, loader
    restore_frozen()
    if ema is not None:
        ema.copy_to_params()
    stages.set_gradient_checkpointing(stage.kind, models, False)
    models.freeze_all()
    if stage.kind in stages.VAE_KINDS and not stage.decoder_only:  # a frozen encoder keeps its latents' scale
        stats = stages.latent_statistics(models, stage.kind, items, cfg.seed, i, stage.resolution, micro, dist.rank,
                                         dist.world, cfg.data.albedo_background)
        name = stages.VAE_KINDS[stage.kind]
        mean, scale = stages.set_latent_scale(models.module(name), dist.sum(stats))
        emit({"type": "message", "text": f"{name.split('_')[0]} latents: shift_factor {mean:.4f}, "
                                         f"scaling_factor {scale:.4f}"})
    _checkpoint(cfg, models, run_dir, dist, emit, offset + stage.steps, i, stage.steps, True, None, None, named,
                torch.zeros_like(acc))


def resolved_precision(cfg: TrainConfig, device: torch.device) -> str:
    """The config's precision with "auto" decided: bf16 on CUDA, fp32 elsewhere."""
    if cfg.precision == "auto":
        return "bf16" if device.type == "cuda" else "fp32"
    return cfg.precision


def make_optimizer(params: list[torch.nn.Parameter], stage: StageConfig, zero: bool) -> torch.optim.Optimizer:
    """AdamW; with `zero` (several processes) sharded over the ranks (ZeroRedundancyOptimizer: each
    holds the moments of 1/world of the parameters, docs/training.md "Memory")."""
    # fused: one kernel for every parameter's update instead of a loop of small ops per tensor: on
    # the CPU a pair step of the default model spends 61 -> 17 ms in AdamW (docs/benchmarks.md).
    kwargs = dict(lr=stage.lr, betas=(0.9, 0.999), weight_decay=stage.weight_decay, fused=True)
    if not zero:
        return torch.optim.AdamW(params, **kwargs)
    from torch.distributed.optim import ZeroRedundancyOptimizer

    return ZeroRedundancyOptimizer(params, optimizer_class=torch.optim.AdamW, **kwargs)


def _optimizer_state(optimizer: torch.optim.Optimizer | None, dist: Dist) -> dict | None:
    """The whole optimizer state on rank 0 (a sharded optimizer gathers it there first; every rank
    takes part), None elsewhere."""
    if optimizer is None:
        return None
    if hasattr(optimizer, "consolidate_state_dict"):  # ZeroRedundancyOptimizer
        optimizer.consolidate_state_dict(to=0)
    return optimizer.state_dict() if dist.main else None


def _validate(cfg: TrainConfig, models: stages.Models, run_dir: Path, dist: Dist, ema: EMA | None, step: int,
              resolution: int) -> None:
    """Sample the validation prompts with the EMA weights (those the stage ends with), each rank
    its share (prompt k on rank k mod world), so that no rank waits in a collective while another
    samples; then the live weights come back and the ranks meet once."""
    v = cfg.validation
    mine = list(range(dist.rank, len(v.prompts), dist.world))
    out = run_dir / "validation" / f"step_{step:08d}"
    with (ema.applied() if ema is not None else contextlib.nullcontext()):
        files = stages.sample_validation(models, [v.prompts[k] for k in mine], out, resolution, v.steps,
                                         v.guidance, numbers=mine)
    files = [f for part in dist.gather(files) for f in part]
    if dist.main:
        ckpt.append_row(run_dir / "validation.jsonl", {"step": step, "prompts": list(v.prompts), "files": sorted(files)})
    dist.barrier()


def _checkpoint(cfg, models, run_dir, dist, emit, step, stage_i, stage_step, done, optimizer, ema, named,
                log_sums) -> None:
    prints = dist.gather(ckpt.fingerprint([p for _, p in named]))  # every rank takes part
    log_sums = dist.sum(log_sums.clone()).cpu()
    optimizer_state = _optimizer_state(optimizer, dist)
    if len(set(prints)) > 1:
        raise RuntimeError(f"step {step}: the ranks' weights differ (fingerprints {prints}): training diverged")
    if dist.main:
        state = {"step": step, "stage": stage_i, "stage_step": stage_step, "stage_done": done,
                 "param_names": [n for n, _ in named], "optimizer": optimizer_state,
                 "ema": ema.state_dict() if ema else None, "rng": ckpt.rng_state(), "log_sums": log_sums,
                 "lr_schedule": {"kind": cfg.stages[stage_i].lr_schedule, "lr": lr_at(cfg.stages[stage_i], max(stage_step - 1, 0))},
                 **{name: {"scaling_factor": float(models.module(name).config.scaling_factor),
                           "shift_factor": models.module(name).config.get("shift_factor")}
                    for name in stages.VAE_KINDS.values()},
                 "config": cfg.to_dict(), "start_bundle": str(models.bundle), "world_size": dist.world}
        meta = {"stage": stage_i, "kind": cfg.stages[stage_i].kind, "stage_step": stage_step, "stage_done": done,
                "fingerprints": prints, "start_bundle": str(models.bundle), "config": cfg.to_dict()}
        path = ckpt.save_checkpoint(run_dir, step, stages.mutable_weights(models, [s.kind for s in cfg.stages]),
                                    state, meta, keep=cfg.keep_checkpoints)
        emit({"type": "checkpoint", "path": str(path)})
    dist.barrier()


