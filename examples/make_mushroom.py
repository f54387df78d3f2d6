"""Make examples/mushroom.npz: an analytic three-chart GIM (cap, gills, stem) for the quick start.

    python examples/make_mushroom.py [--resolution 256] [-o examples/mushroom.npz]

Charts: 0 = the cap's dome (a disc in the image), 1 = the flat underside of the cap (an annulus),
2 = the stem (a rectangle wrapped around a cylinder). Every chart is laid out so that the image's
counter-clockwise winding gives outward normals, as `gimdiff convert` stores charts; the script
checks that before writing. The object fits the unit box (height 1, centred on the origin).
"""

from __future__ import annotations

import argparse

import numpy as np

from gimdiff_cli.gim import GeometryImage, normalize_to_unit_box, save_gim
from gimdiff_cli.mesh import extract_mesh


def make_mushroom(res: int = 256) -> GeometryImage:
    xyz = np.zeros((res, res, 3), np.float64)
    chart = np.full((res, res), -1, np.int32)
    albedo = np.zeros((res, res, 3), np.float64)
    i, j = np.mgrid[0:res, 0:res].astype(np.float64)
    cap_r, rim_y, stem_r = 0.9, 0.9, 0.28  # cap rim radius and height, stem radius
    alpha_max = 1.1  # the dome is a spherical cap spanning polar angles [0, alpha_max]
    sphere_r = cap_r / np.sin(alpha_max)

    # Chart 0, the dome: a disc of the image mapped onto a spherical cap by polar coordinates.
    # d/du -> +x and d/dv -> -z at the top give cross(+x, -z) = +y, the outward normal.
    cx, cy, rad = res * 0.27, res * 0.27, res * 0.25
    du, dv = (j - cx) / rad, (cy - i) / rad
    rho, phi = np.hypot(du, dv), np.arctan2(dv, du)
    dome = rho <= 1.0
    alpha = rho * alpha_max
    radius = sphere_r * np.sin(alpha)
    height = rim_y + sphere_r * (np.cos(alpha) - np.cos(alpha_max))
    xyz[dome] = np.stack([radius * np.cos(phi), height, -radius * np.sin(phi)], -1)[dome]
    chart[dome] = 0
    # Red with white spots placed by a fixed hash of the polar grid.
    rng = np.random.default_rng(7)
    spots = rng.uniform(-0.8, 0.8, (14, 2))
    dist = np.min(np.hypot(du[..., None] - spots[:, 0], dv[..., None] - spots[:, 1]), axis=-1)
    colour = np.where((dist < 0.13)[..., None], [238, 234, 220], [196, 32, 28])
    albedo[dome] = colour[dome]

    # Chart 1, the gills: a flat annulus under the cap facing down; d/du -> +x, d/dv -> +z
    # gives cross(+x, +z) = -y, outward for a face looking down.
    cx, cy, rad = res * 0.73, res * 0.27, res * 0.22
    du, dv = (j - cx) / rad, (cy - i) / rad
    rho = np.hypot(du, dv)
    gills = (rho <= 1.0) & (rho >= stem_r / cap_r)
    xyz[gills] = np.stack([du * cap_r, np.full_like(du, rim_y), dv * cap_r], -1)[gills]
    chart[gills] = 1
    stripes = 0.5 + 0.5 * np.cos(np.arctan2(dv, du) * 48)
    albedo[gills] = (np.array([214, 196, 160]) - 30 * stripes[..., None])[gills]

    # Chart 2, the stem: a rectangle around a cylinder; u -> azimuth going clockwise seen from
    # above and v -> height give outward normals.
    top, bottom, left, right = int(res * 0.56), int(res * 0.96), int(res * 0.06), int(res * 0.94)
    stem = (i >= top) & (i <= bottom) & (j >= left) & (j <= right)
    u = (j - left) / (right - left)
    v = (bottom - i) / (bottom - top)
    theta = 2 * np.pi * u
    bulge = stem_r * (1.0 + 0.25 * (1 - v) ** 2)
    xyz[stem] = np.stack([bulge * np.cos(theta), v * rim_y, -bulge * np.sin(theta)], -1)[stem]
    chart[stem] = 2
    albedo[stem] = (np.array([236, 230, 214]) - 18 * (0.5 + 0.5 * np.sin(v * 40))[..., None])[stem]

    mask = chart >= 0
    pts, centre, scale = normalize_to_unit_box(xyz[mask])
    out = np.zeros((res, res, 3), np.float32)
    out[mask] = pts
    meta = {"source": "examples/make_mushroom.py", "normalization": {"center": centre.tolist(), "scale": scale}}
    return GeometryImage(xyz=out, mask=mask, albedo=np.clip(albedo, 0, 255).astype(np.uint8), chart=chart, meta=meta)


def check_outward(gim: GeometryImage) -> None:
    """Each chart's normals must point away from the object's axis (dome up, gills down, stem out)."""
    mesh = extract_mesh(gim)
    for part in mesh.parts:
        p, n = part.vertices, part.normals
        centre = np.array([0.0, p[:, 1].mean(), 0.0])
        if part.chart_id == 1:  # the flat underside faces down
            score = -n[:, 1].mean()
        else:
            score = np.mean(np.sum((p - centre) * n, axis=1))
        if score <= 0:
            raise SystemExit(f"chart {part.chart_id} faces inwards")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("-o", "--output", default="examples/mushroom.npz")
    args = ap.parse_args()
    gim = make_mushroom(args.resolution)
    check_outward(gim)
    print(save_gim(gim, args.output))
