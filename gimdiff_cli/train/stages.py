"""The three training stages: what each trains, its inputs, its loss, and what it does at its end.

| stage  | trained (checkpoint prefixes)          | frozen                          | loss |
|--------|----------------------------------------|---------------------------------|------|
| `vae`  | `geometry_vae`                         | everything else                 | `geometry_vae_loss` on model-space GIMs + mask |
| `albedo_vae` | `albedo_vae`                     | everything else                 | `albedo_vae_loss` on the albedo atlas (bases made from scratch only) |
| either VAE stage with `decoder_only` | that VAE's decoder and post_quant_conv | everything else, its encoder too | the same; the latent scale is not measured again |
| `albedo_vae` with `bleed_target` | as without | as without | `albedo_vae_loss` toward the atlas with its background bled (data.GIMDataset's "albedo_target") |
| `pair` | `pair.geometry`, `pair.geometry_head`, `pair.communication` | base UNet, both VAEs, text      | MSE to the v target (epsilon for epsilon bases) on the albedo and the geometry latent, summed; an x0-predicting geometry branch (patch codec) has MSE to x0 weighted by `sample_loss_weight` |
| `base` | `pair.base`                            | both VAEs, text, geometry       | the same on the albedo latent alone |

Each stage is an `nn.Module` objective (what DDP wraps) whose `forward(**inputs)` returns
`(loss, parts)`; `prepare` builds the inputs under `no_grad` from a collated batch: the frozen
encoders (text, VAEs) run there, outside the objective, so DDP never sees them. Noise comes from
a generator seeded by the sample's own seed (data.py), never from the global RNG.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from gimdiff_cli.errors import InputError
from gimdiff_cli.gim.coords import model_channels
from gimdiff_cli.models.albedo_vae import albedo_vae_loss
from gimdiff_cli.models.geometry_vae import geometry_vae_loss, latent_shape, vae_scale_factor
from gimdiff_cli.models.patch_codec import is_patch_config
from gimdiff_cli.sampling.schedule import PREDICTION_TYPES, Schedule, prediction_target
from gimdiff_cli.train.cache import FrozenEncodings

TRAINED = {"vae": ("geometry_vae",), "albedo_vae": ("albedo_vae",),
           "pair": ("pair.geometry", "pair.geometry_head", "pair.communication"), "base": ("pair.base",)}
PARTS = {"vae": ("positions", "mask", "kl"), "albedo_vae": ("albedo", "kl"), "pair": ("albedo", "geometry"),
         "base": ("albedo",)}
VAE_KINDS = {"vae": "geometry_vae", "albedo_vae": "albedo_vae"}  # stage kind -> the VAE it trains
SCALE_SAMPLES = 256  # objects (over all ranks) whose latents measure the geometry latents' mean and std


@dataclass(eq=False)
class Models:
    """Everything a run trains or uses, loaded from the start bundle onto the training device."""

    pair: nn.Module
    albedo_vae: nn.Module
    geometry_vae: nn.Module
    text: object  # models.text.CLIPText
    schedule: Schedule
    index: dict
    scheduler_config: dict
    bundle: Path
    azimuth: str

    @property
    def geometry_prediction(self) -> str:
        """What the geometry branch predicts: the schedule's type, or "sample" (x0: patch codecs)."""
        return self.index.get("latents", {}).get("geometry_prediction", self.schedule.prediction_type)

    def module(self, name: str) -> nn.Module:
        """A trained module by its checkpoint prefix (TRAINED)."""
        return {"geometry_vae": self.geometry_vae, "albedo_vae": self.albedo_vae, "pair.geometry": self.pair.geometry,
                "pair.geometry_head": self.pair.geometry_head, "pair.communication": self.pair.communication,
                "pair.base": self.pair.base}[name]

    def modules(self, kind: str) -> list[tuple[str, nn.Module]]:
        """(prefix, module) of what a `kind` stage trains that this run has (a pixel head only once grown)."""
        return [(p, self.module(p)) for p in TRAINED[kind] if self.module(p) is not None]

    @property
    def vaes(self) -> dict[str, nn.Module]:
        """Both VAEs by their checkpoint prefix."""
        return {name: self.module(name) for name in VAE_KINDS.values()}

    def freeze_all(self) -> None:
        for m in (self.pair, self.albedo_vae, self.geometry_vae, getattr(self.text, "model", None)):
            if isinstance(m, nn.Module):  # a sentence encoder runs in onnxruntime: nothing to freeze
                m.requires_grad_(False).eval()


