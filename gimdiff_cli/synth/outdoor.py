"""Generators of outdoor things: mushroom, tree, snowman, rocket, car, house.

Same contract as household.py: `(rng) -> (parts, attributes)`, metres, Y up, standing on
y = 0, every draw from `rng` in a fixed order.
"""

from __future__ import annotations

import numpy as np

from gimdiff_cli.synth.assemble import PartSpec
from gimdiff_cli.synth.household import Draft, pick
from gimdiff_cli.synth.shapes import (
    Surface,
    align_y,
    box,
    cone,
    cylinder,
    lathe,
    moved,
    prism,
    rotation,
    sphere,
    tube,
)

_FRONT = rotation((1, 0, 0), 90.0)  # a lathe's +Y pole to +Z: the front hemisphere is one island


def _mushroom(rng: np.random.Generator, size: float) -> tuple[Surface, Surface, float, float]:
    """(cap, stem, dome height / cap radius, total height) of one mushroom about `size` tall."""
    stem_h, stem_r = size * rng.uniform(0.35, 0.7), size * rng.uniform(0.07, 0.13)
    cap_r = size * rng.uniform(0.3, 0.5)
    dome = cap_r * rng.uniform(0.35, 1.1)
    y = np.linspace(0, 1, 6)
    stem_rs = stem_r * (1.25 - 0.25 * y + 0.1 * rng.uniform(-1, 1) * np.sin(np.pi * y))
    base = stem_h * 0.85  # the cap's rim
    under = base + 0.2 * dome  # the underside rises towards the stem
    top = under + 0.05 * dome  # the stem ends inside the cap
    stem = lathe([(0, 0), *zip(stem_rs, top * y), (0, top)], 20)
    t = np.linspace(0, 0.5 * np.pi, 10)
    rim = [(cap_r * np.cos(a), base + dome * np.sin(a)) for a in t]
    rim[-1] = (0.0, rim[-1][1])
    cap = lathe([(0, under), *rim], 32)
    return cap, stem, dome / cap_r, base + dome


def mushroom(rng: np.random.Generator) -> Draft:
    """A mushroom (dome cap, stem), sometimes with one or two small ones beside it."""
    cap, stem, dome, height = _mushroom(rng, 1.0)
    parts = [PartSpec("cap", cap), PartSpec("stem", stem, "cream")]
    extra = int(rng.choice([0, 0, 0, 1, 2]))
    start = rng.uniform(0, 2 * np.pi)
    for i in range(extra):
        small_cap, small_stem, _, _ = _mushroom(rng, rng.uniform(0.45, 0.65))
        a = start + np.pi * (0.6 + 0.8 * i)
        where = 0.55 * np.array([np.cos(a), 0, np.sin(a)])
        lean = rotation((np.sin(a), 0, -np.cos(a)), -rng.uniform(8, 20))  # leaning away from the big one
        parts += [PartSpec(f"small_cap_{i}", moved(small_cap, lean, offset=where)),
                  PartSpec(f"small_stem_{i}", moved(small_stem, lean, offset=where), "cream")]
    shape = "flat" if dome < 0.55 else "round" if dome < 0.9 else "tall"
    return parts, {"mushrooms": 1 + extra, "cap_shape": shape, "height_m": round(height, 3)}


