"""Samplers as plain functions (k-diffusion style): `sample_x(model, x, schedule, timesteps, ...)`.

Contract:
- `model(x, t) -> pred`: x is the whole sampler state, (B, C, h, w) (for gimdiff the albedo and
  geometry latents side by side on the channel axis; the pair model splits them), t a Python int
  training timestep; pred has x's shape, in the schedule's parameterisation (v or epsilon).
- `timesteps`: descending training timesteps (e.g. `schedule.sampling_timesteps(n)`). Step i goes
  from timesteps[i] to timesteps[i+1], the last one to `schedule.final_alpha_cumprod` (1.0 by
  default: the result is the last x0 prediction). DDIMScheduler steps to t - T//n instead: the
  same for "leading" spacing, and for "trailing" when T % n == 0 (n = 10, 25, 50 of 1000);
  otherwise it lands between the timesteps it was given, and we do not copy that.
- `callback(i, t, x, x0)` after each model call: x the state at t (the model's input), x0 the
  clean prediction. Return value ignored.
- Works on numpy arrays and torch tensors: every coefficient is a Python float computed from the
  float64 schedule, so the arithmetic is whatever the array type does (float32 stays float32).
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

from gimdiff_cli.sampling.schedule import Schedule, prediction_to_x0_eps

Array = Any  # numpy.ndarray or torch.Tensor
Model = Callable[[Array, int], Array]
Callback = Callable[[int, int, Array, Array], None]
Noise = Callable[[Array], Array]


def _levels(schedule: Schedule, timesteps: Sequence[int]) -> tuple[list[int], list[float]]:
    """The timesteps as ints and the alpha_bar of each, plus the final one: n ints, n + 1 floats."""
    ts = [int(t) for t in timesteps]
    if not ts:
        raise ValueError("timesteps is empty")
    if any(b >= a for a, b in zip(ts, ts[1:])):
        raise ValueError(f"timesteps must be strictly descending, got {ts}")
    if ts[-1] < 0 or ts[0] >= schedule.num_train_timesteps:
        raise ValueError(f"timesteps must lie in [0, {schedule.num_train_timesteps}), got {ts[-1]}..{ts[0]}")
    abars = [float(schedule.alphas_cumprod[t]) for t in ts]
    return ts, abars + [schedule.final_alpha_cumprod]


def denoise(model: Model, x: Array, t: int, abar: float, prediction_type: str) -> tuple[Array, Array]:
    """Run the model at x (noise level alpha_bar = abar) and return (x0, eps), whatever it predicts."""
    return prediction_to_x0_eps(model(x, t), x, abar**0.5, (1.0 - abar) ** 0.5, prediction_type)


def sample_ddim(model: Model, x: Array, schedule: Schedule, timesteps: Sequence[int], eta: float = 0.0,
                noise: Noise | None = None, callback: Callback | None = None) -> Array:
    """DDIM (Song et al. 2021, eq. 12), in alpha/sigma form, so the zero-SNR first step is finite.

    x: the initial state at timesteps[0] (pure noise N(0, I) when that step has zero SNR).
    eta: 0 is deterministic (the probability-flow ODE's first-order solver); 1 is DDPM-like
        ancestral sampling. eta > 0 needs `noise(x) -> N(0, I) array like x` (see `gaussian_noise`),
        so that the caller owns the random generator.
    Returns the state at the final level (x0 when final_alpha_cumprod == 1).
    """
    if eta < 0:
        raise ValueError(f"eta {eta} must be >= 0")
    if eta > 0 and noise is None:
        raise ValueError("DDIM with eta > 0 needs a noise function: noise=gaussian_noise(generator)")
    ts, abars = _levels(schedule, timesteps)
    for i, t in enumerate(ts):
        abar, abar_next = abars[i], abars[i + 1]
        x0, eps = denoise(model, x, t, abar, schedule.prediction_type)
        if callback is not None:
            callback(i, t, x, x0)
        # sigma_eta^2 = eta^2 (1 - abar') / (1 - abar) (1 - abar / abar'): eq. 16 of Song et al.;
        # 0 at the final step to abar' = 1, and abar = 0 (first zero-SNR step) is fine.
        var = eta**2 * (1.0 - abar_next) / (1.0 - abar) * (1.0 - abar / abar_next) if eta > 0 else 0.0
        x = abar_next**0.5 * x0 + max(1.0 - abar_next - var, 0.0) ** 0.5 * eps
        if var > 0:
            x = x + var**0.5 * noise(x)
    return x


def _log_snr(abar: float) -> float:
    """lambda = log(alpha / sigma), -inf at zero SNR and +inf at alpha_bar = 1."""
    if abar == 0.0:
        return -math.inf
    if abar == 1.0:
        return math.inf
    return 0.5 * math.log(abar / (1.0 - abar))


def sample_dpmpp_2m(model: Model, x: Array, schedule: Schedule, timesteps: Sequence[int],
                    callback: Callback | None = None) -> Array:
    """DPM-Solver++(2M) (Lu et al. 2022, Algorithm 2: data prediction, multistep, second order).

    With lambda = log(alpha / sigma), h = lambda' - lambda and r = h_prev / h, each step is
        x' = (sigma' / sigma) x + alpha' (1 - e^-h) D,  D = (1 + 1/(2r)) x0 - 1/(2r) x0_prev,
    and D = x0 (first order, the DDIM step) wherever h or h_prev is infinite. That covers:
    - the first step (no x0_prev);
    - the step after a zero-SNR start, where lambda = -inf makes h_prev = inf: the correction
      1/(2r) = h / (2 h_prev) tends to 0, so the limit is first order too (diffusers instead
      clamps alpha_bar[T-1] to 2**-24, which gives that step a small, schedule-made correction);
    - a last step to alpha_bar = 1 (sigma' = 0, h = inf): x' = x0, as diffusers does for
      final_sigmas_type="zero".
    With final_alpha_cumprod < 1 the last step of a run under 15 steps is first order as well
    (diffusers' default lower_order_final): one 2M step over that long last interval overshoots.
    """
    ts, abars = _levels(schedule, timesteps)
    x0_prev, h_prev = None, math.inf
    for i, t in enumerate(ts):
        abar, abar_next = abars[i], abars[i + 1]
        x0, _ = denoise(model, x, t, abar, schedule.prediction_type)
        if callback is not None:
            callback(i, t, x, x0)
        h = _log_snr(abar_next) - _log_snr(abar)  # > 0; inf from a zero-SNR level or to a clean one
        d = x0
        short_run_last = i == len(ts) - 1 and len(ts) < 15
        if x0_prev is not None and math.isfinite(h) and 0.0 < h_prev < math.inf and not short_run_last:
            c = h / (2.0 * h_prev)  # 1 / (2r)
            d = (1.0 + c) * x0 - c * x0_prev
        # alpha' (1 - e^-h) via expm1: no cancellation on short steps; alpha' itself when h = inf.
        coef_d = abar_next**0.5 * (-math.expm1(-h) if math.isfinite(h) else 1.0)
        x = ((1.0 - abar_next) / (1.0 - abar)) ** 0.5 * x + coef_d * d
        x0_prev, h_prev = x0, h
    return x


def gaussian_noise(generator: Any) -> Noise:
    """A `noise(x)` function drawing N(0, I) like x from `generator`: a numpy Generator (numpy x;
    drawn in float64, cast to x's dtype) or a torch.Generator (torch x; drawn in float32 on the
    generator's device and moved to x's, as diffusers' randn_tensor does)."""
    if type(generator).__module__.startswith("numpy"):
        return lambda x: generator.standard_normal(x.shape).astype(x.dtype, copy=False)

    def torch_noise(x: Array) -> Array:
        import torch  # only reached with a torch generator, so torch is already imported

        return torch.randn(x.shape, generator=generator, device=generator.device,
                           dtype=torch.float32).to(device=x.device, dtype=x.dtype)

    return torch_noise


SAMPLERS: dict[str, Callable[..., Array]] = {"ddim": sample_ddim, "dpmpp_2m": sample_dpmpp_2m}