def open_models(bundle: Path, device: torch.device) -> Models:
    """Load the bundle onto `device`; InputError when its geometry VAE does not fit its encoding."""
    from gimdiff_cli.models.bundle import load_bundle

    b = load_bundle(bundle, device=str(device))
    azimuth = b.index.get("geometry", {}).get("azimuth", "cossin")
    want = len(model_channels(azimuth)) + 1
    prediction = b.index.get("latents", {}).get("geometry_prediction")
    if prediction not in (None, "sample", *PREDICTION_TYPES):
        raise InputError(f"{bundle}: latents.geometry_prediction {prediction!r}: want 'sample', "
                         f"{', '.join(map(repr, PREDICTION_TYPES))} or none")
    if b.geometry_vae.config.in_channels != want:
        raise InputError(f"{bundle}: the geometry VAE takes {b.geometry_vae.config.in_channels} channels, the "
                         f"{azimuth!r} encoding plus the mask gives {want}")
    return Models(pair=b.pair, albedo_vae=b.albedo_vae, geometry_vae=b.geometry_vae, text=b.text,
                  schedule=Schedule.from_config(b.scheduler_config), index=b.index,
                  scheduler_config=b.scheduler_config, bundle=Path(bundle), azimuth=azimuth)


def mutable_weights(models: Models, kinds) -> dict[str, torch.Tensor]:
    """The state of every module a stage of `kinds` trains, keyed `prefix.name` (for checkpoints)."""
    out = {}
    for prefix, module in sorted({pm for k in kinds for pm in models.modules(k)}, key=lambda pm: pm[0]):
        for name, t in module.state_dict().items():
            out[f"{prefix}.{name}"] = t
    return out


def load_mutable_weights(models: Models, weights: dict[str, torch.Tensor], source: str) -> None:
    """The inverse of `mutable_weights` (every module's state must be complete)."""
    groups: dict[str, dict] = {}
    for key, t in weights.items():
        prefix = next((p for ps in TRAINED.values() for p in ps if key.startswith(p + ".")), None)
        if prefix is None:
            raise InputError(f"{source}: unexpected tensor {key!r} (not a gimdiff training checkpoint?)")
        groups.setdefault(prefix, {})[key[len(prefix) + 1:]] = t
    for prefix, state in groups.items():
        if models.module(prefix) is None:  # a pixel head that no stage of this config grows
            raise InputError(f"{source}: holds {prefix}.* weights, but no stage of the config adds a {prefix}")
        models.module(prefix).load_state_dict(state, strict=True)


def grow(models: Models, stage_configs, seed: int) -> None:
    """Give the pair what stages `stage_configs` (in run order) add to it: a pixel head for the
    geometry branch (`geometry_head: WIDTH`, models/pixel_head.py), zero-initialised, so a stage that
    grows one starts from the pair's exact predictions. Called as each stage starts and, on resume,
    for the stages already run, before their weights load; the new weights come from (seed, stage),
    never from the global RNG, so a resumed run grows the same head."""
    for i, stage in enumerate(stage_configs):
        width = stage.geometry_head
        if not width:
            continue
        head = models.pair.geometry_head
        if head is not None:
            if head.width != width:
                raise InputError(f"stages.{i}: geometry_head {width}, but the pair already has a pixel head of "
                                 f"width {head.width}")
            continue
        codec = models.geometry_vae.config
        if not is_patch_config(codec) or models.geometry_prediction != "sample":
            raise InputError(f"stages.{i}: geometry_head needs the patch geometry encoding (x0 prediction), this run's "
                             "geometry encoding is a VAE")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed * 1000 + i)
            models.pair.add_geometry_head(width, int(codec.patch_size))


# Frozen modules a stage only runs forward (the geometry codec never: positions stay float32).
FROZEN = {"pair": ("pair.base", "albedo_vae"), "base": ("albedo_vae",)}


