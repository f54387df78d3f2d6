"""Image-space smoothing of a GIM's positions within each chart, keeping flat charts and creases.

Each pass replaces a valid pixel's position by a weighted local *linear* fit (moving least squares)
of position against pixel offset (du, dv) over its (2r + 1)^2 window, evaluated at the pixel:

    x(p + (du, dv)) ~ x0 + b du + c dv,   minimising  sum_q w_pq |x_q - x0 - b du - c dv|^2

so any affine function of (u, v) (a flat chart, at its borders and corners too) is reproduced
exactly, unlike a masked Gaussian, which pulls border pixels inwards. The weight of neighbour q

    w_pq = g(du, dv) * [q valid, same chart as p] * n(p, q)

is a Gaussian of the image offset (sigma = r / 2) times a bilateral normal term:
`n = clip((n_p . n_q - cos a) / (1 - cos a), 0, 1)^2` with a = `crease_angle` and n_p, n_q the unit
normals b x c of the previous pass's fits (the first pass fits without it to get them), so a
neighbour across a crease sharper than a does not pull on p. The sums are the moment images
sum w, w du, w dv, w du^2, w du dv, w dv^2, w x, w du x, w dv x, accumulated over the window's
offsets as shifted views (the normal term depends on p and q both, so they are not plain
convolutions); the 2x2 normal equations of the centred moments are solved in closed form. Where
they are singular (a lone pixel, a line one pixel wide, a neighbourhood that the crease test cut
down to a line) the pixel keeps its position. Invalid pixels are never read or moved.

A neighbour also does not count when it lies further from p in 3D than `max_edge_ratio` (4)
reference spacings (the extraction guard's median neighbour distance) per pixel of offset: noise
moves a neighbour by 1-2 spacings, a jump of a generated chart much further, so jumps stay jumps
(for the extraction guard to cut) instead of being smeared into ramps of shorter, uncut faces.

Why crease_angle = 45 (measured on a 96 x 96 chart with Gaussian noise of 0.5 pixel spacings per
axis, about one spacing in all, two iterations, r = 2; docs/mesh.md has the table): the first
fit's normals of such noise scatter by 7 degrees (median; 19 at the 99th percentile), so 45
keeps nearly all of the smoothing (RMS distance to the plane 0.50 -> 0.12 spacings; 0.11 without
the normal term), while across a 90-degree fold they turn 8, 45, 82 degrees over the three
pixels at the fold, so neighbours across it drop out: the fitted halves stay at 90.0 +- 0.1 degrees and the fold line moves 0.08 spacings inward
(0.75 without the term; a noise-free fold line moves 0.07 spacings and the rest stays). 35 leaves more noise
(0.13, and 0.44 instead of 0.34 at twice the noise); 60 starts to round the fold (0.26).

Why a wider window can be right (radius 4 for the default model's generated GIMs, its bundle's
defaults.smooth_radius): their noise is at the scale of its 4 x 4 geometry patches, which a 5 x 5
window barely averages. The first fit then spans the same wider window, so its normals blur
within a few pixels of a fold and the fold line rounds more (0.29 spacings for a noise-free
90-degree fold at radius 4); normals from a 5 x 5 first fit would keep it sharp but read the patch
steps as creases and keep them (docs/mesh.md has the numbers).
"""

from __future__ import annotations

import numpy as np

DEFAULT_CREASE_ANGLE = 45.0
DEFAULT_RADIUS = 2
DEFAULT_MAX_EDGE_RATIO = 4.0  # noise moves a neighbour 1-2 reference spacings; a jump moves it further
_SINGULAR = 0.05  # det of the centred (du, dv) covariance, pixels^4: a full 5x5 window gives ~0.8


def smooth_positions(xyz: np.ndarray, mask: np.ndarray, chart: np.ndarray | None = None,
                     iterations: int = 2, radius: int = DEFAULT_RADIUS,
                     crease_angle: float = DEFAULT_CREASE_ANGLE,
                     max_edge_ratio: float = DEFAULT_MAX_EDGE_RATIO) -> np.ndarray:
    """Smooth positions within each chart (module docstring); returns a new (H, W, 3) array.

    xyz: (H, W, 3) float positions (any unit: the method is scale-free); mask: (H, W) bool;
    chart: (H, W) int ids >= 0 inside the mask, or None for one chart. iterations: passes (0 =
    a copy); radius: window half-size in pixels; crease_angle: degrees, neighbours whose fitted
    normal differs by more do not count (180 = no crease test); max_edge_ratio: neighbours
    further in 3D than this many reference spacings (mesh/triangulate.py) per pixel of offset
    do not count either (0 = no jump test), so a jump stays a jump for the extraction guard to
    cut instead of being smeared into a ramp. The result has xyz's dtype; pixels outside the
    mask are copied unchanged, and no pixel ever reads another chart's.
    """
    from gimdiff_cli.mesh.spacing import compact_labels, reference_spacing

    xyz = np.asarray(xyz)
    mask = np.asarray(mask, dtype=bool)
    if xyz.ndim != 3 or xyz.shape[2] != 3 or xyz.shape[:2] != mask.shape:
        raise ValueError(f"xyz has shape {xyz.shape} and mask {mask.shape}, want (H, W, 3) and (H, W)")
    labels = np.where(mask, 0 if chart is None else np.asarray(chart), -1)
    labels, num_labels = compact_labels(np.where(labels < 0, -1, labels))
    out = xyz.copy()
    if iterations <= 0 or radius <= 0 or num_labels == 0:
        return out
    valid = labels >= 0
    pos = np.where(valid[..., None], xyz, 0).astype(np.float32)  # NaNs outside the mask never enter
    jump2 = None
    if max_edge_ratio > 0:
        ref = reference_spacing(pos, labels, num_labels)
        jump2 = np.where(valid, np.square(np.float32(max_edge_ratio) * ref[labels]), 0).astype(np.float32)
    pos = np.ascontiguousarray(np.moveaxis(pos, -1, 0))  # (3, H, W): channel planes are contiguous
    cos_a = float(np.cos(np.radians(crease_angle))) if crease_angle < 180 else None
    normals = None
    if cos_a is not None:  # a plain fit first, for the normals the crease test compares
        _, normals = _fit_pass(pos, labels, radius, None, None, jump2)
    for _ in range(iterations):
        pos, normals = _fit_pass(pos, labels, radius, None if cos_a is None else normals, cos_a, jump2)
    out[valid] = np.moveaxis(pos, 0, -1)[valid].astype(out.dtype)
    return out


