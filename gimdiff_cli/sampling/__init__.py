"""Sampling: noise schedules, samplers (DDIM, DPM-Solver++(2M)) and classifier-free guidance.

Pure functions over numpy arrays or torch tensors; importing this package does not import torch.
A sampler runs a model `model(x, t) -> prediction` from noise to a clean state:

    schedule = Schedule.from_config(scheduler_config)        # diffusers scheduler_config.json
    model = guided(pair, uncond_cond=(empty, prompt), scale=7.5, split=4)
    x = SAMPLERS["dpmpp_2m"](model, noise, schedule, schedule.sampling_timesteps(25))
"""

from gimdiff_cli.sampling.guidance import autoguided, guided, rescale_guidance, sigma_interval
from gimdiff_cli.sampling.samplers import SAMPLERS, denoise, gaussian_noise, sample_ddim, sample_dpmpp_2m
from gimdiff_cli.sampling.streams import with_geometry_prediction, with_self_condition
from gimdiff_cli.sampling.schedule import (
    Schedule,
    betas_for,
    prediction_target,
    prediction_to_x0_eps,
    rescale_zero_terminal_snr,
    sample_to_prediction,
    sampling_schedule,
    timesteps,
)

__all__ = [
    "SAMPLERS",
    "Schedule",
    "autoguided",
    "betas_for",
    "denoise",
    "gaussian_noise",
    "guided",
    "prediction_target",
    "prediction_to_x0_eps",
    "rescale_guidance",
    "rescale_zero_terminal_snr",
    "sample_ddim",
    "sample_to_prediction",
    "sampling_schedule",
    "sigma_interval",
    "sample_dpmpp_2m",
    "timesteps",
    "with_geometry_prediction",
    "with_self_condition",
]
