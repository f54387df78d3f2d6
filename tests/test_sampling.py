"""Sampling: schedules and timesteps against diffusers, samplers against diffusers' step loops and
against the exact probability-flow ODE of Gaussian data, guidance invariants, numpy == torch.

The toy model is the exact denoiser for data x0 ~ N(MU, S^2 I): with x_t = a x0 + s eps,
E[x0 | x_t] = MU + a S^2 / (a^2 S^2 + s^2) (x_t - a MU) and E[eps | x_t] = s (x_t - a MU) / (a^2 S^2 + s^2).
Its probability-flow ODE maps x_T = z ~ N(0, I) (zero SNR) to x_t = a MU + sqrt(a^2 S^2 + s^2) z.
"""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gimdiff_cli.errors import InputError
from gimdiff_cli.sampling import (
    SAMPLERS,
    Schedule,
    autoguided,
    betas_for,
    gaussian_noise,
    guided,
    prediction_target,
    prediction_to_x0_eps,
    rescale_guidance,
    rescale_zero_terminal_snr,
    sample_ddim,
    sample_dpmpp_2m,
    sigma_interval,
    timesteps,
)

# The zero-terminal-SNR Stable Diffusion schedule of the method notes, section 3.
ZSNR = dict(num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
            rescale_betas_zero_snr=True, timestep_spacing="trailing", prediction_type="v_prediction")
# Stable Diffusion 1.x's own DDIM config: epsilon, leading spacing, ends at t = 0's noise level.
SD15 = dict(num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
            prediction_type="epsilon", timestep_spacing="leading", steps_offset=1, set_alpha_to_one=False)
MU, S = 0.5, 0.8
REPO = Path(__file__).resolve().parents[1]


def gaussian_model(schedule: Schedule, mu: float = MU, s_data: float = S):
    """The exact v- or epsilon-prediction for x0 ~ N(mu, s_data^2 I); numpy or torch, any shape."""
    def model(x, t):
        abar = float(schedule.alphas_cumprod[t])
        a, s = abar**0.5, (1.0 - abar) ** 0.5
        var = a * a * s_data**2 + s * s
        x0 = mu + (a * s_data**2 / var) * (x - a * mu)
        eps = (s / var) * (x - a * mu)
        return a * eps - s * x0 if schedule.prediction_type == "v_prediction" else eps
    return model


def torch_and_diffusers():
    torch = pytest.importorskip("torch")
    ddim = pytest.importorskip("diffusers.schedulers.scheduling_ddim")
    dpm = pytest.importorskip("diffusers.schedulers.scheduling_dpmsolver_multistep")
    return torch, ddim, dpm


# ---------------------------------------------------------------- schedule

def test_zero_terminal_snr_is_exact_and_keeps_the_first_step():
    plain = np.cumprod(1 - betas_for())
    abar = np.cumprod(1 - rescale_zero_terminal_snr(betas_for()))
    assert abar[-1] == 0.0 and plain[-1] > 0
    assert abar[0] == pytest.approx(plain[0], rel=1e-12)  # Algorithm 1 keeps sqrt(abar[0])
    assert np.all(np.diff(abar) < 0)
    sched = Schedule.from_config(ZSNR)
    assert sched.is_zero_snr and not Schedule.from_config(SD15).is_zero_snr
    assert sched.alpha_sigma(999) == (0.0, 1.0)
    a, s = sched.alpha_sigma(0)
    assert a * a + s * s == pytest.approx(1.0, abs=1e-15) and a**2 == pytest.approx(abar[0], abs=1e-15)


