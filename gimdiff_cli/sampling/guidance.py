"""Classifier-free guidance for the albedo/geometry pair, as a model wrapper that works with every sampler.

The sampler state is (B, C_albedo + C_geometry, h, w); channels [:split] are the albedo stream and
[split:] the geometry stream. Each stream gets its own guidance scale and is rescaled on its own
(method notes, section 3). Guidance may be limited to an interval of noise levels (Kynkaanniemi et al.
2024): outside it the network runs on the conditional half alone. numpy and torch inputs both work;
torch is imported only for torch input.
"""

from __future__ import annotations

from typing import Any, Callable

from gimdiff_cli.sampling.samplers import Array, Model

ConditionedModel = Callable[[Array, int, Any], Array]


def _is_torch(a: Any) -> bool:
    return type(a).__module__.startswith("torch")


def _cat(parts: list[Array], axis: int) -> Array:
    if _is_torch(parts[0]):
        import torch  # the input is a torch tensor, so torch is already imported

        return torch.cat(parts, dim=axis)
    import numpy as np

    return np.concatenate(parts, axis=axis)


def _cat_tree(a: Any, b: Any) -> Any:
    """Concatenate two conditionings of one structure along the batch axis, leaf by leaf: arrays,
    tensors, and tuples, lists and dicts of them; None stays None (an absent input)."""
    if a is None and b is None:
        return None
    if isinstance(a, dict):
        return {k: _cat_tree(a[k], b[k]) for k in a}
    if isinstance(a, (tuple, list)):
        return type(a)(_cat_tree(x, y) for x, y in zip(a, b, strict=True))
    return _cat([a, b], axis=0)


def _std(a: Array) -> Array:
    """(B, 1, ..., 1) population std per sample over the non-batch dims, in float32 or wider."""
    dims = tuple(range(1, a.ndim))
    if _is_torch(a):
        return (a.float() if a.element_size() < 4 else a).std(dim=dims, keepdim=True, correction=0)
    import numpy as np

    return a.std(axis=dims, keepdims=True, dtype=np.promote_types(a.dtype, np.float32))


def rescale_guidance(guided: Array, cond: Array, phi: float) -> Array:
    """Guidance rescale (Lin et al. 2024, section 3.4; diffusers' rescale_noise_cfg): scale `guided`
    per sample by std(cond) / std(guided), then mix phi of that with (1 - phi) of `guided`.

    guided, cond: (B, ...) predictions of one stream. phi = 0 returns `guided` unchanged; phi = 1
    gives std(result) == std(cond) per sample. A sample whose guided std is 0 is left unchanged.
    Like diffusers, this acts on the prediction itself (v for a v-prediction model).
    """
    if phi == 0:
        return guided
    std_c, std_g = _std(cond), _std(guided)
    if _is_torch(guided):
        ratio = (std_c / std_g.clamp_min(1e-30)).where(std_g > 0, 1.0)
    else:
        import numpy as np

        ratio = np.where(std_g > 0, std_c / np.maximum(std_g, 1e-30), 1.0)
    factor = phi * ratio + (1.0 - phi)
    return guided * (factor.to(guided.dtype) if _is_torch(guided) else factor.astype(guided.dtype))


