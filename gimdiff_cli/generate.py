"""Text -> geometry images: the generation pipeline, the same for every backend.

prompt -> text context (uncond and cond) -> sampler over the guided model pair -> both latents
-> VAE decoders -> mask threshold -> model space -> Cartesian positions -> GeometryImage, one per
sample. Meshing and export happen in the caller (mesh/, exporters/; gimdiff_cli/api.py).

One sampler batch may hold several prompts, each with its own seed and negative prompt
(`GenerateRequest.batch`). Every prompt's rows are made exactly as a request for that prompt
alone would make them: its text is encoded on its own (`[text] * num_samples`, as the
single-prompt path does, so that nothing can depend on the other prompts, such as the padding to
the longest or the activation scales of a dynamically quantised encoder) and its noise is drawn
from its own seed. The networks treat the rows of a batch independently, so a batched prompt
comes out as it would alone: bit for bit on onnxruntime's CPU provider (tests/test_api.py,
tests/test_generate_batch.py); a backend whose kernels change with the batch size can differ by
float32 rounding (torch on the CPU: positions within 9e-7, docs/api.md).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from gimdiff_cli.errors import InputError
from gimdiff_cli.gim import GeometryImage, from_model_space
from gimdiff_cli.sampling import (SAMPLERS, guided, sampling_schedule, sigma_interval, with_geometry_prediction,
                                  with_self_condition)
from gimdiff_cli.sampling.guidance import _cat

MASK_THRESHOLD = 0.0  # the mask channel is trained towards +1 inside charts and -1 outside


@dataclass(frozen=True)
class Prompt:
    """One prompt of a sampler batch: its text, the seed of its starting noise, its negative prompt."""

    text: str
    seed: int = 0
    negative: str = ""


@dataclass
class GenerateRequest:
    prompt: str = ""
    negative: str = ""
    num_samples: int = 1  # samples per prompt, all drawn from the prompt's one seed
    seed: int = 0
    steps: int | None = None
    guidance: float | None = None
    geometry_guidance: float | None = None
    guidance_rescale: float | None = None
    # Guidance only at noise levels sigma/alpha in (low, high] (sampling.sigma_interval); high None
    # is no upper bound. None: the bundle's default, else every step.
    guidance_interval: tuple[float, float | None] | None = None
    resolution: int | None = None
    sampler: str | None = None
    style: object = None  # (1, 1, D) IP-Adapter image embeddings from backend.attach_style, or None
    min_chart_pixels: int | None = None  # drop charts under this many pixels; None: the bundle's default, else 0 (keep all)
    # Several prompts in one sampler batch, num_samples rows each; when given, prompt, negative and
    # seed above are not used.
    batch: tuple[Prompt, ...] = ()

    def prompts(self) -> list[Prompt]:
        """The prompts of the batch, in order: `batch`, or the one prompt of the fields above."""
        return list(self.batch) or [Prompt(self.prompt, self.seed, self.negative)]


@dataclass
class GenerateResult:
    gims: list[GeometryImage]
    timings: dict = field(default_factory=dict)


def generate(backend, req: GenerateRequest, progress: Callable[[int, int], None] | None = None) -> GenerateResult:
    """Sample `req.num_samples` GIMs per prompt of `req.prompts()` in one batch from `backend`
    (runtime/__init__.py) -> GIMs prompt-major (prompt 0's samples, then prompt 1's, ...).
    progress(step, steps) after each sampler step."""
    defaults = backend.settings.get("defaults", {})
    steps = req.steps or defaults.get("steps", 25)
    scale = req.guidance if req.guidance is not None else defaults.get("guidance", 7.5)
    geometry_scale = req.geometry_guidance if req.geometry_guidance is not None else defaults.get("geometry_guidance")
    rescale = req.guidance_rescale if req.guidance_rescale is not None else defaults.get("guidance_rescale", 0.7)
    if req.guidance_interval is not None:
        interval = guidance_interval(req.guidance_interval)
    else:
        try:
            interval = guidance_interval(defaults.get("guidance_interval"))
        except InputError as e:  # a bundle's default: name the bundle
            raise InputError(f"{getattr(backend, 'path', 'the model')}: defaults: {e}") from None
    resolution = req.resolution or defaults.get("resolution", 768)
    sampler = SAMPLERS[req.sampler or defaults.get("sampler", "dpmpp_2m")]
    factor = backend.scale_factor
    if resolution % factor:
        raise ValueError(f"resolution {resolution} is not a multiple of the VAE factor {factor}")
    timings = {}
    t0 = time.perf_counter()
    items, n = req.prompts(), req.num_samples
    b = n * len(items)
    context = (_encode(backend, [p.negative for p in items], n), _encode(backend, [p.text for p in items], n))
    if req.style is not None:  # the unconditional half sees no image, as diffusers' IP-Adapter pipelines do
        image = req.style.repeat(b, 1, 1)
        context = ((context[0], image * 0), (context[1], image))
    timings["text"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    schedule, _ = sampling_schedule(backend.scheduler_config)  # clean last step, trailing for zero SNR
    timesteps = schedule.sampling_timesteps(steps)
    channels = backend.albedo_channels + backend.geometry_channels
    x = _concat([backend.initial_noise((n, channels, resolution // factor, resolution // factor), p.seed)
                 for p in items])
    # A self-conditioned pair reads its previous geometry prediction (each sampling run from zeros);
    # a patch-codec geometry stream predicts x0; the sampler and guidance see the schedule's type.
    network = with_self_condition(backend.pair, backend.albedo_channels) if backend.self_conditioned else backend.pair
    pair = with_geometry_prediction(network, schedule, backend.albedo_channels,
                                    backend.settings.get("latents", {}).get("geometry_prediction"))
    guide_at = None if interval is None else sigma_interval(schedule.alpha_sigma, *interval)
    model = guided(pair, uncond_cond=context, scale=scale, geometry_scale=geometry_scale,
                   rescale=rescale, split=backend.albedo_channels, guide_at=guide_at)
    callback = (lambda i, t, x_, x0: progress(i + 1, len(timesteps))) if progress else None
    x = sampler(model, x, schedule, timesteps, callback=callback)
    timings["sampling"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    albedo, geometry = backend.decode(x)
    timings["decode"] = time.perf_counter() - t0
    azimuth = backend.settings.get("geometry", {}).get("azimuth", "cossin")
    min_pixels = req.min_chart_pixels if req.min_chart_pixels is not None else int(defaults.get("min_chart_pixels", 0))
    common = {"steps": steps, "guidance": scale,
              "geometry_guidance": scale if geometry_scale is None else geometry_scale}
    if interval is not None:
        common["guidance_interval"] = list(_unbounded_as_none(*interval))
    gims = [to_gim(albedo[k], geometry[k], azimuth, min_chart_pixels=min_pixels,
                   meta={"source": "gimdiff generate", "prompt": items[k // n].text, "negative": items[k // n].negative,
                         "seed": items[k // n].seed, "sample": k % n, **common})
            for k in range(b)]
    return GenerateResult(gims=gims, timings=timings)


def guidance_interval(value) -> tuple[float, float] | None:
    """A guidance interval as a request or a bundle's defaults give it -> (low, high) with high
    math.inf for no upper bound, or None (guide every step). value: None, or (low, high) with high
    None or inf for no upper bound; (0, None) is every step too, so it comes back as None."""
    if value is None:
        return None
    try:
        low, high = value
        low, high = float(low), math.inf if high is None else float(high)
    except (TypeError, ValueError):
        raise InputError(f"guidance interval {value!r}: want (low, high), high None for no bound") from None
    if not 0 <= low < high:
        raise InputError(f"guidance interval ({low}, {high}]: want 0 <= low < high")
    return None if (low, high) == (0.0, math.inf) else (low, high)


def parse_guidance_interval(text: str) -> tuple[float, float | None]:
    """"LOW,HIGH" (HIGH "inf" for no upper bound), as the command line gives it -> (low, high or None)."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        low, high = float(parts[0]), float(parts[1])
    except ValueError:
        raise InputError(f"guidance interval {text!r}: want LOW,HIGH (HIGH inf for no upper bound)") from None
    guidance_interval((low, high))  # checks it
    return _unbounded_as_none(low, high)