def test_schedule_equals_diffusers_definition():
    """diffusers' own functions evaluated in float64 agree to 1e-10. Its DDIMScheduler stores float32
    (an ulp of alpha_bar near 1 is 6e-8, and torch's float32 linspace rounds differently per SIMD
    width), so against the attribute itself the bound is float32 accumulation over 1000 products:
    measured 5.1e-7, asserted 2e-6."""
    torch, ddim, _ = torch_and_diffusers()
    for cfg in (ZSNR, SD15, {**ZSNR, "beta_schedule": "linear", "beta_start": 1e-4, "beta_end": 0.02}):
        ours = Schedule.from_config(cfg).alphas_cumprod
        n, b0, b1 = cfg["num_train_timesteps"], cfg["beta_start"], cfg["beta_end"]
        if cfg["beta_schedule"] == "linear":
            betas = torch.linspace(b0, b1, n, dtype=torch.float64)
        else:
            betas = torch.linspace(b0**0.5, b1**0.5, n, dtype=torch.float64) ** 2
        if cfg.get("rescale_betas_zero_snr"):
            betas = ddim.rescale_zero_terminal_snr(betas)
        np.testing.assert_allclose(ours, torch.cumprod(1 - betas, 0).numpy(), rtol=0, atol=1e-10)
        ref32 = ddim.DDIMScheduler(**cfg).alphas_cumprod.double().numpy()
        np.testing.assert_allclose(ours, ref32, rtol=0, atol=2e-6)
        assert (ours[-1] == 0) == (ref32[-1] == 0)


@pytest.mark.parametrize("spacing", ["trailing", "leading", "linspace"])
def test_timesteps_equal_ddim_scheduler(spacing):
    _, ddim, _ = torch_and_diffusers()
    offset = 1 if spacing == "leading" else 0
    ref = ddim.DDIMScheduler(timestep_spacing=spacing, steps_offset=offset)
    for n in [10, 25, 50, *range(1, 120)]:
        ref.set_timesteps(n)
        ours = timesteps(n, 1000, spacing, offset)
        assert ours.dtype == np.int64
        # diffusers' trailing spacing has n + 1 entries for some n (61, 103, ...), the extra one -1.
        np.testing.assert_array_equal(ours, ref.timesteps.numpy()[:n], err_msg=f"{spacing}, {n} steps")


def test_trailing_timesteps():
    np.testing.assert_array_equal(timesteps(50, 1000)[:3], [999, 979, 959])
    assert timesteps(50, 1000)[-1] == 19 and timesteps(10, 1000)[-1] == 99
    for n in range(1, 1001):  # every count: n distinct descending steps from T-1, none negative
        ts = timesteps(n, 1000)
        assert len(ts) == n and ts[0] == 999 and ts[-1] >= 0 and np.all(np.diff(ts) < 0), n
    with pytest.raises(ValueError):
        timesteps(0, 1000)


def test_from_config_reads_final_step_and_ignores_unknown_keys():
    extra = {"_class_name": "DDIMScheduler", "clip_sample": False, "thresholding": False}
    sched = Schedule.from_config({**ZSNR, **extra})
    assert sched.final_alpha_cumprod == 1.0 and sched.prediction_type == "v_prediction"
    np.testing.assert_array_equal(sched.sampling_timesteps(25), timesteps(25, 1000))
    sd = Schedule.from_config(SD15)
    assert sd.final_alpha_cumprod == sd.alphas_cumprod[0] and sd.sampling_timesteps(50)[0] == 981
    dpm = Schedule.from_config({**ZSNR, "final_sigmas_type": "sigma_min"})
    assert dpm.final_alpha_cumprod == dpm.alphas_cumprod[0]
    for bad in ({"beta_schedule": "cosine"}, {"prediction_type": "sample"}, {"timestep_spacing": "odd"}):
        with pytest.raises(InputError, match="scheduler config"):
            Schedule.from_config({**ZSNR, **bad})
    with pytest.raises(ValueError):
        Schedule(np.array([0.5, 0.9]))  # alpha_bar must not increase
    with pytest.raises(ValueError):
        sched.alphas_cumprod[0] = 0.5  # frozen, array included