def tree(rng: np.random.Generator) -> Draft:
    """A pine (stacked cones) or a broadleaf tree (foliage blobs, sometimes branches)."""
    height = rng.uniform(3.0, 8.0)
    pine = rng.random() < 0.45
    trunk_r = height * rng.uniform(0.035, 0.055)
    trunk_h = height * (rng.uniform(0.2, 0.32) if pine else rng.uniform(0.45, 0.6))
    trunk = lathe([(0, 0), (1.35 * trunk_r, 0), (1.05 * trunk_r, 0.12 * trunk_h), (0.8 * trunk_r, trunk_h), (0, trunk_h)], 20)
    parts = [PartSpec("trunk", trunk, "bark")]
    attrs = {"variant": "pine" if pine else "broadleaf", "height_m": round(height, 2)}
    if pine:
        tiers = int(rng.integers(2, 5))
        base_r = height * rng.uniform(0.2, 0.3)
        start = 0.8 * trunk_h
        step = (height - start) / (tiers + 1.2)
        for i in range(tiers):
            y = start + i * step
            cone_h = height - y if i == tiers - 1 else 2.2 * step
            r = base_r * (1 - i / (tiers + 1.5))
            parts.append(PartSpec(f"foliage_{i}", moved(cone(r, cone_h, 24, rng.uniform(-0.15, 0.1)), offset=(0, y, 0))))
        attrs["foliage"] = tiers
        return parts, attrs
    blobs = int(rng.integers(3, 7))
    crown = height * rng.uniform(0.22, 0.3)
    centre = np.array([0, trunk_h + 0.6 * crown, 0])
    a = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(blobs - 1) / (blobs - 1)
    dist = crown * rng.uniform(0.45, 0.65, blobs - 1)
    lift = crown * rng.uniform(-0.3, 0.2, blobs - 1)
    offsets = np.concatenate([[[0, 0.35 * crown, 0]], np.stack([dist * np.cos(a), lift, dist * np.sin(a)], 1)])
    radii = crown * np.concatenate([[rng.uniform(0.6, 0.75)], rng.uniform(0.42, 0.6, blobs - 1)])
    squash = rng.uniform(0.8, 1.0, blobs)
    for i in range(blobs):
        blob = moved(sphere(radii[i], 20, 10), scale=(1, squash[i], 1), offset=centre + offsets[i])
        parts.append(PartSpec(f"foliage_{i}", blob))
    branches = int(rng.random() < 0.4) * 2
    for i in range(branches):  # from the trunk's top into the two lowest side blobs
        k = 1 + int(np.argsort(lift)[i])
        tip = centre + offsets[k] * 0.8
        root = np.array([0, trunk_h * 0.8, 0])
        plane = np.cross(tip - root, [0, 1, 0])
        parts.append(PartSpec(f"branch_{i}", tube(np.linspace(root, tip, 4), np.linspace(0.6, 0.35, 4) * trunk_r, plane, 10), "bark"))
    attrs.update(foliage=blobs, branches=branches)
    return parts, attrs


