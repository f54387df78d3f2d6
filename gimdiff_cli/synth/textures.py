"""Procedural base-colour textures drawn in numpy, whole images at a time.

A pattern is a function of the texel's position in *surface* units: layout.py makes every island
of a part equal-area with one scale (UV units per unit length), so x = u / scale and y = v / scale
are lengths on the object and a frequency in cycles per unit length (of the normalised object)
means the same on every part. Patterns keep their main colour dominant: stripes and spots cover
at most about a third of the texels, and the shaded patterns (checks, wood, planks, mottled)
multiply the main colour by factors in [0.75, 1.1], which keep its hue and its name
(palette.classify).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gimdiff_cli.synth.palette import shade

PATTERNS = ("solid", "stripes", "spots", "checks", "wood", "planks", "bricks", "mottled")
# Cycles per unit length of the normalised object (about ten stripes over an object's height).
FREQUENCIES: dict[str, tuple[float, float]] = {
    "solid": (1.0, 1.0), "stripes": (4.0, 8.0), "spots": (5.0, 9.0), "checks": (5.0, 9.0),
    "wood": (14.0, 26.0), "planks": (9.0, 14.0), "bricks": (9.0, 14.0), "mottled": (4.0, 8.0),
}


@dataclass(frozen=True)
class Paint:
    """A part's look: `pattern` over `base` (sRGB); `second` is the stripes', spots' or mortar's
    colour; `frequency` in cycles per unit length; `axis` is the texture axis the pattern's lines
    run along (0: along u, so a lathe's stripes are rings; 1: along v, a leg's wood grain)."""

    pattern: str
    base: tuple[int, int, int]
    second: tuple[int, int, int] | None = None
    frequency: float = 6.0
    axis: int = 0


def draw(paint: Paint, size: int, scale: float, rng: np.random.Generator,
         dots: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The (size, size, 3) uint8 texture of `paint`; row 0 is v = 1 (the image's top).

    scale: UV units per unit length (from layout.pack_islands). dots: optional (uv (D, 2),
    radius (D,) in UV units, rgb (D, 3)) discs painted on top (eyes, buttons).
    """
    if paint.pattern not in PATTERNS:
        raise ValueError(f"unknown pattern {paint.pattern!r} (known: {', '.join(PATTERNS)})")
    c = (np.arange(size) + 0.5) / size
    u, v = np.meshgrid(c, 1.0 - c)
    x, y = u / scale, v / scale
    along, across = (y, x) if paint.axis == 1 else (x, y)
    f = paint.frequency
    factor = np.ones_like(x)
    mask = np.zeros(x.shape, bool)  # texels that take the second colour
    if paint.pattern == "stripes":
        mask = (across * f + rng.random()) % 1.0 < rng.uniform(0.22, 0.32)
    elif paint.pattern == "spots":
        mask = _spots(x * f, y * f, rng)
    elif paint.pattern == "checks":
        odd = (np.floor(x * f) + np.floor(y * f)) % 2 == 1
        factor = np.where(odd, 1.6 if max(paint.base) < 80 else 0.8, 1.0)  # black checks lighten instead
    elif paint.pattern == "wood":
        factor = _grain(across * f, along, rng)
    elif paint.pattern == "planks":
        board = np.floor(across * f)
        tone = 0.94 + 0.08 * rng.random(int(board.max()) + 2)[board.astype(int)]
        seam = (across * f) % 1.0 < 0.05
        factor = np.where(seam, 0.76, tone * _grain(across * f * 3.0, along, rng))
    elif paint.pattern == "bricks":
        row = np.floor(y * f)
        col = np.floor(x * f / 2.0 + 0.5 * (row % 2))
        mask = ((y * f) % 1.0 < 0.12) | ((x * f / 2.0 + 0.5 * (row % 2)) % 1.0 < 0.06)
        table = 0.88 + 0.16 * rng.random((int(row.max()) + 2, int(col.max()) + 2))
        factor = table[row.astype(int), col.astype(int)]
    elif paint.pattern == "mottled":
        factor = np.clip(1.0 + 0.09 * _waves(x * f, y * f, rng, 5), 0.86, 1.08)
    image = shade(paint.base, factor)
    if mask.any():
        image[mask] = paint.second if paint.second is not None else shade(paint.base, 0.8)
    if dots is not None and len(dots[0]):
        centres, radius, rgb = dots
        d2 = (u[..., None] - centres[:, 0]) ** 2 + (v[..., None] - centres[:, 1]) ** 2  # (size, size, D)
        inside = d2 < np.asarray(radius) ** 2
        hit = inside.any(axis=-1)
        image[hit] = np.asarray(rgb, np.float64)[inside.argmax(axis=-1)[hit]]
    return np.round(image).astype(np.uint8)


def _spots(x: np.ndarray, y: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Polka dots on a jittered grid of unit cells (x, y in cells): one disc per cell, most cells
    filled, each disc inside its cell so no neighbour needs checking; covers at most ~28 %."""
    i, j = np.floor(x).astype(int), np.floor(y).astype(int)
    shape = (int(i.max()) + 1, int(j.max()) + 1)
    radius = rng.uniform(0.17, 0.3, shape)
    cx = radius + (1.0 - 2.0 * radius) * rng.random(shape)
    cy = radius + (1.0 - 2.0 * radius) * rng.random(shape)
    present = rng.random(shape) < 0.85
    d2 = (x - i - cx[i, j]) ** 2 + (y - j - cy[i, j]) ** 2
    return present[i, j] & (d2 < radius[i, j] ** 2)


def _grain(t: np.ndarray, along: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Wood grain: growth lines across `t` (cycles), wavering along `along`; factors in
    [0.84, 1.0] (stronger contrast turns light colours grey to the eye)."""
    w = t + 0.6 * _waves(along * 3.0, t * 0.2, rng, 3)
    phase = w % 1.0
    return np.where(phase < 0.12, 0.84, 0.93 + 0.07 * np.sin(2.0 * np.pi * w))


def _waves(x: np.ndarray, y: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    """Smooth noise in about [-1, 1]: n plane waves of random direction, frequency and phase."""
    angle = rng.uniform(0.0, np.pi, n)
    freq = rng.uniform(0.5, 2.0, n)
    phase = rng.uniform(0.0, 2.0 * np.pi, n)
    kx, ky = (np.cos(angle) * freq)[:, None, None], (np.sin(angle) * freq)[:, None, None]
    return np.sin(2.0 * np.pi * (kx * x + ky * y) + phase[:, None, None]).sum(axis=0) / np.sqrt(n)