def lower_frozen(kind: str, models: Models, dtype: torch.dtype):
    """Store the frozen modules a `kind` stage runs (FROZEN, and a torch text encoder) in `dtype`
    for the stage: under bf16 autocast they would be cast every step, and in float32 the SD-2.1
    base alone holds 3.5 GB a GPU. Returns a function that puts the exact float32 weights back
    (kept on the host), so that checkpoints and the bundle never hold rounded weights."""
    modules = [models.module(name) for name in FROZEN.get(kind, ())]
    text = getattr(models.text, "model", None)
    if isinstance(text, nn.Module):
        modules.append(text)
    if dtype == torch.float32 or not modules:
        return lambda: None
    kept = [{k: v.detach().to("cpu", copy=True) for k, v in m.state_dict().items()} for m in modules]
    for m in modules:
        m.to(dtype=dtype)

    def restore() -> None:
        for m, state in zip(modules, kept):
            m.to(dtype=torch.float32)
            m.load_state_dict(state, strict=True)

    return restore


# -- objectives ------------------------------------------------------------------------------


def _reconstruct(vae: nn.Module, x: torch.Tensor, eps: torch.Tensor):
    """Encode, draw z = mean + std eps, decode: (posterior, reconstruction in float32)."""
    from diffusers.models.autoencoders.vae import DiagonalGaussianDistribution

    posterior = DiagonalGaussianDistribution(vae.encode(x).latent_dist.parameters.float())
    return posterior, vae.decode(posterior.mean + posterior.std * eps).sample.float()


class VAEObjective(nn.Module):
    """Geometry VAE: reconstruct from a posterior sample, `geometry_vae_loss` (in float32)."""

    def __init__(self, vae: nn.Module):
        super().__init__()
        self.vae = vae

    def forward(self, x: torch.Tensor, eps: torch.Tensor):
        posterior, recon = _reconstruct(self.vae, x, eps)
        out = geometry_vae_loss(recon, x, posterior)
        return out.loss, {"positions": out.positions.detach(), "mask": out.mask.detach(), "kl": out.kl.detach()}


class AlbedoVAEObjective(nn.Module):
    """Albedo VAE: the same, with `albedo_vae_loss` (charts and their edges weigh most)."""

    def __init__(self, vae: nn.Module):
        super().__init__()
        self.vae = vae

    def forward(self, x: torch.Tensor, mask: torch.Tensor, eps: torch.Tensor, target: torch.Tensor | None = None):
        posterior, recon = _reconstruct(self.vae, x, eps)
        out = albedo_vae_loss(recon, x if target is None else target, mask, posterior)
        return out.loss, {"albedo": out.albedo.detach(), "kl": out.kl.detach()}


class PairObjective(nn.Module):
    """The method's loss: MSE to the v (or epsilon) target on both streams, summed. weight_g:
    (B,) per-sample weights of the geometry term (x0-predicting branches, `sample_loss_weight`),
    or None for a plain mean. self_condition: (B,) bool for a self-conditioned pair
    (models/pair.py): those samples' geometry condition is the branch's own x0 from a first pass
    without gradients (on them alone), the others' zeros; None for a pair without it."""

    def __init__(self, pair: nn.Module, gradient_weight: float = 0.0, patch_size: int | None = None):
        super().__init__()
        self.pair = pair
        self.gradient_weight = float(gradient_weight)
        self.patch_size = patch_size  # the patch codec's, for position_gradient_error

    def forward(self, xa, xg, t, ctx, target_a, target_g, weight_g=None, self_condition=None):
        condition = None
        if self_condition is not None:
            condition = torch.zeros_like(xg)
            if bool(self_condition.any()):
                sel = self_condition
                with torch.no_grad():
                    _, first = self.pair(xa[sel], xg[sel], t[sel], ctx[sel])
                condition[sel] = first.to(condition.dtype)
        pa, pg = self.pair(xa, xg, t, ctx, geometry_condition=condition)
        la = F.mse_loss(pa.float(), target_a)
        if weight_g is None:
            lg = F.mse_loss(pg.float(), target_g)
        else:
            lg = ((pg.float() - target_g).square().mean(dim=(1, 2, 3)) * weight_g).mean()
        logs = {"albedo": la.detach(), "geometry": lg.detach()}  # the logged geometry term: x0 alone
        if self.gradient_weight:  # in the logged total loss: loss - albedo - geometry
            lg = lg + self.gradient_weight * (position_gradient_error(pg.float(), target_g, self.patch_size)
                                              * weight_g).mean()
        return la + lg, logs