def test_prediction_round_trip():
    rng = np.random.default_rng(1)
    x0, eps = rng.standard_normal((2, 3, 4))
    for abar in (0.0, 0.3, 0.999):
        a, s = abar**0.5, (1 - abar) ** 0.5
        for ptype in ("v_prediction", "epsilon"):
            if ptype == "epsilon" and abar == 0.0:
                with pytest.raises(ValueError, match="zero terminal SNR"):
                    prediction_to_x0_eps(eps, s * eps, a, s, ptype)
                continue
            x = a * x0 + s * eps
            got_x0, got_eps = prediction_to_x0_eps(prediction_target(x0, eps, a, s, ptype), x, a, s, ptype)
            np.testing.assert_allclose(got_x0, x0, atol=1e-12)
            np.testing.assert_allclose(got_eps, eps, atol=1e-12)
    v = rng.standard_normal(4)  # at zero SNR x0 = -v, eps = x
    np.testing.assert_array_equal(prediction_to_x0_eps(v, 2 * v, 0.0, 1.0, "v_prediction")[0], -v)


# ---------------------------------------------------------------- samplers against diffusers

def diffusers_loop(scheduler, model, x, n, **step_kwargs):
    scheduler.set_timesteps(n)
    noises = step_kwargs.pop("noises", None)
    for i, t in enumerate(scheduler.timesteps):
        extra = {"variance_noise": noises[i]} if noises is not None else {}
        x = scheduler.step(model(x, int(t)), t, x, **step_kwargs, **extra).prev_sample
    return x, scheduler.timesteps


@pytest.mark.parametrize("n", [10, 25, 50])
def test_ddim_matches_diffusers(n):
    """Against DDIMScheduler.step on float32 torch: identical schedules (ours built from diffusers'
    float32 alpha_bar) and our float64 schedule both agree to float32 rounding of |x| ~ 2.8
    (measured <= 2.4e-6 and <= 2.9e-6); eta = 0.5 with the same noise, <= 1.9e-6. (eta = 1 at a
    zero-SNR first step makes diffusers take the sqrt of a float32 rounding residue below 0 and
    return NaN for 10 and 25 steps; we clamp that term at 0.)"""
    torch, ddim, _ = torch_and_diffusers()
    for cfg in (ZSNR, SD15):
        ref = ddim.DDIMScheduler(**cfg, clip_sample=False)
        ours = Schedule.from_config(cfg)
        same = dataclasses.replace(ours, alphas_cumprod=ref.alphas_cumprod.double().numpy())
        x = torch.randn(2, 6, 8, 8, generator=torch.Generator().manual_seed(n))
        want, ts = diffusers_loop(ref, gaussian_model(ours), x, n)
        np.testing.assert_array_equal(ts.numpy(), ours.sampling_timesteps(n))
        for sched in (same, ours):
            got = sample_ddim(gaussian_model(ours), x, sched, ts)
            assert got.dtype == torch.float32
            torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
        noises = [torch.randn(x.shape, generator=torch.Generator().manual_seed(100 + i)) for i in range(n)]
        want, _ = diffusers_loop(ref, gaussian_model(ours), x, n, eta=0.5, noises=noises)
        it = iter(noises)
        got = sample_ddim(gaussian_model(ours), x, same, ts, eta=0.5, noise=lambda _: next(it))
        torch.testing.assert_close(got, want, rtol=0, atol=1e-5)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # diffusers' own np.array(tensor) call
