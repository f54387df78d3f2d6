"""The training configuration: a YAML file read into frozen dataclasses (docs/training.md).

Every key has a default whose comment says why it is what it is; unknown keys are rejected by
name together with the file; `--set key.sub=value` overrides one value, typed by its field
(`stages.1.lr=1e-4`, `stages.*.steps=10` for every stage, `validation.prompts=[a cat, a dog]`).
Relative paths are taken from the working directory, as torchrun jobs and shells expect.
No torch here: a config is checked before anything heavy loads.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gimdiff_cli.errors import InputError

STAGE_KINDS = ("vae", "albedo_vae", "pair", "base")
PRECISIONS = ("auto", "fp32", "bf16")
LR_SCHEDULES = ("constant", "cosine")
ALBEDO_BACKGROUNDS = ("black", "bleed")  # what the albedo holds outside the mask (train/data.py)


@dataclass(frozen=True)
class DataConfig:
    # A `gimdiff convert DIR -o OUTDIR` folder: OUTDIR/manifest.jsonl lists the GIMs and their captions.
    path: str = ""
    # Atlas rotations drawn per sample, degrees. The paper rotates by 90/180/270; 0 is included by
    # default so that every orientation is equally likely. Applied to albedo and geometry alike.
    rotations: tuple[int, ...] = (0, 90, 180, 270)
    # DataLoader worker processes. 0 reads in the training process: GIMs are small and a tiny run
    # gains nothing; use a few per GPU at 256 px and above. Results do not depend on it.
    num_workers: int = 0
    # Memory (MiB, per process) for exact in-memory caches: text contexts and frozen-VAE posteriors
    # in base and pair stages, then decoded training arrays (train/cache.py). Results do not
    # depend on it; 0 turns caching off.
    cache_mb: int = 2048
    # `gimdiff precompute` folders (train/latents.py): base and pair stages at a store's resolution
    # read its posteriors (and contexts) instead of GIMs, with no encoder in the step. Stages at
    # other resolutions encode on the fly. Results are those of encoding on the fly.
    latents: tuple[str, ...] = ()
    # What the albedo atlases hold outside the charts when a stage reads them: "black" (as converted)
    # or "bleed" (each background pixel takes its nearest chart pixel's colour, as exported textures
    # do): an albedo VAE then spends nothing on chart edges that no texture shows (train/data.py).
    albedo_background: str = "black"

    def __post_init__(self) -> None:
        bad = [r for r in self.rotations if r not in (0, 90, 180, 270)]
        if not self.rotations or bad:
            raise ValueError(f"rotations: want a non-empty list of 0, 90, 180, 270, got {list(self.rotations)}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers: want >= 0, got {self.num_workers}")
        if self.cache_mb < 0:
            raise ValueError(f"cache_mb: want >= 0, got {self.cache_mb}")
        if self.albedo_background not in ALBEDO_BACKGROUNDS:
            raise ValueError(f"albedo_background: want one of {', '.join(ALBEDO_BACKGROUNDS)}, "
                             f"got {self.albedo_background!r}")


@dataclass(frozen=True)
class BaseModelConfig:
    # A bundle from `gimdiff init-model`, or a diffusers-format SD folder (model_index.json), which is
    # turned into a bundle (RUN_DIR/init_bundle) at the start, as `init-model` would.
    path: str = ""
    # Only for an SD folder: keep text cross-attention in the geometry branch. The paper removes it
    # (text reaches geometry through the base), so off.
    geometry_cross_attention: bool = False
    # Only for an SD folder: "vae" (the paper's geometry VAE, trained by a `vae` stage) or "patch"
    # (lossless pixel patches, nothing to train; the default model's, docs/default-model.md).
    geometry_encoding: str = "vae"
    # Only for the patch encoding: patch values (positions in [-1, 1], mask +-1) are multiplied by
    # this before diffusion (the codec's scaling_factor), which lowers their signal-to-noise ratio at
    # every timestep by its square (input scaling, Chen 2023): a 4x4 patch of a smooth surface is so
    # redundant that at scale 1 its layout is legible at t = 900 (docs/default-model.md).
    geometry_scale: float = 1.0
    # For the patch encoding, an SD folder (a bundle start must be self-conditioned already): the
    # geometry branch also reads its own previous x0 estimate (self-conditioning, Chen et al. 2022;
    # models/pair.py): zeros or, for half of the training samples, a first gradient-free pass's; at
    # sampling, the previous step's prediction.
    geometry_self_condition: bool = False
    # Only for an SD folder (a bundle start must have this width already): the geometry branch this
    # many times as wide as the base, block for block (models/pair.py); 1 is the paper's clone.
    geometry_width: int = 1

    def __post_init__(self):
        if self.geometry_self_condition and self.geometry_encoding != "patch":
            raise ValueError("geometry_self_condition: only for geometry_encoding 'patch' (an x0-predicting branch)")
        if isinstance(self.geometry_width, bool) or not isinstance(self.geometry_width, int) or self.geometry_width < 1:
            raise ValueError(f"geometry_width: want a whole number >= 1, got {self.geometry_width!r}")
        if self.geometry_encoding not in ("vae", "patch"):
            raise ValueError(f"geometry_encoding: want 'vae' or 'patch', got {self.geometry_encoding!r}")
        if not (self.geometry_scale > 0 and math.isfinite(self.geometry_scale)):
            raise ValueError(f"geometry_scale: want a positive number, got {self.geometry_scale!r}")
        if self.geometry_scale != 1.0 and self.geometry_encoding != "patch":
            raise ValueError("geometry_scale: only for geometry_encoding 'patch' (a geometry VAE measures its own scale)")


@dataclass(frozen=True)
class StageConfig:
    # "vae": the geometry VAE; "albedo_vae": the base's VAE (from-scratch bases only);
    # "pair": geometry branch + exchange layers, base frozen (the method);
    # "base": the base UNet alone, text -> albedo latents (tiny bases only, docs/training.md).
    kind: str = "pair"
    # Square training size in pixels; GIMs of another size are resampled chart-aware. The paper: 256, then 768.
    resolution: int = 256
    # Samples per optimiser step over all processes and accumulation steps (the paper's 48 at 256
    # px), so a config means the same on 1 or 8 GPUs; must divide by world size x grad_accum.
    batch_size: int = 48
    # Optimiser steps in this stage. The paper: 250k at 256 px, 100k at 768 px.
    steps: int = 1000
    # AdamW learning rate: the paper's 3e-5 for every stage.
    lr: float = 3e-5
    # Linear warmup steps from ~0 to lr: a fresh geometry branch's first gradients are large.
    warmup: int = 500
    # Micro-batches per optimiser step (per process), to reach batch_size on small GPUs.
    grad_accum: int = 1
    # After warmup: "constant" (SD fine-tuning's and the paper's apparent choice) or "cosine" to 10% of lr.
    lr_schedule: str = "constant"
    # AdamW decoupled weight decay, diffusers' training-script default.
    weight_decay: float = 0.01
    # Clip the global gradient norm to this (0 turns clipping off): guards the zero-init exchange.
    grad_clip: float = 1.0
    # pair stages of patch-encoded runs: grow a zero-initialised pixel head of this width onto the
    # geometry branch as the stage starts, if it has none (models/pixel_head.py); 0: none.
    geometry_head: int = 0
    # pair stages of patch-encoded runs: add this weight times the squared error of the predicted
    # x0's neighbouring-pixel position differences (within a chart, in pixel space) to the
    # geometry loss, with the same per-sample weights (stages.position_gradient_error). Its
    # minimiser is still the posterior mean; it weighs the error a surface's shape is made of
    # (bends, flaps at chart borders) more than a shift. 0: off.
    geometry_gradient_loss: float = 0.0
    # pair stages of patch-encoded runs: the cap of the x0 loss's per-sample weight min(1 / sigma^2,
    # cap) (stages.sample_loss_weight). The default 5 is min-SNR's; higher weighs the low-noise
    # timesteps, where sampling takes its last x0 (t = 49 of 20 steps, 1 / sigma^2 = 20), closer
    # to the v-loss of the same network (1 / sigma^2 reaches 1176 at t = 0 on SD's schedule).
    geometry_loss_cap: float = 5.0
    # vae and albedo_vae stages: train the decoder alone (encoder and quant_conv frozen, the latent
    # scale kept). The latents stay exactly what they were, so a base and pair already trained on
    # them stay valid: a VAE's reconstruction can be improved after the diffusion stages.
    decoder_only: bool = False
    # albedo_vae stages: the decoder's target is the atlas with its background bled (each pixel
    # outside the charts set to its nearest chart pixel's colour), whatever the encoder reads
    # (data.albedo_background). Exported textures are bled anyway; a black target asks for a sharp
    # chart edge that a factor-4 decoder can only ring around, into the border pixels.
    bleed_target: bool = False

    def __post_init__(self) -> None:
        if self.kind not in STAGE_KINDS:
            raise ValueError(f"kind: want one of {', '.join(STAGE_KINDS)}, got {self.kind!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule: want one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        for name in ("resolution", "batch_size", "steps", "grad_accum"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: want >= 1, got {getattr(self, name)}")
        if self.geometry_head < 0 or (self.geometry_head and self.kind != "pair"):
            raise ValueError(f"geometry_head: want a width >= 0, on pair stages only (kind {self.kind!r}), "
                             f"got {self.geometry_head}")
        if self.geometry_gradient_loss < 0 or (self.geometry_gradient_loss and self.kind != "pair"):
            raise ValueError(f"geometry_gradient_loss: want a weight >= 0, on pair stages only (kind {self.kind!r}), "
                             f"got {self.geometry_gradient_loss}")
        if not self.geometry_loss_cap >= 1 or (self.geometry_loss_cap != 5.0 and self.kind != "pair"):
            raise ValueError(f"geometry_loss_cap: want a cap >= 1 (1 / sigma^2 is 1 at pure noise), on pair stages "
                             f"only (kind {self.kind!r}), got {self.geometry_loss_cap}")
        if self.decoder_only and self.kind not in ("vae", "albedo_vae"):
            raise ValueError(f"decoder_only: for vae and albedo_vae stages only (kind {self.kind!r})")
        if self.bleed_target and self.kind != "albedo_vae":
            raise ValueError(f"bleed_target: for albedo_vae stages only (kind {self.kind!r})")
        if self.warmup < 0 or self.lr <= 0 or self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError(f"warmup, weight_decay, grad_clip want >= 0 and lr > 0: got warmup={self.warmup}, "
                             f"lr={self.lr}, weight_decay={self.weight_decay}, grad_clip={self.grad_clip}")


@dataclass(frozen=True)
class EMAConfig:
    # Keep an exponential moving average of the trained weights; the bundle gets the average.
    enabled: bool = True
    # Per-step decay. 0.9999 averages over ~10k steps (SD's value); the warmup formula
    # min(decay, (1 + n) / (10 + n)) makes short runs usable too.
    decay: float = 0.9999

    def __post_init__(self) -> None:
        if not 0.0 <= self.decay < 1.0:
            raise ValueError(f"decay: want 0 <= decay < 1, got {self.decay}")


@dataclass(frozen=True)
class ValidationConfig:
    # Prompts sampled during "pair" stages (rank 0): RUN_DIR/validation/STEP/NN.npz and .png.
    prompts: tuple[str, ...] = ()
    # Every this many optimiser steps (and at the end of each pair stage).
    every: int = 1000
    # Sampler steps per validation sample: enough to judge, cheap next to training.
    steps: int = 25
    # Classifier-free guidance scale, as `gimdiff generate`'s default.
    guidance: float = 7.5

    def __post_init__(self) -> None:
        if self.every < 1 or self.steps < 1:
            raise ValueError(f"every and steps want >= 1, got {self.every}, {self.steps}")


@dataclass(frozen=True)
class TrainConfig:
    data: DataConfig = field(default_factory=DataConfig)
    base: BaseModelConfig = field(default_factory=BaseModelConfig)
    # Run in order; a later stage starts from the weights the earlier ones left.
    stages: tuple[StageConfig, ...] = ()
    # "bf16": autocast matmuls and convolutions to bfloat16 (trained weights, optimiser state and the
    # loss stay float32; the frozen base, albedo VAE and text encoder are stored in bf16 for the
    # stage): the A100/H100 default, about 2x faster. "fp32" for CPUs and debugging. "auto": bf16
    # on CUDA, fp32 elsewhere (bf16 autocast is slower than fp32 for small UNets on a CPU).
    precision: str = "auto"
    # "auto": CUDA (cuda:LOCAL_RANK under torchrun) when present, else the CPU.
    device: str = "auto"
    ema: EMAConfig = field(default_factory=EMAConfig)
    # Optimiser steps between checkpoints: a crash loses at most this much work.
    checkpoint_every: int = 1000
    # Checkpoints kept on disk (the newest); older ones are deleted once a new one is complete.
    keep_checkpoints: int = 2
    # Optimiser steps between metrics.jsonl rows (each averages the steps since the last row).
    log_every: int = 10
    # Seeds the data order, augmentations, timesteps and noise: a run is a function of its config.
    seed: int = 0
    # Share of samples whose caption is replaced by "" so the unconditional model exists for
    # classifier-free guidance (SD's and the method's ~10%).
    caption_dropout: float = 0.1
    # Optional sampling during pair stages (null: none).
    validation: ValidationConfig | None = None
    # Recompute activations in backward instead of storing them: ~35% slower, a fraction of the
    # memory; what lets 768 px fit. Works on CPU too.
    gradient_checkpointing: bool = False
    # torch.compile the trained network (CUDA; first steps slower while it compiles), after DDP.
    compile: bool = False
    # Several processes: shard the AdamW moments over the ranks (ZeroRedundancyOptimizer), 8 bytes a
    # trained parameter become 8 / world; what lets the SD-2.1-size pair train on 40 GB cards
    # (docs/training.md, "Memory"). Results equal unsharded AdamW's up to reduction order.
    zero: bool = False

    def __post_init__(self) -> None:
        if not self.stages:
            raise ValueError("stages: want at least one stage")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision: want one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device: want auto, cpu or cuda, got {self.device!r}")
        if self.checkpoint_every < 1 or self.log_every < 1 or self.keep_checkpoints < 1:
            raise ValueError("checkpoint_every, log_every and keep_checkpoints want >= 1")
        if not 0.0 <= self.caption_dropout <= 1.0:
            raise ValueError(f"caption_dropout: want 0 <= p <= 1, got {self.caption_dropout}")
        if self.seed < 0:
            raise ValueError(f"seed: want >= 0, got {self.seed}")
        if not self.data.path or not self.base.path:
            raise ValueError("data.path and base.path are required")

    @property
    def total_steps(self) -> int:
        return sum(s.steps for s in self.stages)

    def to_dict(self) -> dict:
        """Plain JSON-ready dict (tuples as lists); `config_from_dict` reads it back."""
        return _plain(dataclasses.asdict(self))


def differences(a: Any, b: Any, where: str = "") -> list[str]:
    """Dotted keys whose values differ between two plain config dicts (e.g. `stages.2.steps`)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in differences(a.get(k), b.get(k), _join(where, str(k)))]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b) and a and isinstance(a[0], dict):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, _join(where, str(i)))]
    return [] if a == b else [where]


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