def _unbounded_as_none(low: float, high: float) -> tuple[float, float | None]:
    """(low, high) with an infinite high written None, as JSON and requests hold it."""
    return low, None if math.isinf(high) else high


def _encode(backend, texts: list[str], n: int):
    """Each text encoded on its own, n rows of it -> (len(texts) n, tokens, D) context (module docstring)."""
    return _concat([backend.encode_text([text] * n) for text in texts])


def _concat(parts: list):
    """Batch-axis concatenation of backend arrays; one part is returned as it is."""
    return parts[0] if len(parts) == 1 else _cat(parts, axis=0)


def to_gim(albedo: np.ndarray, geometry: np.ndarray, azimuth: str, meta: dict, min_chart_pixels: int = 0) -> GeometryImage:
    """Decoded images -> GIM. albedo: (H, W, 3) uint8; geometry: (H, W, C + 1) float32 model-space
    positions and the mask channel last. Charts are the 4-connected components of the mask;
    those under `min_chart_pixels` pixels are dropped (specks of mask that decode as stray shards
    in space; a chart smaller than one latent cell, the VAE factor squared, is below what the
    latents can describe)."""
    mask = geometry[..., -1] > MASK_THRESHOLD
    if min_chart_pixels > 0 and mask.any():
        from gimdiff_cli.mesh.parts import label_mask_components

        labels = label_mask_components(mask)
        sizes = np.bincount(labels[mask])
        mask &= sizes[np.maximum(labels, 0)] >= min_chart_pixels
    xyz = from_model_space(geometry[..., :-1], azimuth)
    xyz[~mask] = 0.0
    return GeometryImage.from_mask_components(xyz.astype(np.float32), mask, albedo, meta=meta)
