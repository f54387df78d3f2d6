"""Cartesian <-> cylindrical coordinates and the model-space encoding of positions.

Conventions (docs/format.md):
- Object space is right-handed, Y up. A normalised object has its bounding-box centre at the
  origin and its longest side 1 (the "unit box"), so |x|, |y|, |z| <= 0.5.
- Cylindrical coordinates are about the Y axis: radius r = hypot(x, z) >= 0, azimuth
  theta = atan2(z, x) in [-pi, pi], height h = y. Back: x = r cos(theta), z = r sin(theta).
- Model space is what the diffusion model sees: channels in [-1, 1] with background pixels at 0,
  the middle value. The azimuth is encoded either as (cos theta, sin theta), which has no jump at
  the +-pi seam ("cossin", the default), or as theta / pi, the paper's raw angle ("angle").

All functions are pure and vectorised over any leading shape; they compute in float64 and return
float32, so a float32 round trip is exact to the last bit or two.
"""

from __future__ import annotations

import numpy as np

# Largest radius inside the unit box: a corner of the square |x|, |z| <= 0.5.
UNIT_BOX_MAX_RADIUS = float(np.sqrt(0.5))
AZIMUTH_ENCODINGS = ("cossin", "angle")


def cartesian_to_cylindrical(xyz: np.ndarray) -> np.ndarray:
    """xyz: (..., 3) Cartesian, Y up -> (..., 3) float32 (radius, azimuth in [-pi, pi], height).

    Points on the axis (x = z = 0) get azimuth 0 (atan2's convention; the angle is arbitrary
    there and any value maps back to the same point).
    """
    p = np.asarray(xyz, dtype=np.float64)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    return np.stack([np.hypot(x, z), np.arctan2(z, x), y], axis=-1).astype(np.float32)


def cylindrical_to_cartesian(rth: np.ndarray) -> np.ndarray:
    """rth: (..., 3) (radius, azimuth in radians, height) -> (..., 3) float32 Cartesian, Y up.

    Any azimuth is accepted (it is periodic); a negative radius is clamped to 0.
    """
    c = np.asarray(rth, dtype=np.float64)
    r = np.maximum(c[..., 0], 0.0)
    theta = c[..., 1]
    return np.stack([r * np.cos(theta), c[..., 2], r * np.sin(theta)], axis=-1).astype(np.float32)


def model_channels(azimuth: str = "cossin") -> tuple[str, ...]:
    """Names of the model-space position channels, in order, for an azimuth encoding."""
    _check_encoding(azimuth)
    if azimuth == "cossin":
        return ("radius", "cos_azimuth", "sin_azimuth", "height")
    return ("radius", "azimuth", "height")


def to_model_space(xyz: np.ndarray, mask: np.ndarray, azimuth: str = "cossin") -> np.ndarray:
    """Encode unit-box positions for the model.

    xyz: (H, W, 3) object space, unit box; mask: (H, W) bool.
    Returns (H, W, C) float32 in [-1, 1], C = 4 for "cossin" and 3 for "angle" (channel names
    from `model_channels`); pixels outside the mask are 0. Radius maps [0, sqrt(1/2)] to [-1, 1],
    height maps [-1/2, 1/2] to [-1, 1]. Points outside the unit box are clipped into range.
    """
    _check_encoding(azimuth)
    cyl = np.asarray(cartesian_to_cylindrical(xyz), dtype=np.float64)
    r, theta, h = cyl[..., 0], cyl[..., 1], cyl[..., 2]
    radius = 2.0 * r / UNIT_BOX_MAX_RADIUS - 1.0
    height = 2.0 * h
    if azimuth == "cossin":
        # On the axis the direction is arbitrary: atan2 gave 0, i.e. (cos, sin) = (1, 0).
        chans = [radius, np.cos(theta), np.sin(theta), height]
    else:
        chans = [radius, theta / np.pi, height]
    out = np.clip(np.stack(chans, axis=-1), -1.0, 1.0)
    out[~np.asarray(mask, dtype=bool)] = 0.0
    return out.astype(np.float32)


def from_model_space(channels: np.ndarray, azimuth: str = "cossin") -> np.ndarray:
    """Decode model-space channels (H, W, C) (any leading shape) to (..., 3) float32 positions.

    The inverse of `to_model_space` inside the unit box. For "cossin" the azimuth is
    atan2(sin, cos), so the pair need not have unit length (a decoder's output rarely does).
    """
    _check_encoding(azimuth)
    c = np.asarray(channels, dtype=np.float64)
    want = len(model_channels(azimuth))
    if c.shape[-1] != want:
        raise ValueError(f"model-space array has {c.shape[-1]} channels, want {want} for {azimuth!r}")
    r = (c[..., 0] + 1.0) * (UNIT_BOX_MAX_RADIUS / 2.0)
    if azimuth == "cossin":
        theta = np.arctan2(c[..., 2], c[..., 1])
        h = c[..., 3] / 2.0
    else:
        theta = c[..., 1] * np.pi
        h = c[..., 2] / 2.0
    return cylindrical_to_cartesian(np.stack([r, theta, h], axis=-1))


def normalize_to_unit_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """points: (N, 3) -> (points in the unit box as float32, centre (3,) float64, scale float).

    The bounding-box centre goes to the origin and the longest side becomes 1:
    normalised = (points - centre) * scale. A degenerate box (all points equal) gets scale 1.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"points have shape {p.shape}, want (N, 3) with N > 0")
    lo, hi = p.min(axis=0), p.max(axis=0)
    centre = (lo + hi) / 2.0
    extent = float((hi - lo).max())
    scale = 1.0 / extent if extent > 0 else 1.0
    return ((p - centre) * scale).astype(np.float32), centre, scale


def _check_encoding(azimuth: str) -> None:
    if azimuth not in AZIMUTH_ENCODINGS:
        raise ValueError(f"azimuth encoding {azimuth!r} is not one of {', '.join(AZIMUTH_ENCODINGS)}")