def guided(model: ConditionedModel, *, uncond_cond: tuple[Any, Any], scale: float,
           geometry_scale: float | None = None, rescale: float = 0.7, split: int,
           guide_at: Callable[[int], bool] | None = None) -> Model:
    """Classifier-free guidance (Ho & Salimans 2022) with per-stream scales and guidance rescale.

    model: `model(x, t, context) -> pred`, the pair network for a batch of any size, with pred in
        x's shape (B, C, h, w) and parameterisation.
    uncond_cond: (uncond, cond), the contexts for the unconditional (empty / negative prompt) and
        conditional halves, each for batch B, in whatever form `model` takes: an array or tensor,
        or a tuple, list or dict of them (None leaves allowed). They are concatenated along the
        batch axis once, here, not at every step.
    scale: guidance scale s of the albedo stream (channels [:split]): pred = u + s (c - u).
    geometry_scale: the same for the geometry stream (channels [split:]); None means `scale`.
    rescale: guidance-rescale phi, applied to each stream separately (0 turns it off).
    split: C_albedo, the number of albedo channels, 1 <= split <= C (split == C: one stream).
    guide_at: `guide_at(t) -> bool`, whether timestep t is guided (None: every one). An unguided
        step returns the conditional prediction, from a batch of B rows instead of 2B.
    Returns `guided_model(x, t) -> pred` with the sampler contract. When both scales are 1 the
    result is the conditional prediction and the model runs on batch B, not 2B. A guided batch
    is the unconditional rows first, then the conditional ones.
    """
    geometry_scale = scale if geometry_scale is None else geometry_scale
    if split < 1:
        raise ValueError(f"split {split} must be >= 1 (the number of albedo channels)")
    uncond, cond = uncond_cond
    if scale == 1 and geometry_scale == 1:
        return lambda x, t: model(x, t, cond)
    both = _cat_tree(uncond, cond)

    def guided_model(x: Array, t: int) -> Array:
        if guide_at is not None and not guide_at(t):
            return model(x, t, cond)
        b, c = x.shape[0], x.shape[1]
        if split > c:
            raise ValueError(f"split {split} is more than the state's {c} channels")
        pred = model(_cat([x, x], axis=0), t, both)
        if tuple(pred.shape) != (2 * b, *x.shape[1:]):
            raise ValueError(f"model returned shape {tuple(pred.shape)} for input {(2 * b, *x.shape[1:])}")
        streams = [(slice(0, split), scale), (slice(split, c), geometry_scale)][: 1 if split == c else 2]
        out = []
        for channels, s in streams:
            u_s, c_s = pred[:b, channels], pred[b:, channels]
            g = c_s if s == 1 else u_s + s * (c_s - u_s)  # s == 1: exactly cond, no rescale needed
            out.append(g if s == 1 else rescale_guidance(g, c_s, rescale))
        return out[0] if len(out) == 1 else _cat(out, axis=1)

    return guided_model


def autoguided(good: ConditionedModel, bad: ConditionedModel, *, scale: float, channels: slice) -> ConditionedModel:
    """Autoguidance (Karras et al. 2024, "Guiding a diffusion model with a bad version of itself"):
    pred = bad + scale (good - bad) on `channels` of the prediction, good's prediction elsewhere.

    good, bad: `model(x, t, context) -> pred` of one parameterisation, in x's shape (B, C, h, w);
    bad is a weaker version of good (less trained, or smaller) that makes the same kind of errors
    more strongly, so extrapolating away from it removes them without the loss of variety that
    guiding away from the unconditional model costs. Both see the same conditioning. scale 1
    returns good's prediction. The result takes classifier-free guidance (`guided`) on top.
    """

    def model(x: Array, t: int, context: Any) -> Array:
        g = good(x, t, context)
        if scale == 1:
            return g
        b = bad(x, t, context)
        mixed = b[:, channels] + scale * (g[:, channels] - b[:, channels])
        before, after = g[:, : channels.start or 0], g[:, channels.stop:] if channels.stop is not None else g[:, :0]
        return _cat([before, mixed, after], axis=1)

    return model


def sigma_interval(alpha_sigma: Callable[[int], tuple[float, float]], low: float, high: float) -> Callable[[int], bool]:
    """The `guide_at` of guidance limited to noise levels sigma/alpha in (low, high] (Kynkaanniemi
    et al. 2024, "Applying guidance in a limited interval": guidance at high noise costs diversity,
    at low noise it does little). alpha_sigma: `Schedule.alpha_sigma`, t -> (alpha, sigma);
    sigma/alpha is EDM's sigma, the noise-to-signal ratio (infinite at a zero-SNR schedule's last
    timestep). high may be math.inf; low 0 and high inf guide every step."""
    if not 0 <= low < high:
        raise ValueError(f"guidance interval ({low}, {high}]: want 0 <= low < high")

    def guide_at(t: int) -> bool:
        alpha, sigma = alpha_sigma(t)
        ratio = sigma / alpha if alpha > 0 else float("inf")
        return low < ratio <= high

    return guide_at