# -- reading ------------------------------------------------------------------------------------


def _yaml_problem(e) -> str:
    """A YAMLError on one line: what went wrong and where (PyYAML's own text spans several lines,
    with the offending line quoted)."""
    mark = getattr(e, "problem_mark", None)
    problem = getattr(e, "problem", None) or str(e).splitlines()[0]
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    return f"{problem}{where}"


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> TrainConfig:
    """Read a YAML config and apply `key.sub=value` overrides; InputError names the file and key."""
    import yaml

    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None
    except yaml.YAMLError as e:
        raise InputError(f"{path}: not valid YAML ({_yaml_problem(e)})") from None
    cfg = config_from_dict(raw if raw is not None else {}, str(path))
    for item in overrides:
        cfg = apply_override(cfg, item)
    return cfg


def config_from_dict(raw: Any, source: str = "config") -> TrainConfig:
    """Build a TrainConfig from plain data (a parsed YAML or JSON file)."""
    try:
        return _build(TrainConfig, raw, "")
    except _KeyProblem as e:
        raise InputError(f"{source}: {e}") from None


class _KeyProblem(Exception):
    pass


def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _build(cls, raw: Any, where: str):
    if not isinstance(raw, dict):
        raise _KeyProblem(f"{where or 'the file'}: want a mapping of keys, got {type(raw).__name__}")
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = [k for k in raw if k not in names]
    if unknown:
        raise _KeyProblem(f"unknown key {_join(where, str(unknown[0]))!r} (known in {where or 'the top level'}: "
                          f"{', '.join(names)})")
    values = {k: _value(hints[k], v, _join(where, k)) for k, v in raw.items()}
    try:
        return cls(**values)
    except ValueError as e:
        raise _KeyProblem(f"{where + ': ' if where else ''}{e}") from None


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _value(hint, v: Any, where: str):
    """Check and convert one parsed value to its field's type."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)][0]
        return None if v is None else _value(inner, v, where)
    if dataclasses.is_dataclass(hint):
        return _build(hint, v, where)
    if origin is tuple:
        if not isinstance(v, (list, tuple)):
            raise _KeyProblem(f"{where}: want a list, got {v!r}")
        return tuple(_value(args[0], x, f"{where}.{i}") for i, x in enumerate(v))
    if hint is bool:
        if not isinstance(v, bool):
            raise _KeyProblem(f"{where}: want true or false, got {v!r}")
        return v
    if hint is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise _KeyProblem(f"{where}: want an integer, got {v!r}")
        return v
    if hint is float:
        if isinstance(v, str):  # YAML 1.1 reads 3e-5 (no dot) as a string
            try:
                v = float(v)
            except ValueError:
                pass
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise _KeyProblem(f"{where}: want a number, got {v!r}")
        return float(v)
    if hint is str:
        if not isinstance(v, str):
            raise _KeyProblem(f"{where}: want a string, got {v!r}")
        return v
    raise TypeError(f"internal: no reader for {hint!r}")


# -- overrides ----------------------------------------------------------------------------------


def apply_override(cfg: TrainConfig, item: str) -> TrainConfig:
    """`key.sub=value` -> a new config. The value is read as YAML (so lists and null work) and
    then typed by the field; `stages.N.key` addresses one stage and `stages.*.key` all of them."""
    import yaml

    key, sep, text = item.partition("=")
    if not sep or not key.strip():
        raise InputError(f"--set {item}: want KEY=VALUE, e.g. stages.0.steps=100")
    key = key.strip()
    try:
        parsed = yaml.safe_load(text) if text.strip() else ""
    except yaml.YAMLError:
        parsed = text
    try:
        return _set(cfg, key.split("."), parsed, text, "")
    except _KeyProblem as e:
        raise InputError(f"--set {item}: {e}") from None


def _set(obj, parts: list[str], parsed: Any, text: str, where: str):
    head, rest = parts[0], parts[1:]
    here = _join(where, head)
    if isinstance(obj, tuple):  # a list of dataclasses: an index or *
        if head == "*":
            return tuple(_set(x, rest, parsed, text, f"{where}.{i}") for i, x in enumerate(obj))
        if not head.isdigit() or int(head) >= len(obj):
            raise _KeyProblem(f"{here}: want an index below {len(obj)} or *")
        i = int(head)
        return obj[:i] + (_set(obj[i], rest, parsed, text, here),) + obj[i + 1:]
    names = {f.name for f in dataclasses.fields(obj)}
    if head not in names:
        raise _KeyProblem(f"unknown key {here!r} (known in {where or 'the top level'}: {', '.join(sorted(names))})")
    hint = _hints(type(obj))[head]
    current = getattr(obj, head)
    if rest:
        if current is None:  # an optional section switched on from the command line
            current = [a for a in typing.get_args(hint) if a is not type(None)][0]()
        if not (dataclasses.is_dataclass(current) or isinstance(current, tuple)):
            raise _KeyProblem(f"{here} is a value, not a section")
        new = _set(current, rest, parsed, text, here)
    else:
        if hint is str and not isinstance(parsed, str):
            parsed = text  # a path or prompt that happens to look like a number
        new = _value(hint, parsed, here)
    try:
        return dataclasses.replace(obj, **{head: new})
    except ValueError as e:
        raise _KeyProblem(f"{where + ': ' if where else ''}{e}") from None