def position_gradient_error(pred: torch.Tensor, target: torch.Tensor, patch_size: int) -> torch.Tensor:
    """(B,) mean squared error of neighbouring-pixel position differences, within the charts.

    pred, target: (B, (G + 1) p^2, h, w) patch-codec latents (models/patch_codec.py: G position
    channels and the +-1 mask, space-to-depth, times the codec's scale). In pixel space (B, G + 1,
    h p, w p), the differences x[i, j + 1] - x[i, j] and x[i + 1, j] - x[i, j] of the position
    channels are compared over the pairs whose two pixels the target marks inside; the sum over
    channels and pairs is divided by the image's pixel count, so the term keeps its size whatever
    the atlas's coverage."""
    p, t = F.pixel_shuffle(pred, patch_size), F.pixel_shuffle(target, patch_size)
    inside = (t[:, -1:] > 0).to(t.dtype)
    error = torch.zeros(len(t), dtype=t.dtype, device=t.device)
    for dim in (2, 3):  # rows, columns
        n = t.shape[dim] - 1
        both = inside.narrow(dim, 1, n) * inside.narrow(dim, 0, n)
        d_pred = p[:, :-1].narrow(dim, 1, n) - p[:, :-1].narrow(dim, 0, n)
        d_true = t[:, :-1].narrow(dim, 1, n) - t[:, :-1].narrow(dim, 0, n)
        error = error + ((d_pred - d_true).square() * both).sum(dim=(1, 2, 3))
    return error / (t.shape[2] * t.shape[3])


class BaseObjective(nn.Module):
    """A text-to-albedo UNet on its own (the bundle's base), same loss on the albedo latent."""

    def __init__(self, unet: nn.Module):
        super().__init__()
        self.unet = unet

    def forward(self, xa, t, ctx, target_a):
        loss = F.mse_loss(self.unet(xa, t, ctx).sample.float(), target_a)
        return loss, {"albedo": loss.detach()}


def objective(kind: str, models: Models, decoder_only: bool = False, gradient_weight: float = 0.0,
              loss_cap: float | None = None) -> nn.Module:
    """The stage's objective with exactly its trained modules requiring grad (all in train mode);
    `decoder_only` (VAE stages): of the VAE only its decoder and post_quant_conv; `gradient_weight`
    (pair stages of x0-predicting, patch-encoded pairs): the weight of position_gradient_error;
    `loss_cap` (the same stages; None: SAMPLE_LOSS_CAP) is checked here and applied by `prepare`."""
    models.freeze_all()
    for _, module in models.modules(kind):
        module.requires_grad_(True).train()
        if decoder_only:  # (a patch codec has neither: its `vae` stage is refused below)
            for frozen in (getattr(module, "encoder", None), getattr(module, "quant_conv", None)):
                if frozen is not None:
                    frozen.requires_grad_(False)
    if kind == "vae":
        if not list(models.geometry_vae.parameters()):
            raise InputError(f"{models.bundle}: a `vae` stage trains the geometry VAE, but this bundle's geometry "
                             "encoding (patch) has nothing to train: remove the stage")
        return VAEObjective(models.geometry_vae)
    if kind == "albedo_vae":
        return AlbedoVAEObjective(models.albedo_vae)
    if kind == "pair":
        for name, value, default in (("geometry_gradient_loss", gradient_weight, 0.0),
                                     ("geometry_loss_cap", SAMPLE_LOSS_CAP if loss_cap is None else loss_cap,
                                      SAMPLE_LOSS_CAP)):
            if value != default and models.geometry_prediction != "sample":
                raise InputError(f"{models.bundle}: {name} needs the patch geometry encoding (x0 prediction); "
                                 "this bundle's geometry branch predicts " + models.geometry_prediction)
        patch = int(models.geometry_vae.config.patch_size) if gradient_weight else None
        return PairObjective(models.pair, gradient_weight, patch)
    return BaseObjective(models.pair.base)


def set_gradient_checkpointing(kind: str, models: Models, enabled: bool) -> None:
    if kind == "pair":
        models.pair.enable_gradient_checkpointing(enabled)
        return
    module = models.module(VAE_KINDS.get(kind, "pair.base"))
    module.enable_gradient_checkpointing() if enabled else module.disable_gradient_checkpointing()


# -- inputs ------------------------------------------------------------------------------------