@pytest.mark.parametrize("n", [10, 25, 50])
def test_dpmpp_2m_matches_diffusers(n):
    """Against DPMSolverMultistepScheduler(dpmsolver++, order 2, final_sigmas_type="zero").

    diffusers clamps the zero-SNR alpha_bar[T-1] to 2**-24, so its first step sees alpha = 2**-12
    and its second step gets a small 2M correction; ours takes the exact limit (first order there).
    With diffusers' clamped alpha_bar as our schedule the two agree to float32 rounding (measured
    <= 1.7e-6); with the true zero-SNR schedule they differ by the clamp alone (measured 6.3e-4,
    1.7e-4, 1.1e-4 at 10, 25, 50 steps; both are equally far from the exact ODE solution). A
    non-zero-SNR epsilon model has no clamp and agrees to <= 2.4e-6."""
    torch, _, dpm = torch_and_diffusers()
    for cfg, clamped in ((ZSNR, True), ({**SD15, "timestep_spacing": "trailing", "steps_offset": 0}, False)):
        kw = {k: v for k, v in cfg.items() if k != "set_alpha_to_one"} | {"final_sigmas_type": "zero"}
        ref = dpm.DPMSolverMultistepScheduler(**kw, algorithm_type="dpmsolver++", solver_order=2)
        ours = Schedule.from_config(kw)
        assert ours.final_alpha_cumprod == 1.0
        same = dataclasses.replace(ours, alphas_cumprod=ref.alphas_cumprod.double().numpy())
        x = torch.randn(2, 6, 8, 8, generator=torch.Generator().manual_seed(n))
        want, ts = diffusers_loop(ref, gaussian_model(ours), x, n)
        np.testing.assert_array_equal(ts.numpy(), timesteps(n, 1000, "trailing"))
        got = sample_dpmpp_2m(gaussian_model(ours), x, same, ts)
        torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
        got = sample_dpmpp_2m(gaussian_model(ours), x, ours, ts)
        diff = (got - want).abs().max().item()
        assert (1e-5 < diff < 2e-3) if clamped else diff < 1e-5, diff
    # Ending at t = 0's noise level instead ("sigma_min"): 2M up to the end, except that runs under
    # 15 steps take the last step first order (diffusers' lower_order_final).
    kw = {**SD15, "timestep_spacing": "trailing", "steps_offset": 0, "final_sigmas_type": "sigma_min"}
    del kw["set_alpha_to_one"]
    ref = dpm.DPMSolverMultistepScheduler(**kw, algorithm_type="dpmsolver++", solver_order=2)
    ours = Schedule.from_config(kw)
    assert ours.final_alpha_cumprod == ours.alphas_cumprod[0]
    x = torch.randn(2, 6, 8, 8, generator=torch.Generator().manual_seed(n))
    want, ts = diffusers_loop(ref, gaussian_model(ours), x, n)
    torch.testing.assert_close(sample_dpmpp_2m(gaussian_model(ours), x, ours, ts), want, rtol=0, atol=1e-5)


# ---------------------------------------------------------------- samplers on their own

@pytest.mark.parametrize("name", sorted(SAMPLERS))
def test_numpy_and_torch_give_identical_samples(name):
    torch = pytest.importorskip("torch")
    sched = Schedule.from_config(ZSNR)
    x = np.random.default_rng(2).standard_normal((2, 6, 8, 8)).astype(np.float32)
    kwargs = {}
    if name == "ddim":  # ancestral noise from one numpy stream, handed to both as their array type
        draws = np.random.default_rng(3).standard_normal((25, *x.shape)).astype(np.float32)
        kwargs = {"eta": 1.0}
    outs = []
    for to in (np.asarray, torch.from_numpy):
        if kwargs:
            it = iter(draws)
            kwargs["noise"] = lambda _, it=it, to=to: to(next(it))
        sampler = SAMPLERS[name]
        outs.append(sampler(gaussian_model(sched), to(x.copy()), sched, sched.sampling_timesteps(25), **kwargs))
    assert outs[0].dtype == np.float32 and np.all(np.isfinite(outs[0]))
    np.testing.assert_array_equal(outs[0], outs[1].numpy())


