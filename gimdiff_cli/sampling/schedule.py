"""Noise schedules in VP (alpha, sigma) form, timestep spacings, and the prediction parameterisation.

Conventions (method notes, section 3):
- A training timestep t in [0, T) has alpha_bar[t] = prod_{s <= t} (1 - beta_s); the noisy sample is
  x_t = alpha_t x0 + sigma_t eps with alpha_t = sqrt(alpha_bar[t]), sigma_t = sqrt(1 - alpha_bar[t]),
  so alpha^2 + sigma^2 = 1 (variance preserving).
- Zero terminal SNR (Lin et al. 2024, "Common diffusion noise schedules and sample steps are flawed")
  makes alpha_bar[T-1] exactly 0: alpha = 0, sigma = 1 there, where a v-prediction still gives a
  finite x0 (x0 = -v) but an epsilon-prediction gives none.
- Everything here is numpy float64; nothing imports torch. The conversions between a prediction
  and (x0, eps) take plain float coefficients, so they work on numpy arrays and torch tensors alike.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from gimdiff_cli.errors import InputError

PREDICTION_TYPES = ("v_prediction", "epsilon")
BETA_SCHEDULES = ("linear", "scaled_linear")
TIMESTEP_SPACINGS = ("trailing", "leading", "linspace")


def betas_for(num_train_timesteps: int = 1000, beta_start: float = 0.00085, beta_end: float = 0.012,
              beta_schedule: str = "scaled_linear") -> np.ndarray:
    """(T,) float64 betas, as diffusers defines them: "linear" spaces beta evenly, "scaled_linear"
    (Stable Diffusion's) spaces sqrt(beta) evenly.

    Computed in float64; diffusers computes in float32, which differs by ~5e-7 in alpha_bar and
    is not reproducible bit for bit anyway (torch's CPU linspace depends on the SIMD width).
    """
    if beta_schedule == "linear":
        return np.linspace(beta_start, beta_end, num_train_timesteps, dtype=np.float64)
    if beta_schedule == "scaled_linear":
        return np.linspace(beta_start**0.5, beta_end**0.5, num_train_timesteps, dtype=np.float64) ** 2
    raise ValueError(f"beta_schedule {beta_schedule!r} is not supported, want one of {BETA_SCHEDULES}")


def rescale_zero_terminal_snr(betas: np.ndarray) -> np.ndarray:
    """Rescale betas to zero terminal SNR: Algorithm 1 of Lin et al. 2024 (diffusers' function of
    the same name). sqrt(alpha_bar) is shifted so its last value is 0 and scaled so its first value
    is unchanged; the returned (T,) float64 betas end in exactly 1, so alpha_bar[-1] == 0 exactly."""
    sqrt_abar = np.sqrt(np.cumprod(1.0 - np.asarray(betas, dtype=np.float64)))
    first, last = sqrt_abar[0], sqrt_abar[-1]
    sqrt_abar = (sqrt_abar - last) * (first / (first - last))
    abar = sqrt_abar**2
    # Undo the cumulative product; abar[-1] == 0 gives alpha[-1] == 0, beta[-1] == 1 exactly.
    alphas = np.concatenate([abar[:1], abar[1:] / abar[:-1]])
    return 1.0 - alphas


def timesteps(num_steps: int, num_train_timesteps: int, spacing: str = "trailing",
              steps_offset: int = 0) -> np.ndarray:
    """(num_steps,) int64 descending training timesteps to sample at, as diffusers' DDIMScheduler
    spaces them (Lin et al. 2024, Table 2):
    - "trailing": from T-1 down in steps of T/n (999, 979, ..., 19 for n = 50, T = 1000). Starts at
      the zero-SNR step; the one to use with zero-terminal-SNR models.
    - "leading": 0, T//n, ... reversed, plus `steps_offset` (SD configs use 1: 981, ..., 1).
    - "linspace": round(linspace(0, T-1, n)) reversed.
    DPMSolverMultistepScheduler spaces "leading" and "linspace" differently (n+1 points without the
    last); "trailing" is the same in both.
    """
    if not 1 <= num_steps <= num_train_timesteps:
        raise ValueError(f"num_steps {num_steps} must be in [1, {num_train_timesteps}]")
    if spacing == "trailing":
        # diffusers' expression, float step included, so that rounding agrees for every n. Its
        # float arange gives n + 1 values for some n (61, 103, ... of 1000), the last one
        # timestep -1 (alpha_bar[-1] by wraparound: pure noise at the end): keep the first n.
        ts = np.round(np.arange(num_train_timesteps, 0, -num_train_timesteps / num_steps))[:num_steps]
        ts = ts.astype(np.int64) - 1
    elif spacing == "leading":
        ts = (np.arange(num_steps) * (num_train_timesteps // num_steps))[::-1].astype(np.int64) + steps_offset
    elif spacing == "linspace":
        ts = np.linspace(0, num_train_timesteps - 1, num_steps).round()[::-1].astype(np.int64)
    else:
        raise ValueError(f"timestep spacing {spacing!r} is not supported, want one of {TIMESTEP_SPACINGS}")
    return ts.copy()


@dataclass(frozen=True, eq=False)
class Schedule:
    """A discrete VP noise schedule and the network's prediction type.

    alphas_cumprod: (T,) float64 alpha_bar, non-increasing, in [0, 1] (stored read-only).
    prediction_type: "v_prediction" (v = alpha eps - sigma x0, Salimans & Ho 2022) or "epsilon".
    timestep_spacing, steps_offset: how `sampling_timesteps` spaces the sampler's steps.
    final_alpha_cumprod: the alpha_bar samplers step to after the last timestep. 1.0 (the default,
        DDIMScheduler's set_alpha_to_one=True and DPMSolverMultistep's final_sigmas_type="zero")
        ends on the clean x0 prediction; alpha_bar[0] (set_alpha_to_one=False / "sigma_min") ends
        at the noise level of t = 0.
    """

    alphas_cumprod: np.ndarray
    prediction_type: str = "v_prediction"
    timestep_spacing: str = "trailing"
    steps_offset: int = 0
    final_alpha_cumprod: float = 1.0

    def __post_init__(self) -> None:
        abar = np.array(self.alphas_cumprod, dtype=np.float64)  # a copy, so freezing it is safe
        if abar.ndim != 1 or abar.size == 0 or not np.all(np.isfinite(abar)):
            raise ValueError(f"alphas_cumprod must be a non-empty finite 1-D array, got shape {abar.shape}")
        if abar.min() < 0 or abar.max() > 1 or np.any(np.diff(abar) > 0):
            raise ValueError("alphas_cumprod must be non-increasing and within [0, 1]")
        if self.prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"prediction_type {self.prediction_type!r} is not supported, "
                             f"want one of {PREDICTION_TYPES}")
        if self.timestep_spacing not in TIMESTEP_SPACINGS:
            raise ValueError(f"timestep_spacing {self.timestep_spacing!r} is not supported, "
                             f"want one of {TIMESTEP_SPACINGS}")
        if not abar[0] <= self.final_alpha_cumprod <= 1:
            raise ValueError(f"final_alpha_cumprod {self.final_alpha_cumprod} must be in [alpha_bar[0], 1]")
        abar.setflags(write=False)
        object.__setattr__(self, "alphas_cumprod", abar)
        object.__setattr__(self, "final_alpha_cumprod", float(self.final_alpha_cumprod))

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> Schedule:
        """The schedule a diffusers scheduler config (`scheduler/scheduler_config.json`) describes.

        Reads num_train_timesteps, beta_start, beta_end, beta_schedule, trained_betas,
        rescale_betas_zero_snr, prediction_type, timestep_spacing, steps_offset and the final step
        (set_alpha_to_one, else final_sigmas_type); missing keys take DDIMScheduler's defaults, so
        the result is the schedule `DDIMScheduler.from_config(config)` would use. Other keys (the
        scheduler class, clip_sample, ...) are ignored: configs carry many that do not change it.
        """
        get = config.get
        try:
            if get("trained_betas") is not None:
                betas = np.asarray(get("trained_betas"), dtype=np.float64)
            else:
                betas = betas_for(int(get("num_train_timesteps", 1000)), float(get("beta_start", 0.0001)),
                                  float(get("beta_end", 0.02)), str(get("beta_schedule", "linear")))
            if get("rescale_betas_zero_snr", False):
                betas = rescale_zero_terminal_snr(betas)
            abar = np.cumprod(1.0 - betas)
            final_sigmas = get("final_sigmas_type", "zero")
            if "set_alpha_to_one" in config:  # DDIM-family configs
                to_one = bool(config["set_alpha_to_one"])
            elif final_sigmas in ("zero", "sigma_min"):  # DPM-Solver-family configs
                to_one = final_sigmas == "zero"
            else:
                raise ValueError(f"final_sigmas_type {final_sigmas!r} is not supported")
            final = 1.0 if to_one else abar[0]
            return cls(abar, prediction_type=str(get("prediction_type", "epsilon")),
                       timestep_spacing=str(get("timestep_spacing", "leading")),
                       steps_offset=int(get("steps_offset", 0)), final_alpha_cumprod=final)
        except (TypeError, ValueError) as e:
            raise InputError(f"scheduler config: {e}") from e

    @property
    def num_train_timesteps(self) -> int:
        """T, the number of training timesteps."""
        return int(self.alphas_cumprod.shape[0])

    @property
    def is_zero_snr(self) -> bool:
        """Whether the last training timestep is pure noise (alpha_bar[T-1] == 0)."""
        return bool(self.alphas_cumprod[-1] == 0.0)

    def alpha_sigma(self, t: int) -> tuple[float, float]:
        """(alpha, sigma) = (sqrt(alpha_bar[t]), sqrt(1 - alpha_bar[t])) as Python floats."""
        if not 0 <= int(t) < self.num_train_timesteps:
            raise ValueError(f"timestep {t} is outside [0, {self.num_train_timesteps})")
        abar = float(self.alphas_cumprod[int(t)])
        return abar**0.5, (1.0 - abar) ** 0.5

    def sampling_timesteps(self, num_steps: int) -> np.ndarray:
        """`timesteps(num_steps, T, self.timestep_spacing, self.steps_offset)`."""
        return timesteps(num_steps, self.num_train_timesteps, self.timestep_spacing, self.steps_offset)


def sampling_schedule(config: Mapping[str, Any]) -> tuple[Schedule, list[str]]:
    """The schedule `gimdiff generate` samples with, from a base's scheduler config, and what it
    changed from the config's own reading (`Schedule.from_config`), in words:

    - **It ends on the clean prediction** (final alpha_bar 1). A DDIM-family config with
      `set_alpha_to_one: false` (SD 2.1 ships it) ends at alpha_bar[0] instead, leaving noise of
      sigma = sqrt(1 - alpha_bar[0]) (about 0.03) in the result: invisible in an SD image latent,
      but a position error of up to a pixel spacing in a geometry image.
    - **Zero-SNR v-prediction bases sample with trailing spacing** from T - 1, whatever the
      config's `timestep_spacing` (SD 2.1's own config says "leading" with steps_offset 1, which
      starts 25 steps at t = 961): a zero terminal SNR exists so that sampling starts from pure
      noise (Lin et al. 2024, section 3.3, use trailing spacing for it).
    """
    schedule = Schedule.from_config(config)
    changed = []
    if schedule.final_alpha_cumprod != 1.0:
        changed.append(f"the last step goes to the clean prediction, not to alpha_bar[0] = "
                       f"{schedule.alphas_cumprod[0]:.4f} (sigma {(1 - schedule.alphas_cumprod[0]) ** 0.5:.3f} of noise left)")
    spacing, offset = schedule.timestep_spacing, schedule.steps_offset
    if schedule.is_zero_snr and schedule.prediction_type == "v_prediction" and (spacing, offset) != ("trailing", 0):
        changed.append(f"timesteps are spaced 'trailing' from t = {schedule.num_train_timesteps - 1} (zero SNR), "
                       f"not {spacing!r} with steps_offset {offset}")
        spacing, offset = "trailing", 0
    return dataclasses.replace(schedule, final_alpha_cumprod=1.0, timestep_spacing=spacing, steps_offset=offset), changed


def prediction_to_x0_eps(pred: Any, x: Any, alpha: float, sigma: float,
                         prediction_type: str) -> tuple[Any, Any]:
    """(x0, eps) from a network prediction at a VP noise level (alpha, sigma), alpha^2 + sigma^2 = 1.

    v: x0 = alpha x - sigma v, eps = sigma x + alpha v (finite at alpha = 0: x0 = -v, eps = x).
    epsilon: x0 = (x - sigma eps) / alpha, undefined at alpha = 0 (zero terminal SNR).
    pred, x: arrays of one shape (numpy or torch); the results have it too.
    """
    if prediction_type == "v_prediction":
        return alpha * x - sigma * pred, sigma * x + alpha * pred
    if prediction_type == "epsilon":
        if alpha == 0.0:
            raise ValueError("an epsilon prediction gives no x0 at alpha_bar = 0 (zero terminal SNR): "
                             "use a v_prediction model, or a spacing that skips the last timestep")
        return (x - sigma * pred) / alpha, pred
    raise ValueError(f"prediction_type {prediction_type!r} is not supported, want one of {PREDICTION_TYPES}")


def sample_to_prediction(x0: Any, x: Any, alpha: float, sigma: float, prediction_type: str) -> Any:
    """A clean-sample (x0) prediction of x at the level (alpha, sigma) rewritten as `prediction_type`:
    eps = (x - alpha x0) / sigma, and v = alpha eps - sigma x0 = (alpha x - x0) / sigma. Exact, so
    `prediction_to_x0_eps` of the result gives x0 back. Undefined at sigma = 0 (alpha_bar = 1),
    which no sampling timestep reaches (alpha_bar[0] < 1)."""
    if sigma <= 0.0:
        raise ValueError("a clean-sample prediction has no v or epsilon form at sigma = 0 (alpha_bar = 1)")
    eps = (x - alpha * x0) / sigma
    return prediction_target(x0, eps, alpha, sigma, prediction_type)


def prediction_target(x0: Any, eps: Any, alpha: float, sigma: float, prediction_type: str) -> Any:
    """What the network should predict for x_t = alpha x0 + sigma eps: the training target, the
    inverse of `prediction_to_x0_eps` (v = alpha eps - sigma x0, or eps)."""
    if prediction_type == "v_prediction":
        return alpha * eps - sigma * x0
    if prediction_type == "epsilon":
        return eps
    raise ValueError(f"prediction_type {prediction_type!r} is not supported, want one of {PREDICTION_TYPES}")