def _noise(seeds: list[int], shapes: list[tuple], device) -> list[torch.Tensor]:
    """Per sample, one generator seeded by its seed draws a tensor of each shape (in order)."""
    draws = [[] for _ in shapes]
    for seed in seeds:
        g = torch.Generator().manual_seed(int(seed))
        for k, shape in enumerate(shapes):
            draws[k].append(torch.randn(shape, generator=g))
    return [torch.stack(d).to(device) for d in draws]


def encode(vae: nn.Module, posterior: tuple[torch.Tensor, torch.Tensor], eps: torch.Tensor) -> torch.Tensor:
    """Posterior (mean, std) and eps -> (mean + std eps - shift) x scaling_factor, in float32."""
    mean, std = posterior
    shift = vae.config.get("shift_factor", None) or 0.0
    return (mean + std * eps - shift) * float(vae.config.scaling_factor)


# Self-conditioned pairs: the share of training samples whose geometry condition is the branch's own
# first estimate (the rest see zeros, as the first sampling step does). Chen et al. 2022 use 0.5; the
# first pass costs a forward of those samples, about 1/6 more per step.
SELF_CONDITION_RATE = 0.5


def self_condition_draws(seeds: list[int], device) -> torch.Tensor:
    """(B,) bool, True with probability SELF_CONDITION_RATE, drawn from each sample's seed in a
    stream of its own (the seed xor a constant): the noise the seed draws stays what it was."""
    draws = [torch.rand((), generator=torch.Generator().manual_seed(int(s) ^ 0x5E1F)) for s in seeds]
    return (torch.stack(draws) < SELF_CONDITION_RATE).to(device)


# x0-predicting branches: the loss on x0 is weighted by min(1 / sigma^2, cap). 1 / sigma^2 turns it
# into the v-prediction loss of the same network (|v - v'|^2 = |x0 - x0'|^2 / sigma^2), the weighting
# Li and He 2025 keep for x-prediction; clamped at low noise, where it would grow without bound and
# spend the network on fine corrections (min-SNR, Hang et al. 2023). At pure noise it is 1. Divided
# by the codec's scaling_factor squared, so that the loss measures x0 in model space whatever the
# input scaling (base.geometry_scale) and keeps its balance with the albedo term.
SAMPLE_LOSS_CAP = 5.0


def sample_loss_weight(models: Models, t: torch.Tensor, cap: float = SAMPLE_LOSS_CAP) -> torch.Tensor:
    """(B,) float32 min(1 / sigma_t^2, cap) / scaling_factor^2 for the training timesteps t (a
    stage's `geometry_loss_cap`, SAMPLE_LOSS_CAP by default)."""
    abar = torch.tensor(models.schedule.alphas_cumprod, dtype=torch.float64, device=t.device)[t]
    scale = float(models.module("geometry_vae").config.scaling_factor)
    return ((1.0 / (1.0 - abar).clamp_min(1e-12)).clamp_max(cap) / scale**2).float()


def _noised(models: Models, z: torch.Tensor, noise: torch.Tensor, t: torch.Tensor, prediction: str | None = None):
    """x_t = alpha z + sigma noise and the target of `prediction` (default: the schedule's)."""
    abar = torch.tensor(models.schedule.alphas_cumprod, dtype=torch.float64, device=z.device)[t]
    alpha = abar.sqrt().float().view(-1, 1, 1, 1)
    sigma = (1.0 - abar).sqrt().float().view(-1, 1, 1, 1)
    prediction = prediction or models.schedule.prediction_type
    target = z if prediction == "sample" else prediction_target(z, noise, alpha, sigma, prediction)
    return alpha * z + sigma * noise, target