def snowman(rng: np.random.Generator) -> Draft:
    """A snowman: two or three snowballs, a carrot nose, coal eyes and buttons (texture dots),
    often a top hat, stick arms and a scarf."""
    balls = 3 if rng.random() < 0.6 else 2
    r0 = rng.uniform(0.28, 0.36)
    radii = r0 * (np.array([1.0, rng.uniform(0.68, 0.78), rng.uniform(0.45, 0.55)]) if balls == 3
                  else np.array([1.0, rng.uniform(0.55, 0.65)]))
    ys = [0.92 * r0]
    for i in range(1, balls):
        ys.append(ys[-1] + 0.82 * (radii[i - 1] + radii[i]))
    names = ["body_0", "body_1", "head"][:balls - 1] + ["head"]
    head_r, head = radii[-1], np.array([0, ys[-1], 0])
    eyes = np.array([[-0.35, 0.3, 0.89], [0.35, 0.3, 0.89]])
    x = np.linspace(-0.35, 0.35, 5)
    mouth = np.stack([x, -0.3 + 0.12 * (x / 0.35) ** 2, np.ones_like(x)], 1)
    face = np.concatenate([eyes, mouth])
    face = head + head_r * face / np.linalg.norm(face, axis=1, keepdims=True)
    face_dots = (face, head_r * np.r_[0.085, 0.085, np.full(5, 0.05)], "tyre")
    chest = np.array([0, ys[-2], 0])
    buttons = np.array([[0, 0.45, 0.89], [0, 0.1, 1.0], [0, -0.25, 0.97]])
    buttons = chest + radii[-2] * buttons / np.linalg.norm(buttons, axis=1, keepdims=True)
    parts = []
    for i in range(balls):
        # The head is finer: its face is painted by nearest-vertex lookups.
        ball = moved(sphere(radii[i], *((32, 16) if i == balls - 1 else (24, 12))), _FRONT, offset=(0, ys[i], 0))
        if i == 0:
            ball = moved(ball, scale=(1, rng.uniform(0.88, 1.0), 1))
        dots = face_dots if i == balls - 1 else (buttons, radii[-2] * np.full(3, 0.07), "tyre") if i == balls - 2 else None
        parts.append(PartSpec(names[i], ball, dots=dots))
    nose_r, nose_l = head_r * rng.uniform(0.13, 0.18), head_r * rng.uniform(0.55, 0.9)
    nose = moved(cone(nose_r, nose_l, 14), align_y((0, 0, 1)), offset=head + [0, -0.05 * head_r, 0.9 * head_r])
    parts.append(PartSpec("nose", nose, "carrot"))
    attrs = {"balls": balls, "height_m": 0.0}
    top = ys[-1] + head_r
    hat = rng.random() < 0.75
    if hat:
        brim, crown = head_r * rng.uniform(0.8, 1.0), head_r * rng.uniform(0.5, 0.62)
        hat_h, brim_t = head_r * rng.uniform(0.7, 1.1), head_r * 0.07
        shape = lathe([(0, 0), (brim, 0), (brim, brim_t), (crown, brim_t), (crown, hat_h), (0, hat_h)], 28)
        tilt = rotation((0, 0, 1), rng.uniform(-12, 12))
        parts.append(PartSpec("hat", moved(shape, tilt, offset=head + [0, 0.78 * head_r, 0]), pick(rng, ("tyre", "tyre", "red", "blue", "dark_wood"))))
        top = ys[-1] + 0.78 * head_r + hat_h
    arms = rng.random() < 0.6
    if arms:
        mid, mid_r = np.array([0, ys[-2], 0]), radii[-2]
        for i, side in enumerate((-1, 1)):
            a = np.radians(rng.uniform(15, 45))
            d = np.array([side * np.cos(a), np.sin(a), 0])
            start = mid + mid_r * np.array([side * 0.8, 0.3, 0])
            length = mid_r * rng.uniform(1.0, 1.4)
            bend = np.array([-d[1], d[0], 0]) * length * rng.uniform(-0.12, 0.12)
            path = np.stack([start, start + 0.5 * length * d + bend, start + length * d])
            parts.append(PartSpec(f"arm_{i}", tube(path, mid_r * np.array([0.06, 0.05, 0.04]), (0, 0, 1), 8), "bark"))
    scarf = rng.random() < 0.35
    if scarf:
        below, gap = radii[-2], ys[-1] - ys[-2]
        along = (gap ** 2 + below ** 2 - head_r ** 2) / (2 * gap)  # where the two balls' surfaces meet
        ring = np.sqrt(max(below ** 2 - along ** 2, 1e-6))
        tube_r = head_r * rng.uniform(0.12, 0.16)
        a = 2 * np.pi * np.arange(24) / 24
        path = np.stack([(ring + 0.4 * tube_r) * np.cos(a), np.full(24, ys[-2] + along), (ring + 0.4 * tube_r) * np.sin(a)], 1)
        parts.append(PartSpec("scarf", tube(path, tube_r, (0, 1, 0), 10, closed=True), pick(rng, ("red", "blue", "green", "purple", "orange")), accent=True))
    attrs.update(hat=int(hat), arms=int(arms), scarf=int(scarf), height_m=round(top, 3))
    return parts, attrs