def test_samplers_follow_the_probability_flow_ode_of_gaussian_data():
    """From z ~ N(0, I) at zero SNR, deterministic sampling must reach N(MU, S^2).

    Measured std error (relative) at 10 / 25 / 50 steps: DDIM -16.3% / -7.3% / -4.0%, DPM++ -9.1% /
    -2.7% / -1.2%; means within 0.0024 of MU. Both end first order because the last step (to
    alpha_bar = 1) is one Euler step onto E[x0 | x], which shrinks the spread by ~sigma^2 there;
    before it, DPM++'s state is 9-16x closer to the exact ODE solution than DDIM's (max error
    0.017 vs 0.29 at 10 steps, 0.014 vs 0.15 at 25, 0.0088 vs 0.083 at 50).
    """
    sched = Schedule.from_config(ZSNR)
    z = np.random.default_rng(4).standard_normal((32, 8, 16, 16))
    std_err, ode_err = {}, {}
    for name in ("ddim", "dpmpp_2m"):
        for n in (10, 25, 50):
            last = {}
            out = SAMPLERS[name](gaussian_model(sched), z, sched, sched.sampling_timesteps(n),
                                 callback=lambda i, t, x, x0: last.update(t=t, x=x, x0=x0))
            np.testing.assert_array_equal(out, last["x0"])  # final alpha_bar = 1: the last x0
            a, s = sched.alpha_sigma(last["t"])
            ode_err[name, n] = np.abs(last["x"] - (a * MU + (a * a * S * S + s * s) ** 0.5 * z)).max()
            std_err[name, n] = abs(out.std() / (S * z.std()) - 1)
            assert out.mean() == pytest.approx(MU, abs=0.005)
    assert std_err["dpmpp_2m", 25] < 0.04 and std_err["ddim", 25] < 0.10
    for name in ("ddim", "dpmpp_2m"):
        assert std_err[name, 10] > std_err[name, 25] > std_err[name, 50]
    for n in (10, 25, 50):
        assert std_err["dpmpp_2m", n] < std_err["ddim", n]
        assert ode_err["dpmpp_2m", n] < ode_err["ddim", n] / 4


def test_ancestral_ddim_samples_the_data_distribution():
    """eta = 1 (DDPM-like) with the exact denoiser also reaches N(MU, S^2): a different path, same
    end (measured at 100 steps: mean 0.5024, std -4.1%, the same last-step shrinkage as above)."""
    sched = Schedule.from_config(ZSNR)
    z = np.random.default_rng(5).standard_normal((32, 8, 16, 16))
    out = sample_ddim(gaussian_model(sched), z, sched, sched.sampling_timesteps(100), eta=1.0,
                      noise=gaussian_noise(np.random.default_rng(6)))
    assert np.all(np.isfinite(out))
    assert out.mean() == pytest.approx(MU, abs=0.01) and out.std() == pytest.approx(S, rel=0.06)


def test_callback_and_bad_arguments():
    sched = Schedule.from_config(ZSNR)
    ts = sched.sampling_timesteps(5)
    seen = []
    sample_dpmpp_2m(gaussian_model(sched), np.zeros((1, 2, 2, 2)), sched, ts,
                    callback=lambda i, t, x, x0: seen.append((i, t, x.shape, x0.shape)))
    assert seen == [(i, int(t), (1, 2, 2, 2), (1, 2, 2, 2)) for i, t in enumerate(ts)]
    x = np.zeros((1, 2, 2, 2))
    with pytest.raises(ValueError, match="noise"):
        sample_ddim(gaussian_model(sched), x, sched, ts, eta=1.0)
    with pytest.raises(ValueError, match="descending"):
        sample_ddim(gaussian_model(sched), x, sched, ts[::-1])
    with pytest.raises(ValueError, match="zero terminal SNR"):  # epsilon has no x0 at alpha = 0
        sample_ddim(lambda x, t: x, x, dataclasses.replace(sched, prediction_type="epsilon"), ts)


def test_gaussian_noise_follows_the_generator():
    x = np.zeros((3, 4), np.float32)
    a, b = gaussian_noise(np.random.default_rng(7))(x), gaussian_noise(np.random.default_rng(7))(x)
    assert a.dtype == np.float32 and a.shape == x.shape
    np.testing.assert_array_equal(a, b)
    torch = pytest.importorskip("torch")
    g = gaussian_noise(torch.Generator().manual_seed(7))
    t = g(torch.zeros(3, 4, dtype=torch.float64))
    assert t.dtype == torch.float64 and not torch.equal(t, g(t))


def test_importing_sampling_and_sampling_numpy_do_not_import_torch():
    code = ("import sys, numpy as np; from gimdiff_cli.sampling import *; "
            f"s = Schedule.from_config({ZSNR!r}); "
            "m = guided(lambda x, t, c: x * c, uncond_cond=(np.zeros((1, 1, 1, 1)), np.ones((1, 1, 1, 1))), "
            "scale=3.0, split=1); "
            "[f(m, np.ones((1, 2, 2, 2)), s, s.sampling_timesteps(3)) for f in SAMPLERS.values()]; "
            "assert 'torch' not in sys.modules, 'torch was imported'")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, env=env)