@torch.no_grad()
def prepare(kind: str, models: Models, batch: dict, device: torch.device, encodings=None,
            loss_cap: float = SAMPLE_LOSS_CAP) -> dict:
    """A collated batch (data.collate) -> the objective's keyword inputs, on `device`. loss_cap:
    the stage's `geometry_loss_cap` (x0-predicting geometry branches).
    encodings: the stage's cache.FrozenEncodings (None: encode everything afresh). An albedo_vae
    batch with "albedo_target" (a `bleed_target` stage's, data.GIMDataset) reconstructs toward it."""
    enc = encodings or FrozenEncodings(models.text, models.vaes)

    def on_device(x: torch.Tensor) -> torch.Tensor:  # non-blocking from pinned batches (data.micro_batches)
        return x.to(device, non_blocking=True)

    seeds, t = batch["seed"], on_device(batch["timestep"])
    res = batch.get("resolution") or batch["geometry"].shape[-1]
    if kind == "vae":
        x = on_device(batch["geometry"])
        (eps,) = _noise(seeds, [latent_shape(models.geometry_vae, res)], device)
        return {"x": x, "eps": eps}
    if kind == "albedo_vae":
        (eps,) = _noise(seeds, [latent_shape(models.albedo_vae, res)], device)
        out = {"x": on_device(batch["albedo"]), "mask": on_device(batch["geometry"][:, -1:]), "eps": eps}
        if "albedo_target" in batch:
            out["target"] = on_device(batch["albedo_target"])
        return out
    ctx = on_device(batch["context"]) if "context" in batch else enc.context(batch["caption"])
    keys = list(zip(batch["index"], batch["rotation"])) if "index" in batch else None  # cache keys (data.collate)

    def latents(name: str, eps: torch.Tensor) -> torch.Tensor:
        if name in batch.get("posterior", {}):  # precomputed (train/latents.py): no encoder runs
            return encode(enc.vaes[name], tuple(map(on_device, batch["posterior"][name])), eps)
        x = on_device(batch["geometry" if name == "geometry_vae" else "albedo"])
        return encode(enc.vaes[name], enc.posterior(name, x, keys), eps)

    la = latent_shape(models.albedo_vae, res)
    if kind == "base":
        eps_a, noise_a = _noise(seeds, [la, la], device)
        xa, target_a = _noised(models, latents("albedo_vae", eps_a), noise_a, t)
        return {"xa": xa, "t": t, "ctx": ctx, "target_a": target_a}
    lg = latent_shape(models.geometry_vae, res)
    eps_a, eps_g, noise_a, noise_g = _noise(seeds, [la, lg, la, lg], device)
    xa, target_a = _noised(models, latents("albedo_vae", eps_a), noise_a, t)
    xg, target_g = _noised(models, latents("geometry_vae", eps_g), noise_g, t, models.geometry_prediction)
    out = {"xa": xa, "xg": xg, "t": t, "ctx": ctx, "target_a": target_a, "target_g": target_g}
    if models.geometry_prediction == "sample":
        out["weight_g"] = sample_loss_weight(models, t, loss_cap)
    if models.pair.geometry_self_condition:
        out["self_condition"] = self_condition_draws(seeds, device)
    return out


# -- after a VAE stage -----------------------------------------------------------------------


