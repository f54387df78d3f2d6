"""PNG encoding of textures (Pillow)."""

from __future__ import annotations

import io

import numpy as np


def png_bytes(rgb: np.ndarray, compress_level: int = 6) -> bytes:
    """rgb: (H, W, 3) or (H, W, 4) uint8 -> the bytes of a PNG file."""
    from PIL import Image

    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] not in (3, 4):
        raise ValueError(f"texture has shape {rgb.shape} and dtype {rgb.dtype}, want (H, W, 3|4) uint8")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="PNG", compress_level=compress_level)
    return buf.getvalue()
