"""Named colours, their synonyms, fixed finishes, and a hue-based colour classifier.

Colours are sRGB uint8 triples. `classify` names a colour the way an evaluation that reads the
dominant albedo hue would: near-black first, then achromatic ones by value (white, grey, black),
then hue bins, with brown the dark end of the orange/red hues. Multiplying a colour by a shade in
[0.75, 1.1] never changes its hue, and the value thresholds are set so that it never changes its
name either (tests/test_synth.py checks every colour), so patterns may shade the main colour freely
within that range.
"""

from __future__ import annotations

import numpy as np

# name -> sRGB. The order is part of the seed contract: an object's colour is drawn by index.
COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (200, 32, 36),
    "blue": (36, 78, 200),
    "green": (42, 150, 58),
    "yellow": (240, 205, 40),
    "white": (238, 238, 232),
    "black": (30, 30, 32),
    "brown": (122, 76, 40),
    "grey": (128, 128, 130),
    "orange": (240, 126, 28),
    "pink": (238, 132, 176),
    "purple": (126, 52, 166),
}
COLOUR_NAMES = tuple(COLOURS)

# Synonyms used now and then in captions; the plain name stays the most common word.
SYNONYMS: dict[str, tuple[str, ...]] = {
    "red": ("crimson", "scarlet"),
    "blue": ("cobalt", "azure"),
    "green": ("emerald", "leaf-green"),
    "yellow": ("golden", "lemon-yellow"),
    "white": ("snow-white", "ivory"),
    "black": ("jet-black", "ebony"),
    "brown": ("chocolate", "tan"),
    "grey": ("gray", "silver"),
    "orange": ("tangerine", "amber"),
    "pink": ("rose", "rosy"),
    "purple": ("violet", "lilac"),
}

# Fixed finishes for natural parts: key -> (pattern, sRGB).
FINISHES: dict[str, tuple[str, tuple[int, int, int]]] = {
    "wood": ("wood", (128, 84, 46)),
    "dark_wood": ("wood", (86, 56, 34)),
    "bark": ("wood", (104, 72, 46)),
    "cream": ("solid", (236, 226, 204)),
    "glass": ("solid", (168, 200, 222)),
    "metal": ("solid", (150, 152, 158)),
    "brass": ("solid", (200, 165, 70)),
    "tyre": ("solid", (34, 34, 36)),
    "carrot": ("solid", (242, 122, 30)),
    "cork": ("mottled", (150, 112, 70)),
    "mortar": ("solid", (204, 202, 196)),
    "slate": ("solid", (92, 96, 104)),
    "terracotta": ("solid", (178, 74, 50)),
    "brick": ("bricks", (172, 62, 44)),
}

# Contrast colours for stripes and spots, by main colour.
CONTRAST: dict[str, tuple[str, ...]] = {
    "red": ("white", "yellow", "black"),
    "blue": ("white", "yellow", "red"),
    "green": ("white", "yellow"),
    "yellow": ("black", "red", "white"),
    "white": ("red", "blue", "black", "green"),
    "black": ("white", "yellow", "red"),
    "brown": ("white", "yellow"),
    "grey": ("yellow", "white", "black"),
    "orange": ("white", "black"),
    "pink": ("white", "purple"),
    "purple": ("white", "yellow", "pink"),
}

# Hue bins (degrees, lower edges) for chromatic colours; red wraps around 0.
_HUE_BINS = ((15.0, "orange"), (42.0, "yellow"), (75.0, "green"), (170.0, "blue"),
             (262.0, "purple"), (300.0, "pink"), (345.0, "red"))


def jitter(rgb: tuple[int, int, int], rng: np.random.Generator) -> tuple[int, int, int]:
    """A nearby variant of `rgb` that keeps its name: value x [0.92, 1.04], hue +-5 degrees."""
    hsv = rgb_to_hsv(np.asarray(rgb, np.float64)[None] / 255.0)[0]
    hsv[0] = (hsv[0] + rng.uniform(-5.0, 5.0)) % 360.0
    hsv[2] = min(1.0, hsv[2] * rng.uniform(0.92, 1.04))
    return tuple(int(c) for c in np.round(hsv_to_rgb(hsv[None])[0] * 255.0))


def shade(rgb, factor: float | np.ndarray) -> np.ndarray:
    """`rgb` (3,) times `factor` (any shape), clipped -> (*factor.shape, 3) float64 in 0..255."""
    return np.clip(np.asarray(factor, np.float64)[..., None] * np.asarray(rgb, np.float64), 0.0, 255.0)


def rgb_to_hsv(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) RGB in 0..1 -> (N, 3) hue in degrees [0, 360), saturation and value in 0..1."""
    rgb = np.asarray(rgb, np.float64)
    hi, lo = rgb.max(axis=1), rgb.min(axis=1)
    delta = hi - lo
    safe = np.where(delta > 0, delta, 1.0)
    r, g, b = rgb.T
    hue = np.where(hi == r, ((g - b) / safe) % 6.0, np.where(hi == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0))
    hue = np.where(delta > 0, hue * 60.0, 0.0)
    sat = np.where(hi > 0, delta / np.where(hi > 0, hi, 1.0), 0.0)
    return np.stack([hue, sat, hi], axis=1)


def hsv_to_rgb(hsv: np.ndarray) -> np.ndarray:
    """(N, 3) hue in degrees, saturation, value -> (N, 3) RGB in 0..1."""
    h, s, v = np.asarray(hsv, np.float64).T
    k = (np.array([5.0, 3.0, 1.0])[None] + h[:, None] / 60.0) % 6.0
    return v[:, None] - v[:, None] * s[:, None] * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


def classify(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 sRGB -> (N,) int64 index into COLOUR_NAMES (module docstring)."""
    hue, sat, val = rgb_to_hsv(np.asarray(rgb, np.float64).reshape(-1, 3) / 255.0).T
    index = {name: i for i, name in enumerate(COLOUR_NAMES)}
    edges = np.array([e for e, _ in _HUE_BINS])
    names = np.array([index[n] for _, n in _HUE_BINS])
    chromatic = names[np.clip(np.searchsorted(edges, hue, side="right") - 1, 0, None)]
    chromatic = np.where(hue < edges[0], index["red"], chromatic)
    # Brown is a dark orange (or a dark, warm red-orange): same hue, low value.
    chromatic = np.where((chromatic == index["orange"]) & (val < 0.62), index["brown"], chromatic)
    grey = np.where(val > 0.62, index["white"], np.where(val > 0.28, index["grey"], index["black"]))
    out = np.where(sat < 0.25, grey, chromatic)
    return np.where(val < 0.16, index["black"], out)


def colour_name(rgb) -> str:
    """The name `classify` gives one colour."""
    return COLOUR_NAMES[int(classify(np.asarray(rgb)[None])[0])]