def rocket(rng: np.random.Generator) -> Draft:
    """A rocket: a lathe body, an ogive nose cone, three or four fins, a nozzle, portholes."""
    r = rng.uniform(0.08, 0.14)
    height = r * rng.uniform(4.0, 7.0)
    top_r = r * rng.uniform(0.85, 1.0)
    ys = np.linspace(0, height, 6)
    rs = r + (top_r - r) * ys / height + 0.06 * r * np.sin(np.pi * ys / height)
    parts = [PartSpec("body", lathe([(0, 0), *zip(rs, ys), (0, height)], 32))]
    accent = pick(rng, ("main", "red", "white", "black", "grey", "red"))  # nose and fins
    nose_h = r * rng.uniform(1.4, 2.6)
    parts.append(PartSpec("nose", moved(cone(top_r, nose_h, 32, rng.uniform(0.2, 0.5)), offset=(0, height - 0.002, 0)), accent, accent=True))
    fins = int(rng.choice([3, 4]))
    span, root = r * rng.uniform(0.8, 1.5), height * rng.uniform(0.25, 0.4)
    drop, tip = r * rng.uniform(0.2, 0.8), root * rng.uniform(0.3, 0.6)
    fin = prism([(0.85 * r, 0), (r + span, -drop), (r + span, tip - drop), (0.85 * r, root)], r * rng.uniform(0.12, 0.2))
    turn0 = rng.uniform(0, 360)
    parts += [PartSpec(f"fin_{i}", moved(fin, rotation((0, 1, 0), turn0 + 360 * i / fins)), accent, accent=True) for i in range(fins)]
    nozzle = rng.random() < 0.65
    if nozzle:
        nz_h = r * rng.uniform(0.35, 0.6)
        parts.append(PartSpec("nozzle", lathe([(0, -nz_h), (r * rng.uniform(0.6, 0.8), -nz_h), (0.45 * r, 0.01 * r), (0, 0.01 * r)], 24), "metal"))
    windows = int(rng.choice([0, 1, 1, 2]))
    for i in range(windows):
        y = height * (0.62 - 0.22 * i)
        w_r, depth = r * rng.uniform(0.3, 0.42), r * 0.25
        wall = np.interp(y, ys, rs)
        hole = moved(cylinder(w_r, depth, 20), align_y((0, 0, 1)), offset=(0, y, wall - 0.6 * depth))
        parts.append(PartSpec(f"window_{i}", moved(hole, rotation((0, 1, 0), turn0 + 180 / fins)), "glass"))
    return parts, {"fins": fins, "windows": windows, "nozzle": int(nozzle), "height_m": round(height + nose_h, 3)}