# ---------------------------------------------------------------- guidance

def recording_pair(calls: list):
    """A toy pair model whose prediction depends on the context: pred = x * ctx + t / 1000, with a
    per-channel ctx of shape (B, C, 1, 1), so uncond and cond differ per channel."""
    def model(x, t, ctx):
        calls.append((tuple(x.shape), tuple(ctx.shape)))
        return x * ctx + t / 1000
    return model


def pair_inputs(b=3, c=6):
    rng = np.random.default_rng(8)
    x = rng.standard_normal((b, c, 5, 7)).astype(np.float32)
    uncond = rng.uniform(0.5, 1.5, (b, c, 1, 1)).astype(np.float32)
    cond = rng.uniform(0.5, 1.5, (b, c, 1, 1)).astype(np.float32)
    return x, uncond, cond


def test_guidance_scale_one_is_the_cond_prediction_on_batch_b():
    x, uncond, cond = pair_inputs()
    calls = []
    out = guided(recording_pair(calls), uncond_cond=(uncond, cond), scale=1.0, split=4)(x, 500)
    np.testing.assert_array_equal(out, x * cond + 0.5)
    assert calls == [(x.shape, cond.shape)]  # batch B, not 2B


def test_guidance_runs_one_doubled_batch_and_guides_each_stream():
    x, uncond, cond = pair_inputs()
    calls = []
    m = guided(recording_pair(calls), uncond_cond=(uncond, cond), scale=5.0, rescale=0.0, split=4)
    out = m(x, 500)
    assert calls == [((6, *x.shape[1:]), (6, *cond.shape[1:]))]
    u, c = x * uncond + 0.5, x * cond + 0.5
    np.testing.assert_allclose(out, u + 5.0 * (c - u), rtol=1e-6, atol=1e-6)  # phi = 0: plain CFG
    # A separate geometry scale changes the geometry channels [4:] only.
    other = guided(recording_pair([]), uncond_cond=(uncond, cond), scale=5.0, geometry_scale=2.0,
                   rescale=0.7, split=4)(x, 500)
    same = guided(recording_pair([]), uncond_cond=(uncond, cond), scale=5.0, rescale=0.7, split=4)(x, 500)
    np.testing.assert_array_equal(other[:, :4], same[:, :4])
    assert np.abs(other[:, 4:] - same[:, 4:]).min() > 0
    # geometry_scale 1 with albedo guided: the geometry stream is exactly the cond prediction.
    only = guided(recording_pair([]), uncond_cond=(uncond, cond), scale=5.0, geometry_scale=1.0,
                  split=4)(x, 500)
    np.testing.assert_array_equal(only[:, 4:], c[:, 4:])


def test_autoguidance_extrapolates_from_the_bad_model_on_its_channels_only():
    x, _, cond = pair_inputs()
    good_calls, bad_calls = [], []
    good, bad = recording_pair(good_calls), (lambda x, t, ctx: bad_calls.append(1) or 0.5 * x * ctx)
    g, b = x * cond + 0.5, 0.5 * x * cond
    out = autoguided(good, bad, scale=3.0, channels=slice(4, None))(x, 500, cond)
    np.testing.assert_array_equal(out[:, :4], g[:, :4])  # the albedo channels: good's prediction
    np.testing.assert_allclose(out[:, 4:], b[:, 4:] + 3.0 * (g[:, 4:] - b[:, 4:]), rtol=1e-6)
    both = autoguided(good, bad, scale=3.0, channels=slice(0, None))(x, 500, cond)
    np.testing.assert_allclose(both, b + 3.0 * (g - b), rtol=1e-6)
    middle = autoguided(good, bad, scale=3.0, channels=slice(1, 3))(x, 500, cond)
    np.testing.assert_array_equal(middle[:, [0, 3, 4, 5]], g[:, [0, 3, 4, 5]])
    bad_calls.clear()
    np.testing.assert_array_equal(autoguided(good, bad, scale=1.0, channels=slice(4, None))(x, 500, cond), g)
    assert bad_calls == [], "scale 1 is good's prediction, without a call to the bad model"
    # Classifier-free guidance composes on top: both halves of its doubled batch are autoguided.
    uncond = cond[::-1].copy()
    cfg = guided(autoguided(good, bad, scale=3.0, channels=slice(4, None)), uncond_cond=(uncond, cond), scale=2.0,
                 rescale=0.0, split=4)(x, 500)
    u_ag = autoguided(good, bad, scale=3.0, channels=slice(4, None))(x, 500, uncond)
    c_ag = autoguided(good, bad, scale=3.0, channels=slice(4, None))(x, 500, cond)
    np.testing.assert_allclose(cfg, u_ag + 2.0 * (c_ag - u_ag), rtol=1e-5, atol=1e-5)


