"""The torch backend: a torch bundle (models/bundle.py) on CPU, CUDA or MPS."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from gimdiff_cli.errors import InputError

DTYPES = {"float32": torch.float32, "fp32": torch.float32, "float16": torch.float16, "fp16": torch.float16,
          "bfloat16": torch.bfloat16, "bf16": torch.bfloat16}


def pick_device(device: str) -> str:
    if device == "auto":
        if torch.cuda.is_available():
            return "cuda"
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return "mps"
        return "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: no CUDA device is available")
    if device == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise InputError("--device mps: no MPS device is available")
    return device


def pick_dtype(dtype: str, device: str) -> torch.dtype:
    if dtype == "auto":  # half precision where it is fast; CPU stays in float32 (bf16 was slower here)
        return torch.bfloat16 if device == "cuda" else torch.float32
    if dtype not in DTYPES:
        raise InputError(f"--dtype {dtype}: want one of auto, {', '.join(sorted(DTYPES))}")
    return DTYPES[dtype]


class TorchBackend:
    def __init__(self, bundle, device: str, dtype: torch.dtype) -> None:
        self.bundle = bundle
        self.device, self.dtype = device, dtype
        self.settings = bundle.index
        self.scheduler_config = bundle.scheduler_config
        latents = self.settings["latents"]
        self.albedo_channels = int(latents["albedo_channels"])
        self.geometry_channels = int(latents["geometry_channels"])
        self.scale_factor = int(latents["vae_scale_factor"])
        # whether `pair` takes a geometry condition (a self-conditioned pair, models/pair.py)
        self.self_conditioned = bool(bundle.pair.geometry_self_condition)

    @classmethod
    def open(cls, path: Path, device: str = "auto", dtype: str = "auto") -> "TorchBackend":
        from gimdiff_cli.models.bundle import load_bundle

        dev = pick_device(device)
        dt = pick_dtype(dtype, dev)
        return cls(load_bundle(path, device=dev, dtype=dt), dev, dt)  # (its geometry VAE stays float32)

    @torch.no_grad()
    def encode_text(self, prompts: list[str]) -> torch.Tensor:
        return self.bundle.text.encode(prompts).to(self.dtype)

    def initial_noise(self, shape: tuple[int, ...], seed: int) -> torch.Tensor:
        # Drawn by numpy (runtime/noise.py), so a seed gives the same start on every device and on
        # the ONNX backend, which has no torch to draw with.
        from gimdiff_cli.runtime.noise import initial_noise

        # The sampler state stays float32 whatever the UNets run in: only their inputs are cast.
        return torch.from_numpy(initial_noise(shape, seed)).to(self.device, torch.float32)

    def attach_style(self, ip_adapter: Path, style_image: Path, scale: float = 1.0,
                     image_encoder: Path | None = None) -> torch.Tensor:
        """Attach an IP-Adapter to the base and embed the style image -> (1, 1, D) embeddings."""
        from gimdiff_cli.models.ip_adapter import ImageEncoder, find_image_encoder, read_ip_adapter
        from gimdiff_cli.models.pair import attach_ip_adapter

        state = read_ip_adapter(ip_adapter)
        encoder = ImageEncoder(find_image_encoder(ip_adapter, image_encoder), self.device, self.dtype)
        try:
            attach_ip_adapter(self.bundle.pair, state, scale=scale)
        except (ValueError, RuntimeError, KeyError) as e:
            raise InputError(f"{ip_adapter}: does not fit this model's base UNet ({e})") from None
        self.bundle.pair.to(device=self.device, dtype=self.dtype)
        return encoder.embed(style_image).to(self.dtype)

    @torch.no_grad()
    def pair(self, x: torch.Tensor, t: int, context, geometry_condition: torch.Tensor | None = None) -> torch.Tensor:
        """x: the float32 sampler state; the UNets see it in the backend's dtype, and their
        predictions come back as float32, so the sampler's arithmetic never rounds to bf16.
        context: text embeddings (B, L, D), or (text, image_embeds) with an IP-Adapter attached.
        geometry_condition: a self-conditioned pair's previous geometry prediction (None: zeros)."""
        xm = x.to(self.dtype)
        a, g = xm[:, : self.albedo_channels], xm[:, self.albedo_channels:]
        timestep = torch.full((x.shape[0],), int(t), device=self.device, dtype=torch.long)
        extra = {} if geometry_condition is None else {"geometry_condition": geometry_condition.to(self.dtype)}
        if isinstance(context, tuple):
            text, image = context
            pa, pg = self.bundle.pair(a, g, timestep, text, added_cond_kwargs={"image_embeds": [image]}, **extra)
        else:
            pa, pg = self.bundle.pair(a, g, timestep, context, **extra)
        return torch.cat([pa, pg], dim=1).float()

    @torch.no_grad()
    def decode(self, x: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        a, g = x[:, : self.albedo_channels], x[:, self.albedo_channels:]
        out = []
        for vae, latent in ((self.bundle.albedo_vae, a), (self.bundle.geometry_vae, g)):
            scale = float(vae.config.scaling_factor)
            shift = vae.config.get("shift_factor", None) or 0.0
            dtype = next(vae.parameters(), latent).dtype  # the geometry VAE (or patch codec) is float32
            image = vae.decode((latent.float() / scale + shift).to(dtype)).sample
            out.append(image.float().permute(0, 2, 3, 1).cpu().numpy())
        albedo = np.clip((out[0] + 1.0) * 127.5 + 0.5, 0, 255).astype(np.uint8)
        return albedo, out[1].astype(np.float32)