def car(rng: np.random.Generator) -> Draft:
    """A car, van or pickup truck: an extruded body and cabin, tyres, glass windows."""
    variant = pick(rng, ("car", "car", "car", "van", "truck"))
    length = rng.uniform(*{"car": (3.6, 4.8), "van": (4.4, 5.2), "truck": (4.8, 5.6)}[variant])
    width, clear = rng.uniform(1.6, 1.9), rng.uniform(0.18, 0.28)
    wheel_r = rng.uniform(0.3, 0.38) if variant != "truck" else rng.uniform(0.38, 0.45)
    body_h = rng.uniform(0.5, 0.7)
    x0, x1, y0, y1 = -length / 2, length / 2, clear, clear + body_h
    cb, cf, cr = 0.08, body_h * rng.uniform(0.15, 0.35), body_h * rng.uniform(0.1, 0.25)
    body = [(x0 + cb, y0), (x1 - cb, y0), (x1, y0 + cb), (x1, y1 - cf), (x1 - 1.8 * cf, y1), (x0 + cr, y1), (x0, y1 - cr), (x0, y0 + cb)]
    cab_h = rng.uniform(0.4, 0.55) if variant == "car" else rng.uniform(0.55, 0.8)
    if variant == "car":
        b0, b1 = x0 + length * rng.uniform(0.2, 0.3), x1 - length * rng.uniform(0.28, 0.35)
        rear, front = cab_h * rng.uniform(0.3, 0.8), cab_h * rng.uniform(0.8, 1.3)
    elif variant == "van":
        b0, b1 = x0 + 0.05 * length, x1 - 0.2 * length
        rear, front = 0.05, cab_h * rng.uniform(0.5, 0.9)
    else:
        b1 = x1 - 0.12 * length
        b0, rear, front = b1 - 0.32 * length, 0.05, cab_h * rng.uniform(0.3, 0.6)
    cabin = [(b0, y1 - 0.01), (b1, y1 - 0.01), (b1 - front, y1 + cab_h), (b0 + rear, y1 + cab_h)]
    cab_w = width * rng.uniform(0.82, 0.92)
    parts = [PartSpec("body", prism(body, width)), PartSpec("cabin", prism(cabin, cab_w))]
    tyre_w = rng.uniform(0.2, 0.28)
    axles = [x0 + 0.15 * length, x0 + 0.32 * length, x1 - 0.17 * length] if variant == "truck" and rng.random() < 0.5 \
        else [x0 + 0.18 * length, x1 - 0.18 * length]
    tyre = lathe([(0, -tyre_w / 2), (0.92 * wheel_r, -tyre_w / 2), (wheel_r, -0.25 * tyre_w), (wheel_r, 0.25 * tyre_w),
                  (0.92 * wheel_r, tyre_w / 2), (0, tyre_w / 2)], 24)
    tyre = moved(tyre, rotation((1, 0, 0), 90.0))
    hubs = [(x, side) for x in axles for side in (1, -1)]
    parts += [PartSpec(f"wheel_{i}", moved(tyre, offset=(x, wheel_r, side * (width / 2 - 0.35 * tyre_w))), "tyre")
              for i, (x, side) in enumerate(hubs)]
    parts += [PartSpec(f"window_{i}", s, "glass") for i, s in enumerate(_car_windows(cabin, cab_w, rng))]
    return parts, {"variant": variant, "wheels": len(hubs), "windows": len(parts) - 2 - len(hubs),
                   "length_m": round(length, 2), "height_m": round(y1 + cab_h, 2)}


def _car_windows(cabin: list[tuple[float, float]], depth: float, rng: np.random.Generator) -> list[Surface]:
    """Thin glass slabs: the cabin's sides (one or two panes each) and its front and rear slopes."""
    (b0, yb), (b1, _), (t1, yt), (t0, _) = cabin
    m = 0.14 * (yt - yb)  # frame margin
    lo, hi = yb + m, yt - m

    def at(y, left):  # x on the cabin's slanted side at height y, inset by the margin
        return (b0 + (t0 - b0) * (y - yb) / (yt - yb) + m) if left else (b1 + (t1 - b1) * (y - yb) / (yt - yb) - m)

    xs = [at(lo, True), at(lo, False), at(hi, False), at(hi, True)]
    panes = [[(xs[0], lo), (xs[1], lo), (xs[2], hi), (xs[3], hi)]]
    mid = 0.5 * (max(xs[0], xs[3]) + min(xs[1], xs[2]))
    if min(xs[1], xs[2]) - max(xs[0], xs[3]) > 1.6 and rng.random() < 0.7:  # a pillar between two panes
        g = 0.06
        panes = [[(xs[0], lo), (mid - g, lo), (mid - g, hi), (xs[3], hi)], [(mid + g, lo), (xs[1], lo), (xs[2], hi), (mid + g, hi)]]
    out = [moved(prism(p, 0.03), offset=(0, 0, side * depth / 2)) for side in (1, -1) for p in panes]
    for (ax, ay), (bx, by) in (((b1, yb), (t1, yt)), ((t0, yt), (b0, yb))):  # windscreen, rear window
        d = np.array([bx - ax, by - ay])
        n = np.array([d[1], -d[0]]) / np.linalg.norm(d)  # outward for the counter-clockwise cabin
        c = 0.5 * np.array([ax + bx, ay + by]) + 0.01 * n
        slab = box(0.75 * np.linalg.norm(d), 0.03, 0.8 * depth)
        out.append(moved(slab, rotation((0, 0, 1), np.degrees(np.arctan2(d[1], d[0]))), offset=(c[0], c[1], 0)))
    return out