def test_guidance_interval_guides_inside_it_and_runs_the_cond_half_alone_outside():
    sched = Schedule.from_config(ZSNR)
    x, uncond, cond = pair_inputs()
    ratio = {t: sched.alpha_sigma(t)[1] / sched.alpha_sigma(t)[0] if t < 999 else np.inf for t in (999, 500, 20)}
    low, high = ratio[20] * 1.01, ratio[500] * 1.01  # (low, high] holds t = 500 only
    guide_at = sigma_interval(sched.alpha_sigma, low, high)
    assert [guide_at(t) for t in (999, 500, 20)] == [False, True, False]
    assert sigma_interval(sched.alpha_sigma, 0.0, math.inf)(999) and sigma_interval(sched.alpha_sigma, 0.0, math.inf)(0)
    calls = []
    m = guided(recording_pair(calls), uncond_cond=(uncond, cond), scale=5.0, rescale=0.0, split=4,
               guide_at=guide_at)
    everywhere = guided(recording_pair([]), uncond_cond=(uncond, cond), scale=5.0, rescale=0.0, split=4)
    np.testing.assert_array_equal(m(x, 500), everywhere(x, 500))
    for t in (999, 20):
        np.testing.assert_array_equal(m(x, t), x * cond + t / 1000)  # the cond prediction ...
    assert [c[0][0] for c in calls] == [6, 3, 3]  # ... from B rows, not 2B
    for bad in ((1.0, 1.0), (-1.0, 2.0)):
        with pytest.raises(ValueError, match="guidance interval"):
            sigma_interval(sched.alpha_sigma, *bad)


def test_guidance_rescale_one_gives_the_cond_std_per_sample_and_stream():
    x, uncond, cond = pair_inputs()
    out = guided(recording_pair([]), uncond_cond=(uncond, cond), scale=7.5, rescale=1.0, split=4)(x, 500)
    c = x * cond + 0.5
    for ch in (slice(0, 4), slice(4, 6)):
        np.testing.assert_allclose(out[:, ch].std(axis=(1, 2, 3)), c[:, ch].std(axis=(1, 2, 3)), rtol=1e-5)
    whole = guided(recording_pair([]), uncond_cond=(uncond, cond), scale=7.5, rescale=1.0, split=6)(x, 500)
    assert not np.allclose(whole[:, :4], out[:, :4])  # one stream vs two: different factors


def test_guidance_rescale_matches_diffusers_formula():
    """diffusers' rescale_noise_cfg, written out (its torch std is unbiased; the ratio is not)."""
    torch = pytest.importorskip("torch")
    g, c = (torch.randn(3, 4, 6, 6, generator=torch.Generator().manual_seed(s)) for s in (9, 10))
    dims = [1, 2, 3]
    rescaled = g * (c.std(dim=dims, keepdim=True) / g.std(dim=dims, keepdim=True))
    want = 0.7 * rescaled + 0.3 * g
    torch.testing.assert_close(rescale_guidance(g, c, 0.7), want, rtol=1e-6, atol=1e-6)
    got = rescale_guidance(g.numpy(), c.numpy(), 0.7)
    np.testing.assert_allclose(got, want.numpy(), rtol=1e-5, atol=1e-6)
    flat = torch.full_like(g, 2.0)  # zero guided std: left unchanged rather than divided by 0
    torch.testing.assert_close(rescale_guidance(flat, c, 0.7), flat)


