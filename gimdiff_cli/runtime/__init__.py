"""Inference backends behind one small interface (torch now; onnxruntime with issue 6).

A backend offers what `gimdiff_cli.generate` needs and nothing else:

| member                               | does                                                     |
|--------------------------------------|----------------------------------------------------------|
| `settings`                           | the bundle index (latents, geometry encoding, defaults)  |
| `scheduler_config`                   | the diffusers scheduler config of the base               |
| `encode_text(prompts)`               | -> context for `pair` (backend arrays)                   |
| `initial_noise(shape, seed)`         | -> N(0, I) state, reproducible per seed on any device    |
| `pair(x, t, context)`                | -> prediction, same shape as x (B, C_a + C_g, h, w)      |
| `decode(x)`                          | -> (albedo (B, H, W, 3) uint8, geometry (B, H, W, C + 1) float32 numpy) |
"""

from __future__ import annotations

import os
from pathlib import Path

from gimdiff_cli.errors import InputError


def open_backend(model: str | os.PathLike, backend: str = "auto", device: str = "auto", dtype: str = "auto"):
    """Open the bundle at `model` with the backend it was exported for (or the one asked for)."""
    from gimdiff_cli.models.bundle import read_index

    index = read_index(Path(model))
    kind = index.get("backend", "torch") if backend == "auto" else backend
    if kind != index.get("backend", "torch"):
        raise InputError(f"{model}: a {index.get('backend', 'torch')} bundle cannot run on the {kind} backend")
    if kind == "torch":
        from gimdiff_cli.runtime.torch_backend import TorchBackend

        return TorchBackend.open(Path(model), device=device, dtype=dtype)
    raise InputError(f"{model}: backend {kind!r} is not available in this gimdiff")