def house(rng: np.random.Generator) -> Draft:
    """A house: walls, a gable or pyramid roof, a door, windows, sometimes a chimney."""
    w, d = rng.uniform(6, 10), rng.uniform(5, 8)
    storeys = int(rng.choice([1, 1, 2]))
    wall_h = 2.8 * storeys + rng.uniform(0.2, 0.5)
    over, pitch = rng.uniform(0.15, 0.35), rng.uniform(0.25, 0.45)
    roof_kind = pick(rng, ("front", "side", "side", "pyramid"))
    parts = [PartSpec("walls", moved(box(w, wall_h, d), offset=(0, wall_h / 2, 0)))]
    hx, hz = w / 2 + over, d / 2 + over
    if roof_kind == "pyramid":
        rise = pitch * min(hx, hz) * 1.6
        roof = moved(lathe([(0, 0), (1, 0), (0, 1)], 4), rotation((0, 1, 0), 45.0))
        roof = moved(roof, scale=(hx * np.sqrt(2), rise, hz * np.sqrt(2)))
    else:
        span, run = (hx, 2 * hz) if roof_kind == "front" else (hz, 2 * hx)
        rise = pitch * span * 1.6
        roof = prism([(-span, 0), (span, 0), (0, rise)], run)
        if roof_kind == "side":
            roof = moved(roof, rotation((0, 1, 0), 90.0))
    parts.append(PartSpec("roof", moved(roof, offset=(0, wall_h - 0.05, 0)), pick(rng, ("terracotta", "slate", "dark_wood", "terracotta", "main")), accent=True))
    cols = int(rng.integers(2, 5))
    slots = (np.arange(cols) + 0.5) / cols * w - w / 2
    door = int(rng.integers(cols))
    door_w, door_h = rng.uniform(0.9, 1.2), rng.uniform(2.0, 2.3)
    parts.append(PartSpec("door", moved(box(door_w, door_h, 0.1), offset=(slots[door], door_h / 2, d / 2 + 0.02)),
                          pick(rng, ("dark_wood", "wood", "red", "blue", "green", "white"))))
    win_w, win_h = min(rng.uniform(1.1, 1.6), 0.8 * w / cols), rng.uniform(1.1, 1.5)
    panes = [(x, 1.6 + 2.8 * s) for s in range(storeys) for i, x in enumerate(slots) if s or i != door]
    windows = [moved(box(win_w, win_h, 0.1), offset=(x, y, d / 2 + 0.02)) for x, y in panes]
    if rng.random() < 0.5:  # one window on each side wall
        windows += [moved(box(0.1, win_h, win_w), offset=(side * (w / 2 + 0.02), 1.6, 0)) for side in (-1, 1)]
    parts += [PartSpec(f"window_{i}", s, "glass") for i, s in enumerate(windows[:8])]
    chimney = rng.random() < 0.5
    if chimney:
        cx, cz = rng.uniform(0.2, 0.35) * w * (1 if rng.random() < 0.5 else -1), rng.uniform(-0.2, 0.2) * d
        # The roof's height above the chimney's centre: the chimney must clear it.
        fall = {"pyramid": max(abs(cx) / hx, abs(cz) / hz), "front": abs(cx) / hx, "side": abs(cz) / hz}[roof_kind]
        top = wall_h + rise * (1 - fall) + rng.uniform(0.6, 1.0)
        parts.append(PartSpec("chimney", moved(box(0.6, top - wall_h, 0.6), offset=(cx, (top + wall_h) / 2, cz)), pick(rng, ("brick", "slate", "mortar"))))
    return parts, {"storeys": storeys, "windows": min(len(windows), 8), "chimney": int(chimney), "door": 1,
                   "roof": "pyramid" if roof_kind == "pyramid" else "gable", "width_m": round(w, 2),
                   "height_m": round(wall_h + rise, 2)}
