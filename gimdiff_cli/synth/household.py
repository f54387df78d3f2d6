"""Generators of household objects: chair, table, mug, lamp, barrel, bottle.

Each is `(rng) -> (parts, attributes)`: PartSpecs in metres (Y up, standing on y = 0; the
assembly normalises) and numeric or short string attributes for the record and the captions.
Every random draw comes from `rng`, in a fixed order, so one seed gives one object.
"""

from __future__ import annotations

import numpy as np

from gimdiff_cli.synth.assemble import PartSpec
from gimdiff_cli.synth.shapes import (
    Surface,
    align_y,
    box,
    cylinder,
    lathe,
    moved,
    rotation,
    tube,
)

Draft = tuple[list[PartSpec], dict]


def post(bottom, top, radius: float, round_: bool = True, segments: int = 14) -> Surface:
    """A leg or pole from point `bottom` to point `top`: a cylinder, or a square post."""
    bottom, top = np.asarray(bottom, np.float64), np.asarray(top, np.float64)
    length = float(np.linalg.norm(top - bottom))
    shape = cylinder(radius, length, segments) if round_ else moved(box(2 * radius, length, 2 * radius), offset=(0, length / 2, 0))
    return moved(shape, align_y(top - bottom), offset=bottom)


def pick(rng: np.random.Generator, options: tuple[str, ...]) -> str:
    """One of `options`, uniformly (repeat an option to weight it)."""
    return options[int(rng.integers(len(options)))]