def smooth_gim(gim, iterations: int = 2, radius: int = DEFAULT_RADIUS, crease_angle: float = DEFAULT_CREASE_ANGLE,
               max_edge_ratio: float = DEFAULT_MAX_EDGE_RATIO):
    """A GeometryImage with its positions smoothed by `smooth_positions` (same mask, charts, albedo)."""
    from dataclasses import replace

    xyz = smooth_positions(gim.xyz, gim.mask, gim.chart, iterations, radius, crease_angle, max_edge_ratio)
    return replace(gim, xyz=xyz, meta=dict(gim.meta))


def _fit_pass(pos, labels, r, normals, cos_a, jump2):
    """One moving-least-squares pass over (3, H, W) float32 positions -> (positions, unit normals
    (3, H, W), 0 where the fit is singular). normals: the previous pass's, for the crease test
    (None: no test); jump2: (H, W) squared 3D distance per pixel of offset beyond which a
    neighbour does not count (None: no test)."""
    h, w = labels.shape
    valid = labels >= 0
    f32 = np.float32
    lab_p = np.pad(labels, r, constant_values=-1)
    pos_p = np.pad(pos, ((0, 0), (r, r), (r, r)))
    nrm_p = None if normals is None else np.pad(normals, ((0, 0), (r, r), (r, r)))
    sigma2 = 2.0 * (r / 2.0) ** 2
    s_w, s_u, s_v, s_uu, s_uv, s_vv = (np.zeros((h, w), f32) for _ in range(6))
    s_x, s_ux, s_vx = (np.zeros((3, h, w), f32) for _ in range(3))
    for dv in range(-r, r + 1):
        for du in range(-r, r + 1):
            rows, cols = slice(r + dv, r + dv + h), slice(r + du, r + du + w)
            if du == 0 and dv == 0:
                s_w += valid  # the pixel itself: weight 1, offset 0, relative position 0
                continue
            y = pos_p[:, rows, cols] - pos  # neighbour relative to p: exact and small
            wgt = ((lab_p[rows, cols] == labels) & valid).astype(f32)
            wgt *= f32(np.exp(-(du * du + dv * dv) / sigma2))
            if jump2 is not None:
                d2 = y[0] * y[0] + y[1] * y[1] + y[2] * y[2]
                wgt[d2 > jump2 * f32(du * du + dv * dv)] = 0
            if nrm_p is not None:
                n_q = nrm_p[:, rows, cols]
                cos = n_q[0] * normals[0] + n_q[1] * normals[1] + n_q[2] * normals[2]
                wgt *= np.square(np.clip((cos - f32(cos_a)) * f32(1 / (1 - cos_a)), 0, 1))
            wy = y * wgt
            s_w += wgt
            s_x += wy
            if du:
                s_u += f32(du) * wgt
                s_uu += f32(du * du) * wgt
                s_ux += f32(du) * wy
            if dv:
                s_v += f32(dv) * wgt
                s_vv += f32(dv * dv) * wgt
                s_vx += f32(dv) * wy
            if du and dv:
                s_uv += f32(du * dv) * wgt
    total = np.where(valid, s_w, f32(1))
    mu, mv = s_u / total, s_v / total
    cuu, cuv, cvv = s_uu / total - mu * mu, s_uv / total - mu * mv, s_vv / total - mv * mv
    mx = s_x / total
    cux, cvx = s_ux / total - mu * mx, s_vx / total - mv * mx
    det = cuu * cvv - cuv * cuv
    ok = valid & (det > _SINGULAR)
    inv = np.where(ok, 1 / np.where(ok, det, f32(1)), f32(0))
    b = (cvv * cux - cuv * cvx) * inv  # d x / d u, (3, H, W)
    c = (cuu * cvx - cuv * cux) * inv  # d x / d v
    new = pos + (mx - b * mu - c * mv) * ok  # the fit at offset 0; singular pixels keep theirs
    n = np.stack([b[1] * c[2] - b[2] * c[1], b[2] * c[0] - b[0] * c[2], b[0] * c[1] - b[1] * c[0]])
    length = np.sqrt(np.sum(n * n, axis=0))
    n *= np.where(length > 0, 1 / np.where(length > 0, length, f32(1)), f32(0))
    return new, n