def test_guidance_on_torch_matches_numpy_and_structured_contexts():
    torch = pytest.importorskip("torch")
    x, uncond, cond = pair_inputs()
    want = guided(recording_pair([]), uncond_cond=(uncond, cond), scale=4.0, geometry_scale=2.0,
                  split=4)(x, 250)
    t = torch.from_numpy
    got = guided(recording_pair([]), uncond_cond=(t(uncond), t(cond)), scale=4.0, geometry_scale=2.0,
                 split=4)(t(x), 250)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-6)
    # Contexts as dicts / tuples are concatenated leaf by leaf; None leaves stay None.
    seen = []
    def model(x2, t, ctx):
        seen.append((ctx["text"].shape, ctx["extra"][0].shape, ctx["extra"][1]))
        return x2 * ctx["text"]
    both = ({"text": t(uncond), "extra": (t(uncond), None)}, {"text": t(cond), "extra": (t(cond), None)})
    guided(model, uncond_cond=both, scale=3.0, split=4)(t(x), 1)
    assert seen == [((6, 6, 1, 1), (6, 6, 1, 1), None)]


def test_guided_model_drives_a_sampler():
    sched = Schedule.from_config(ZSNR)
    x, uncond, cond = pair_inputs()
    m = guided(lambda x, t, ctx: gaussian_model(sched)(x, t) * ctx, uncond_cond=(uncond, cond),
               scale=3.0, split=4)
    out = sample_dpmpp_2m(m, x, sched, sched.sampling_timesteps(8))
    assert out.shape == x.shape and out.dtype == np.float32 and np.all(np.isfinite(out))


def test_sampling_schedule_ends_clean_and_starts_zero_snr_at_pure_noise():
    """What generate samples with (issue 16): a DDIM-family config that ends at alpha_bar[0]
    (SD 2.1's set_alpha_to_one: false) leaves sigma ~0.03 of noise in the result; the sampling
    schedule ends on the clean prediction instead, and a zero-SNR v-prediction base whose config
    says "leading" (SD 2.1's own, steps_offset 1) samples from T - 1 with trailing spacing."""
    from gimdiff_cli.sampling import sampling_schedule

    sd21 = {**ZSNR, "timestep_spacing": "leading", "steps_offset": 1, "set_alpha_to_one": False}
    raw = Schedule.from_config(sd21)
    assert raw.sampling_timesteps(25)[0] == 961 and raw.final_alpha_cumprod < 1
    sched, notes = sampling_schedule(sd21)
    assert sched.sampling_timesteps(25)[0] == 999 and sched.final_alpha_cumprod == 1.0
    assert len(notes) == 2 and "clean prediction" in notes[0] and "trailing" in notes[1]
    np.testing.assert_array_equal(sched.alphas_cumprod, raw.alphas_cumprod)
    # The residual noise is gone: a model that knows x0 ends exactly on it.
    x0 = np.full((1, 2, 4, 4), 0.3)
    def know_x0(x, t):
        a, s = sched.alpha_sigma(t)
        return a * (x - a * x0) / s - s * x0  # v of x at level t for this x0
    x = np.random.default_rng(0).standard_normal(x0.shape)
    ts = sched.sampling_timesteps(25)
    np.testing.assert_allclose(sample_dpmpp_2m(know_x0, x, sched, ts), x0, atol=1e-9)
    left = sample_dpmpp_2m(know_x0, x, dataclasses.replace(sched, final_alpha_cumprod=raw.final_alpha_cumprod), ts)
    assert np.abs(left - x0).max() > 1e-2, "ending at alpha_bar[0] leaves noise"
    # An SD 1.5 config (epsilon, not zero SNR) keeps its spacing; it too ends clean.
    sd, notes = sampling_schedule(SD15)
    assert sd.timestep_spacing == "leading" and sd.steps_offset == 1 and sd.final_alpha_cumprod == 1.0
    assert len(notes) == 1
    assert sampling_schedule(ZSNR)[1] == []
