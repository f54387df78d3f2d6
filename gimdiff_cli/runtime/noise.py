"""The initial noise of a generation, shared by every backend: numpy only, the same on any machine.

torch's seeded `torch.randn` cannot be reproduced without torch, so both backends draw the start
state here (PCG64 through `np.random.default_rng`, float64 draws cast to float32) and move it to
their device: the same seed gives the same start on torch (CPU, CUDA, MPS) and on onnxruntime,
so their results differ only by the networks' arithmetic.
"""

from __future__ import annotations

import numpy as np

SEED_MODULUS = 2**64  # numpy seeds are non-negative: a negative seed is taken modulo 2**64


def initial_noise(shape: tuple[int, ...], seed: int) -> np.ndarray:
    """N(0, I) float32 array of `shape` from `seed` (any Python int; negative ones wrap mod 2**64)."""
    rng = np.random.default_rng(int(seed) % SEED_MODULUS)
    return rng.standard_normal(tuple(int(s) for s in shape), dtype=np.float64).astype(np.float32)
