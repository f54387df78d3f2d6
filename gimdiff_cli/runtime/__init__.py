"""Inference backends behind one small interface: torch (torch_backend.py) and onnxruntime
(onnx_backend.py, no torch). A bundle says which it was made for (its index's "backend").

A backend offers what `gimdiff_cli.generate` needs and nothing else:

| member                               | does                                                     |
|--------------------------------------|----------------------------------------------------------|
| `settings`                           | the bundle index (latents, geometry encoding, defaults)  |
| `scheduler_config`                   | the diffusers scheduler config of the base               |
| `encode_text(prompts)`               | -> context for `pair` (backend arrays)                   |
| `albedo_channels`, `geometry_channels`, `scale_factor` | latent layout and VAE factor  |
| `device`                             | where it runs, in words, for the log                     |
| `initial_noise(shape, seed)`         | -> N(0, I) state from runtime/noise.py: the same per seed on every device and backend |
| `pair(x, t, context, geometry_condition=None)` | -> prediction, same shape as x (B, C_a + C_g, h, w); the condition (B, C_g, h, w) for a self-conditioned pair |
| `self_conditioned`                   | whether the pair reads a geometry condition (models/pair.py) |
| `decode(x)`                          | -> (albedo (B, H, W, 3) uint8, geometry (B, H, W, C + 1) float32 numpy) |
"""

from __future__ import annotations

import os
from pathlib import Path

from gimdiff_cli.errors import InputError


def open_backend(model: str | os.PathLike, backend: str = "auto", device: str = "auto", dtype: str = "auto"):
    """Open the bundle at `model` with the backend it was exported for (or the one asked for)."""
    from gimdiff_cli.bundle_index import read_index

    index = read_index(Path(model))
    made_for = index.get("backend", "torch")
    kind = made_for if backend == "auto" else backend
    if kind != made_for:
        article = "an" if made_for == "onnx" else "a"
        hint = ("export an ONNX bundle from it with `gimdiff export`" if kind == "onnx"
                else "use the torch bundle it was exported from, or --backend auto")
        raise InputError(f"{model}: {article} {made_for} bundle cannot run on the {kind} backend ({hint})")
    if kind == "torch":
        from gimdiff_cli.runtime.torch_backend import TorchBackend

        return TorchBackend.open(Path(model), device=device, dtype=dtype)
    if kind == "onnx":
        from gimdiff_cli.runtime.onnx_backend import OnnxBackend

        return OnnxBackend.open(Path(model), device=device, dtype=dtype)
    raise InputError(f"{model}: backend {kind!r} is not available in this gimdiff")