def ring_around(y: float, radius: float, spread: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points on a horizontal circle, evenly spaced from a random start, radius x spread."""
    a = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(n) / n
    return np.stack([radius * spread * np.cos(a), np.full(n, y), radius * spread * np.sin(a)], axis=1)


def chair(rng: np.random.Generator) -> Draft:
    """A chair (seat, back, four legs) or a backless stool (round seat, three or four splayed legs)."""
    stool = rng.random() < 0.3
    legs = int(rng.choice([3, 4])) if stool else 4
    seat_h = rng.uniform(0.62, 0.78) if stool and rng.random() < 0.5 else rng.uniform(0.42, 0.5)
    t = rng.uniform(0.035, 0.06)
    leg_r = rng.uniform(0.018, 0.03)
    round_legs = rng.random() < 0.6
    leg_paint = pick(rng, ("main", "main", "wood", "black", "metal"))
    parts, attrs = [], {"variant": "stool" if stool else "chair", "legs": legs}
    if stool:
        radius = rng.uniform(0.16, 0.22)
        parts.append(PartSpec("seat", moved(cylinder(radius, t, 28), offset=(0, seat_h - t, 0))))
        tops = ring_around(seat_h - t + 0.01, radius, 0.68, legs, rng)
        bottoms = tops * [1.0 + 0.2 * seat_h / radius, 0.0, 1.0 + 0.2 * seat_h / radius]  # splayed
        height = seat_h
    else:
        w, d = rng.uniform(0.4, 0.52), rng.uniform(0.4, 0.5)
        parts.append(PartSpec("seat", moved(box(w, t, d), offset=(0, seat_h - t / 2, 0))))
        back_h, back_t, tilt = rng.uniform(0.3, 0.5), rng.uniform(0.03, 0.05), rng.uniform(0.0, 12.0)
        back = moved(box(w, back_h, back_t), offset=(0, back_h / 2, 0))
        back = moved(back, rotation((1, 0, 0), -tilt), offset=(0, seat_h - 0.01, -d / 2 + back_t / 2))
        parts.append(PartSpec("back", back))
        inset = 1.6 * leg_r
        x, z = w / 2 - inset, d / 2 - inset
        bottoms = np.array([[x, 0, z], [-x, 0, z], [-x, 0, -z], [x, 0, -z]])
        tops = bottoms + [0, seat_h - t + 0.01, 0]
        height = seat_h + back_h * np.cos(np.radians(tilt))
        attrs.update(back_height=round(back_h, 3))
    parts += [PartSpec(f"leg_{i}", post(b, tp, leg_r, round_legs), leg_paint, accent=True)
              for i, (b, tp) in enumerate(zip(bottoms, tops))]
    attrs.update(seat_height=round(seat_h, 3), height_m=round(height, 3), round_legs=int(round_legs))
    return parts, attrs


def table(rng: np.random.Generator) -> Draft:
    """A table: a rectangular or round top on three or four legs or on one pedestal."""
    round_top = rng.random() < 0.4
    h, t = rng.uniform(0.45, 0.78), rng.uniform(0.03, 0.06)
    pedestal = rng.random() < 0.3
    leg_r = rng.uniform(0.02, 0.04)
    support_paint = pick(rng, ("main", "main", "wood", "black", "metal"))
    if round_top:
        radius = rng.uniform(0.35, 0.6)
        top = moved(cylinder(radius, t, 36), offset=(0, h - t, 0))
        half = radius
        legs = int(rng.choice([3, 4]))
        feet = ring_around(0.0, radius, 0.72, legs, rng)
        width = 2 * radius
    else:
        w, d = rng.uniform(0.8, 1.6), rng.uniform(0.5, 0.95)
        top = moved(box(w, t, d), offset=(0, h - t / 2, 0))
        half = min(w, d) / 2
        legs = 4
        x, z = w / 2 - 2.5 * leg_r, d / 2 - 2.5 * leg_r
        feet = np.array([[x, 0, z], [-x, 0, z], [-x, 0, -z], [x, 0, -z]])
        width = w
    parts = [PartSpec("top", top)]
    if pedestal:
        foot, col = half * rng.uniform(0.4, 0.55), rng.uniform(0.035, 0.06)
        rim = rng.uniform(0.02, 0.04)
        profile = [(0, 0), (foot, 0), (foot, rim), (col, rim + 0.08), (col, h - t - 0.03), (1.8 * col, h - t + 0.005), (0, h - t + 0.005)]
        parts.append(PartSpec("pedestal", lathe(profile, 28), support_paint, accent=True))
        legs = 0
    else:
        parts += [PartSpec(f"leg_{i}", post(f, f + [0, h - t + 0.01, 0], leg_r, rng.random() < 0.5), support_paint, accent=True)
                  for i, f in enumerate(feet)]
    return parts, {"shape": "round" if round_top else "rectangular", "legs": legs, "pedestal": int(pedestal),
                   "height_m": round(h, 3), "width_m": round(width, 3)}


def mug(rng: np.random.Generator) -> Draft:
    """A mug: a lathe body with an inner wall, a torus-segment handle, sometimes a saucer."""
    r0 = rng.uniform(0.035, 0.05)
    height = r0 * rng.uniform(1.6, 3.0)
    r1 = r0 * rng.uniform(1.0, 1.15)
    wall, floor = r0 * rng.uniform(0.09, 0.13), height * rng.uniform(0.08, 0.12)
    belly = rng.uniform(0.0, 0.08) if rng.random() < 0.4 else 0.0
    ys = np.linspace(0, height, 6)
    outer = r0 + (r1 - r0) * ys / height + belly * r0 * np.sin(np.pi * ys / height)
    inner_ys = np.linspace(height, floor, 6)
    inner = r0 + (r1 - r0) * inner_ys / height + belly * r0 * np.sin(np.pi * inner_ys / height) - wall
    profile = [(0, 0), *zip(outer, ys), *zip(inner, inner_ys), (0, floor)]
    lift = 0.0
    parts = []
    if rng.random() < 0.25:  # a saucer under the mug
        rs, hs = r0 * rng.uniform(1.7, 2.2), r0 * 0.25
        saucer = [(0, 0), (0.5 * rs, 0), (rs, hs), (0.94 * rs, hs), (0.48 * rs, 0.4 * hs), (0, 0.4 * hs)]
        parts.append(PartSpec("saucer", lathe(saucer, 36), pick(rng, ("main", "white", "white")), accent=True))
        lift = 0.4 * hs
    parts.insert(0, PartSpec("body", moved(lathe(profile, 36), offset=(0, lift, 0))))
    # Handle: an elliptical arc in the xy-plane whose ends sink into the wall.
    cy, ay = height * rng.uniform(0.45, 0.55), height * rng.uniform(0.25, 0.33)
    ax, theta = r0 * rng.uniform(0.55, 0.9), np.radians(rng.uniform(100, 120))
    tube_r = height * rng.uniform(0.05, 0.075)
    wall_r = np.interp(cy, ys, outer)
    cx = wall_r - 0.5 * wall - ax * np.cos(theta)  # the ends sink into the wall
    a = np.linspace(-theta, theta, 14)
    path = np.stack([cx + ax * np.cos(a), lift + cy + ay * np.sin(a), np.zeros_like(a)], axis=1)
    parts.insert(1, PartSpec("handle", tube(path, tube_r, (0, 0, 1), sides=10), pick(rng, ("main", "main", "main", "white", "black")), accent=True))
    return parts, {"handle": 1, "saucer": int(len(parts) == 3), "height_m": round(height + lift, 3),
                   "aspect": round(height / (2 * r1), 2)}


def lamp(rng: np.random.Generator) -> Draft:
    """A desk or floor lamp: a base, a pole and a hollow shade (a frustum with a wall)."""
    floor = rng.random() < 0.35
    height = rng.uniform(1.3, 1.8) if floor else rng.uniform(0.35, 0.6)
    base_r = height * (rng.uniform(0.09, 0.12) if floor else rng.uniform(0.14, 0.2))
    base_h = height * rng.uniform(0.025, 0.05)
    shade_r = height * (rng.uniform(0.1, 0.14) if floor else rng.uniform(0.2, 0.3))
    top_r = shade_r * rng.uniform(0.55, 1.0)
    shade_h = shade_r * rng.uniform(0.8, 1.3)
    wall = shade_r * 0.05
    y0 = height - shade_h
    accent = pick(rng, ("main", "black", "white", "brass", "metal", "wood"))
    base = lathe([(0, 0), (base_r, 0), (base_r, base_h), (0.3 * base_r, 1.6 * base_h), (0, 1.6 * base_h)], 28)
    pole_r = height * (rng.uniform(0.008, 0.012) if floor else rng.uniform(0.015, 0.025))
    pole = post((0, 1.5 * base_h, 0), (0, y0 + 0.6 * shade_h, 0), pole_r)
    shade = lathe([(shade_r, y0), (top_r, height), (top_r - wall, height), (shade_r - wall, y0), (shade_r, y0)], 32)
    parts = [PartSpec("base", base, accent, accent=True), PartSpec("pole", pole, accent, accent=True),
             PartSpec("shade", shade)]
    return parts, {"variant": "floor" if floor else "desk", "height_m": round(height, 3),
                   "shade_taper": round(top_r / shade_r, 2)}


def barrel(rng: np.random.Generator) -> Draft:
    """A barrel: a bulged body of staves (the pattern) and two to four metal rings."""
    height, end_r = rng.uniform(0.8, 1.1), rng.uniform(0.26, 0.33)
    mid_r = end_r * rng.uniform(1.08, 1.2)

    def radius(y):
        return end_r + (mid_r - end_r) * np.sin(np.pi * np.asarray(y) / height)

    ys = np.linspace(0, height, 11)
    parts = [PartSpec("body", lathe([(0, 0), *zip(radius(ys), ys), (0, height)], 32))]
    rings = int(rng.integers(2, 5))
    centres = {2: [0.2, 0.8], 3: [0.12, 0.5, 0.88], 4: [0.1, 0.3, 0.7, 0.9]}[rings]
    ring_h, bulge = height * rng.uniform(0.04, 0.06), height * rng.uniform(0.01, 0.016)
    paint = pick(rng, ("metal", "metal", "tyre", "brass"))
    s = np.linspace(0, 1, 7)
    for i, c in enumerate(centres):
        # Cross-section: an arc bulging out of the body (sunk 3 % into it at both ends), closed
        # by a straight inner side: two band islands.
        y = c * height + ring_h * (s - 0.5)
        outer = radius(y) * (0.97 + 0.03 * np.sin(np.pi * s)) + bulge * np.sin(np.pi * s)
        arc = list(zip(outer, y))
        parts.append(PartSpec(f"ring_{i}", lathe([*arc, arc[0]], 32), paint))
    return parts, {"rings": rings, "height_m": round(height, 3), "bulge": round(mid_r / end_r, 2)}


def bottle(rng: np.random.Generator) -> Draft:
    """A bottle: a lathe body with shoulder and neck, a cap, sometimes a label band."""
    style = pick(rng, ("wine", "beer", "flask"))
    height = rng.uniform(0.2, 0.33)
    r = height * rng.uniform(0.12, 0.18)
    neck_r = r * rng.uniform(0.3, 0.42)
    body_top = height * rng.uniform(0.5, 0.65) if style != "beer" else height * rng.uniform(0.4, 0.5)
    neck_y = height - height * rng.uniform(0.12, 0.22)
    t = np.linspace(0, 1, 2 if style == "flask" else 9)[1:]
    shoulder = np.stack([neck_r + (r - neck_r) * np.cos(0.5 * np.pi * t), body_top + (neck_y - body_top) * np.sin(0.5 * np.pi * t)], 1)
    profile = [(0, 0), (r, 0), (r, body_top), *map(tuple, shoulder), (neck_r, height), (0, height)]
    parts = [PartSpec("body", lathe(profile, 32))]
    cap_paint = pick(rng, ("metal", "brass", "red", "black", "white", "cork"))
    cap_h = height * rng.uniform(0.05, 0.08)
    cap_r = neck_r * (0.92 if cap_paint == "cork" else 1.18)
    cap_y = height - cap_h * (0.5 if cap_paint == "cork" else 0.75)  # a cork sits in the neck
    parts.append(PartSpec("cap", moved(cylinder(cap_r, cap_h, 20), offset=(0, cap_y, 0)), cap_paint))
    label = rng.random() < 0.45
    if label:
        y0 = body_top * rng.uniform(0.12, 0.3)
        y1 = y0 + body_top * rng.uniform(0.35, 0.55)
        parts.append(PartSpec("label", lathe([(r * 1.012, y0), (r * 1.012, y1)], 32), pick(rng, ("cream", "white")), accent=True))
    return parts, {"style": style, "label": int(label), "cap": cap_paint, "height_m": round(height, 3)}