@torch.no_grad()
def latent_statistics(models: Models, kind: str, items, seed: int, stage: int, resolution: int, batch: int,
                      rank: int, world: int, albedo_background: str = "black") -> torch.Tensor:
    """Sum, sum of squares and count (float64, (3,)) of the unscaled posterior samples of the VAE
    a `kind` stage trains (VAE_KINDS), over this rank's share of the stage stream's first
    min(SCALE_SAMPLES, objects) positions, unrotated."""
    from gimdiff_cli.train.data import GIMDataset, SampleStream, collate

    vae = models.module(VAE_KINDS[kind])
    key = "geometry" if kind == "vae" else "albedo"
    stream = SampleStream(tuple(items), seed, stage, (0,), 0.0, models.schedule.num_train_timesteps)
    per_rank = max(1, min(SCALE_SAMPLES, len(items)) // world)
    specs = [stream.spec(q) for q in range(rank * per_rank, (rank + 1) * per_rank)]
    data = GIMDataset(stream, resolution, models.azimuth, albedo_background=albedo_background)
    device = next(vae.parameters()).device
    acc = torch.zeros(3, dtype=torch.float64, device=device)
    for k in range(0, len(specs), batch):
        chunk = collate([data[s] for s in specs[k:k + batch]])
        x = chunk[key].to(device)
        (eps,) = _noise(chunk["seed"], [latent_shape(vae, resolution)], device)
        posterior = vae.encode(x).latent_dist
        z = (posterior.mean.float() + posterior.std.float() * eps).double()
        acc += torch.stack([z.sum(), (z * z).sum(), torch.tensor(float(z.numel()), dtype=torch.float64, device=device)])
    return acc


def set_latent_scale(vae: nn.Module, stats: torch.Tensor) -> tuple[float, float]:
    """From summed statistics: shift_factor = mean and scaling_factor = 1 / std, as SD measured its
    0.18215, so the diffusion stages see zero-mean, unit-variance geometry latents."""
    total, squares, n = (float(v) for v in stats)
    mean = total / n
    std = max((squares / n - mean * mean), 1e-12) ** 0.5
    vae.register_to_config(scaling_factor=1.0 / std, shift_factor=mean)
    return mean, 1.0 / std


# -- the start bundle, sampling during a pair stage --------------------------------------------


def start_bundle(base: Path, run_dir: Path, is_main: bool, barrier, geometry_cross_attention: bool = False,
                 seed: int = 0, geometry_encoding: str = "vae", geometry_scale: float = 1.0,
                 geometry_self_condition: bool = False, geometry_width: int = 1) -> Path:
    """The bundle to start from: `base` itself, or an SD folder made into RUN_DIR/init_bundle by
    init-model (rank 0 builds it, the others wait at `barrier`)."""
    from gimdiff_cli.bundle_index import INDEX

    base = Path(base)
    if (base / INDEX).is_file():
        # a bundle holds its architecture; a config must not silently disagree with it
        from gimdiff_cli.bundle_index import read_index
        from gimdiff_cli.jsonfile import read_json_object

        components = read_index(base)["components"]
        if geometry_scale != 1.0:
            have = read_json_object(base / components["geometry_vae"] / "config.json").get("scaling_factor")
            if have != geometry_scale:
                raise InputError(f"{base}: base.geometry_scale {geometry_scale} is for SD folders; this bundle's geometry "
                                 f"codec has scaling_factor {have} (leave geometry_scale out, or start from an SD folder)")
        if geometry_self_condition and not read_json_object(base / components["pair"] / "config.json").get(
                "geometry_self_condition", False):
            raise InputError(f"{base}: base.geometry_self_condition is for SD folders; this bundle's pair is not "
                             "self-conditioned (leave it out, or start from an SD folder)")
        if geometry_width != 1:
            pair = read_json_object(base / components["pair"] / "config.json")
            have = [g // b for g, b in zip(pair["geometry"]["block_out_channels"], pair["base"]["block_out_channels"])]
            if have != [geometry_width] * len(have):
                raise InputError(f"{base}: base.geometry_width {geometry_width} is for SD folders; this bundle's geometry "
                                 f"branch has widths {pair['geometry']['block_out_channels']} against the base's "
                                 f"{pair['base']['block_out_channels']} (leave it out, or start from an SD folder)")
        return base
    if not (base / "model_index.json").is_file():
        raise InputError(f"{base}: base.path is neither a gimdiff bundle ({INDEX}) nor an SD folder (model_index.json)")
    out = Path(run_dir) / "init_bundle"
    if is_main and not (out / INDEX).is_file():
        from gimdiff_cli.models.init_model import init_model

        init_model(base, out, geometry_cross_attention=geometry_cross_attention, seed=seed,
                   geometry_encoding=geometry_encoding, geometry_scale=geometry_scale,
                   geometry_self_condition=geometry_self_condition, geometry_width=geometry_width)
    barrier()
    return out


def sample_validation(models: Models, prompts, out: Path, resolution: int, steps: int, guidance: float,
                      numbers: list[int] | None = None) -> list[str]:
    """Generate one GIM per prompt with the weights the models hold now: out/NN.npz and NN.png,
    NN (and the seed) the prompt's number (default: its position)."""
    from exporters import atomic_write_bytes
    from exporters.png import png_bytes
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.gim import save_gim
    from gimdiff_cli.models.bundle import TorchBundle
    from gimdiff_cli.preview import gim_panels
    from gimdiff_cli.runtime.torch_backend import TorchBackend

    models.pair.eval()
    bundle = TorchBundle(path=models.bundle, index=models.index, pair=models.pair, albedo_vae=models.albedo_vae,
                         geometry_vae=models.geometry_vae, text=models.text, scheduler_config=models.scheduler_config)
    backend = TorchBackend(bundle, str(next(models.pair.parameters()).device), torch.float32)
    files = []
    for k, prompt in zip(numbers if numbers is not None else range(len(prompts)), prompts):
        gim = generate(backend, GenerateRequest(prompt=prompt, seed=k, steps=steps, guidance=guidance,
                                                resolution=resolution)).gims[0]
        files.append(str(save_gim(gim, Path(out) / f"{k:02d}.npz")))
        files.append(str(atomic_write_bytes(Path(out) / f"{k:02d}.png", png_bytes(gim_panels(gim)))))
    return files
