"""Primitive surfaces with artist-style UV islands, vectorised over vertices and faces.

Every builder returns a `Surface`: a triangle mesh whose faces wind counter-clockwise seen from
outside and whose vertices carry raw texture coordinates grouped into islands. Raw UVs have an
arbitrary scale per island (layout.py rescales each island to its surface area and packs them);
what matters here is their shape. Each island is cut open along a seam (positions repeat with
distinct UVs), has no fold, and winds counter-clockwise like the faces, so the converter sees it
as one chart that needs no mirroring.

| builder  | islands                                                                              |
|----------|--------------------------------------------------------------------------------------|
| `lathe`  | one per profile piece: a band (a rectangle cut along the meridian phi = 0) or a disc (equal-area polar map, no seam); a small pole disc next to a band hangs off the band's end; a short band next to a pole disc joins its polar map |
| `sphere` | a lathe of a half circle: two hemispheres as equal-area (Lambert azimuthal) discs    |
| `prism`  | elongated: the side band unrolled along the perimeter, the caps (the polygon) hanging off the ends of its first side; a slab: the front cap with the side quads hanging off its edges (a box net), the back cap |
| `box`    | a prism of a rectangle, extruded upwards                                             |
| `tube`   | the side band cut along one line, a disc hanging off each open end                   |

Why caps hang off bands and thin bands off caps: the converter makes a chart of every island
and packs them at one scale. A leg's end caps alone would be charts too small to keep a pixel
at 64 px; a table top's rim alone would be a strip as long as the top's perimeter, which caps
the scale of the whole layout.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from itertools import pairwise

import numpy as np


@dataclass(frozen=True, eq=False)
class Surface:
    """vertices: (V, 3) float64; faces: (F, 3) int64, counter-clockwise seen from outside;
    uv: (V, 2) float64 raw texture coordinates (any scale per island, counter-clockwise like the
    faces); island: (V,) int64 island id 0..K-1 (a face's corners share one); closed: the surface
    bounds a solid once seam duplicates are welded."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    island: np.ndarray
    closed: bool = True

    @property
    def num_islands(self) -> int:
        return int(self.island.max()) + 1 if len(self.island) else 0


def merge(surfaces: Sequence[Surface]) -> Surface:
    """One surface holding all of `surfaces`, islands renumbered after each other."""
    v_off = np.cumsum([0] + [len(s.vertices) for s in surfaces])
    i_off = np.cumsum([0] + [s.num_islands for s in surfaces])
    return Surface(
        vertices=np.concatenate([s.vertices for s in surfaces]),
        faces=np.concatenate([s.faces + o for s, o in zip(surfaces, v_off)]),
        uv=np.concatenate([s.uv for s in surfaces]),
        island=np.concatenate([s.island + o for s, o in zip(surfaces, i_off)]),
        closed=all(s.closed for s in surfaces),
    )


def rotation(axis: Sequence[float], degrees: float) -> np.ndarray:
    """(3, 3) rotation by `degrees` about `axis` (right-handed; Rodrigues' formula)."""
    k = np.asarray(axis, np.float64)
    k = k / np.linalg.norm(k)
    a = np.radians(degrees)
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(a) * cross + (1.0 - np.cos(a)) * cross @ cross


def align_y(direction: Sequence[float]) -> np.ndarray:
    """(3, 3) rotation taking +Y to `direction` (the shortest turn)."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    axis = np.cross([0.0, 1.0, 0.0], d)
    if np.linalg.norm(axis) < 1e-12:
        return np.eye(3) if d[1] > 0 else rotation([1.0, 0.0, 0.0], 180.0)
    return rotation(axis, np.degrees(np.arccos(np.clip(d[1], -1.0, 1.0))))


def moved(s: Surface, rotate: np.ndarray | None = None, scale=1.0, offset=(0.0, 0.0, 0.0)) -> Surface:
    """Positions p -> rotate @ (p * scale) + offset. A mirroring transform reverses the faces and
    mirrors the UVs, so that both stay counter-clockwise seen from outside."""
    scale = np.broadcast_to(np.asarray(scale, np.float64), (3,))
    rot = np.eye(3) if rotate is None else np.asarray(rotate, np.float64)
    vertices = (s.vertices * scale) @ rot.T + np.asarray(offset, np.float64)
    if np.prod(scale) * np.linalg.det(rot) > 0:
        return replace(s, vertices=vertices)
    return replace(s, vertices=vertices, faces=s.faces[:, ::-1], uv=s.uv * [-1.0, 1.0])


def _grid(pos: np.ndarray, uv: np.ndarray, wrap: bool, poles: np.ndarray | None = None) -> Surface:
    """Two triangles per quad of a (R, C) grid of vertices, one island.

    pos: (R, C, 3), uv: (R, C, 2). Faces are (i, j) -> (i+1, j) -> (i+1, j+1), which face outwards
    when d(pos)/di x d(pos)/dj does; with `wrap` column C-1 joins column 0 (no seam). Rows marked
    in `poles` (R,) bool collapse to one vertex; the triangles they flatten are dropped.
    """
    rows, cols = pos.shape[:2]
    idx = np.arange(rows * cols).reshape(rows, cols)
    if poles is not None and poles.any():
        idx[poles] = idx[poles][:, :1]
    cur, nxt = (idx, np.roll(idx, -1, axis=1)) if wrap else (idx[:, :-1], idx[:, 1:])
    a, b, c, d = cur[:-1], cur[1:], nxt[1:], nxt[:-1]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    tris = tris[(tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])]
    used, inverse = np.unique(tris, return_inverse=True)
    return Surface(pos.reshape(-1, 3)[used], inverse.reshape(-1, 3).astype(np.int64),
                   uv.reshape(-1, 2)[used], np.zeros(len(used), np.int64))


def _fan(ring: np.ndarray, ring_uv: np.ndarray) -> Surface:
    """A disc: triangles (centre, k, k+1) over a closed (K, 3) ring, centred on its mean; ring_uv
    (K, 2) must run counter-clockwise, and the ring so that the fan faces outwards."""
    pos = np.concatenate([ring.mean(axis=0, keepdims=True), ring])
    uv = np.concatenate([ring_uv.mean(axis=0, keepdims=True), ring_uv])
    k = np.arange(len(ring))
    faces = np.stack([np.zeros_like(k), k + 1, (k + 1) % len(ring) + 1], axis=1)
    return Surface(pos, faces.astype(np.int64), uv, np.zeros(len(pos), np.int64))


def _glue(a: Surface, b: Surface, edge_a: Sequence[int], edge_b: Sequence[int]) -> Surface:
    """Join single-island surface `b` to `a` along an edge they share in 3D (vertex pairs edge_a
    of `a`, edge_b of `b`, same positions): b's UVs move by the similarity (turn, scale, shift)
    that lays its edge onto a's, and its two edge vertices become a's, so both are one island.
    With both counter-clockwise, b lands across the edge from a; convex b (a disc, a polygon)
    then lies wholly on its side of the edge line, so nothing overlaps."""
    za, zb = a.uv[list(edge_a)] @ [1.0, 1.0j], b.uv[list(edge_b)] @ [1.0, 1.0j]
    z = (b.uv @ [1.0, 1.0j] - zb[0]) * (za[1] - za[0]) / (zb[1] - zb[0]) + za[0]
    keep = np.ones(len(b.vertices), bool)
    keep[list(edge_b)] = False
    remap = np.empty(len(b.vertices), np.int64)
    remap[keep] = len(a.vertices) + np.arange(keep.sum())
    remap[list(edge_b)] = edge_a
    return Surface(np.concatenate([a.vertices, b.vertices[keep]]), np.concatenate([a.faces, remap[b.faces]]),
                   np.concatenate([a.uv, np.stack([z.real, z.imag], axis=1)[keep]]),
                   np.zeros(len(a.vertices) + int(keep.sum()), np.int64), a.closed and b.closed)


def _circle(n: int, sign: float = 1.0) -> np.ndarray:
    """(n, 2) unit circle points, counter-clockwise for sign +1."""
    a = sign * 2.0 * np.pi * np.arange(n) / n
    return np.stack([np.cos(a), np.sin(a)], axis=1)


def lathe(profile, segments: int = 24, cuts: Sequence[int] = (), corner_deg: float = 35.0,
          max_ratio: float = 2.0) -> Surface:
    """The surface of revolution of `profile` about the Y axis.

    profile: (P, 2) points (radius >= 0, height) running counter-clockwise around the solid's
    cross-section in the (r, y) half-plane: from the bottom centre outwards, up the outside, back
    to the axis at the top (or round a loop that ends where it starts: a ring). Then the faces
    face outwards. Points with r == 0 are poles. The profile is cut into pieces at `cuts` (point
    indices), at corners turning more than `corner_deg`, and where a band's radius grows by
    `max_ratio` (a band stretched more than that starves its thin end of texels). A piece that
    reaches the axis, or runs more across than up, becomes a disc island (radius rho with
    pi rho^2 = area from its narrow end: equal-area, exact for flat rings); any other piece a
    band, cut along the meridian phi = 0 with u around and v along the profile.
    """
    p = np.asarray(profile, np.float64)
    r, y = p[:, 0], p[:, 1]
    seg = np.hypot(*np.diff(p, axis=0).T)
    if (seg <= 1e-12).any() or (r < 0).any():
        raise ValueError("lathe profile needs distinct consecutive points with radius >= 0")
    arc = np.r_[0.0, np.cumsum(seg)]
    area = np.r_[0.0, np.cumsum(np.pi * (r[:-1] + r[1:]) * seg)]  # frustum areas from the start
    unit = np.diff(p, axis=0) / seg[:, None]
    turn = np.degrees(np.arccos(np.clip((unit[:-1] * unit[1:]).sum(axis=1), -1.0, 1.0)))
    breaks = sorted({0, len(p) - 1, *cuts, *(1 + np.flatnonzero(turn > corner_deg)).tolist()})
    pieces: list[tuple[int, int, bool]] = []
    for a, b in pairwise(breaks):
        disc = r[a] == 0 or r[b] == 0 or abs(r[b] - r[a]) > abs(y[b] - y[a])
        if disc:
            pieces.append((a, b, True))
            continue
        octave = np.floor(np.log(r[a:b + 1] / r[a:b + 1].min()) / np.log(max_ratio))
        inner = (a + 1 + np.flatnonzero(np.diff(octave))).tolist()
        ends = [a, *[i for i in inner if a < i < b], b]
        pieces += [(s, e, False) for s, e in pairwise(ends)]
    pieces = _join_rims(pieces, r, arc)
    parts = [_lathe_piece(p[a:b + 1], arc[a:b + 1], area[a:b + 1], segments, disc) for a, b, disc in pieces]
    # A small pole disc hangs off the piece across its rim (a band, or a larger disc: a cone's
    # base off its side) at the columns phi_0, phi_1 of their common ring.
    glued: set[int] = set()
    for k, (a, b, disc) in enumerate(pieces):
        j = k + 1 if r[a] == 0 else k - 1
        if not disc or (r[a] == 0) == (r[b] == 0) or not 0 <= j < len(pieces) or j in glued:
            continue
        limit = 0.7 if pieces[j][2] else 1.0  # two equal discs (a sphere's halves) stay apart
        if area[b] - area[a] > limit * (area[pieces[j][1]] - area[pieces[j][0]]):
            continue  # a cap larger than its band keeps an island of its own (module docstring)
        shared = pieces[j][0] if j > k else pieces[j][1]
        edge_j = _ring_vertices(pieces[j], shared, r, segments)
        parts[j] = _glue(parts[j], parts[k], edge_j, _ring_vertices(pieces[k], shared, r, segments))
        glued.add(k)
    ring = (r[0] == 0 and r[-1] == 0) or bool(np.allclose(p[0], p[-1]))
    return replace(merge([s for k, s in enumerate(parts) if k not in glued]), closed=ring)


def _ring_vertices(piece: tuple[int, int, bool], point: int, r: np.ndarray, n: int) -> list[int]:
    """Indices, in the piece's Surface, of the vertices at columns 0 and 1 of profile point
    `point`'s ring. A band is a full (rows, n + 1) grid; a disc (rows, n), its pole row (if any)
    collapsed to one vertex."""
    a, _, disc = piece
    row = point - a
    if not disc:
        return [row * (n + 1), row * (n + 1) + 1]
    first = row * n if r[a] != 0 else 1 + (row - 1) * n
    return [first, first + 1]


def _join_rims(pieces: list[tuple[int, int, bool]], r: np.ndarray, arc: np.ndarray,
               short: float = 0.4) -> list[tuple[int, int, bool]]:
    """Merge each band shorter than `short` x its radius into a neighbouring pole disc, whose
    polar map continues over it as a nearly isometric ring (a table top's rim, a hat's brim)."""
    out = list(pieces)
    k = 0
    while k < len(out):
        a, b, disc = out[k]
        if not disc and arc[b] - arc[a] < short * r[a:b + 1].min():
            for j in (k - 1, k + 1):
                if 0 <= j < len(out) and out[j][2] and (r[out[j][0]] == 0) != (r[out[j][1]] == 0):
                    lo, hi = min(out[j][0], a), max(out[j][1], b)
                    out[min(j, k)] = (lo, hi, True)
                    del out[max(j, k)]
                    k = -1  # start over: indices moved
                    break
        k += 1
    return out


def _lathe_piece(p: np.ndarray, arc: np.ndarray, area: np.ndarray, n: int, disc: bool) -> Surface:
    """One island of `lathe`: p (m, 2) profile points, arc and area (m,) cumulative from the
    profile's start."""
    r, y = p[:, 0], p[:, 1]
    cols = n if disc else n + 1
    j = np.arange(cols)
    phi = 2.0 * np.pi * (j % n) / n  # the seam column repeats column 0's positions exactly
    pos = np.stack([r[:, None] * np.cos(phi), np.broadcast_to(y[:, None], (len(r), cols)),
                    r[:, None] * np.sin(phi)], axis=-1)
    if disc:
        # Measure area from the narrow end so that rho there is its true radius (0 at a pole).
        grows = r[0] <= r[-1]
        rho = np.sqrt(r[0] ** 2 + (area - area[0]) / np.pi) if grows else np.sqrt(r[-1] ** 2 + (area[-1] - area) / np.pi)
        psi = phi if grows else -phi  # counter-clockwise whichever way rho runs along the rows
        uv = rho[:, None, None] * np.stack([np.cos(psi), np.sin(psi)], axis=-1)[None]
    else:
        width = (area[-1] - area[0]) / (arc[-1] - arc[0])  # mean circumference: island area = surface area
        uv = np.stack(np.broadcast_arrays(width * (1.0 - j / n)[None, :], (arc - arc[0])[:, None]), axis=-1)
    return _grid(pos, uv, wrap=disc, poles=r == 0)


def sphere(radius: float = 1.0, segments: int = 24, rings: int = 12) -> Surface:
    """A UV sphere about the Y axis as two hemisphere discs (`rings` even)."""
    t = np.linspace(-0.5 * np.pi, 0.5 * np.pi, rings + 1)
    profile = radius * np.stack([np.cos(t), np.sin(t)], axis=1)
    profile[[0, -1], 0] = 0.0
    return lathe(profile, segments, cuts=(rings // 2,))


def prism(polygon, depth: float) -> Surface:
    """A convex counter-clockwise polygon (K, 2) in the xy-plane extruded along z over
    [-depth/2, depth/2]: the side band unrolled along the perimeter, with the caps (the polygon
    itself) hanging off the two ends of its first side."""
    poly = np.asarray(polygon, np.float64)
    h = 0.5 * depth
    front = _fan(np.c_[poly, np.full(len(poly), h)], poly)
    back = _fan(np.c_[poly[::-1], np.full(len(poly), -h)], poly[::-1] * [-1.0, 1.0])  # seen from -z
    loop = np.concatenate([poly, poly[:1]])
    perimeter = np.r_[0.0, np.cumsum(np.hypot(*np.diff(loop, axis=0).T))]
    z = np.array([-h, h])
    pos = np.concatenate([np.repeat(loop[:, None], 2, axis=1), np.broadcast_to(z, (len(loop), 2))[..., None]], axis=-1)
    uv = np.stack(np.broadcast_arrays(perimeter[:, None], z[None, :]), axis=-1)
    k = len(poly)
    if 2 * abs(face_area(poly)) > perimeter[-1] * depth:
        return merge([_cap_with_sides(poly, depth), back])
    band = _grid(pos, uv, wrap=False)  # vertex (i, j) of the (K + 1, 2) grid is 2 i + j
    return _glue(_glue(band, front, [1, 3], [1, 2]), back, [0, 2], [k, k - 1])


def _cap_with_sides(poly: np.ndarray, depth: float) -> Surface:
    """A slab's front cap (z = depth/2) with each side quad hanging off its edge in UV: quad k
    spans polygon edge k and runs back to z = -depth/2, laid out along the edge's outward normal
    (convex polygon: the quads never overlap)."""
    h, k = 0.5 * depth, len(poly)
    cap = _fan(np.c_[poly, np.full(k, h)], poly)
    edge = np.roll(poly, -1, axis=0) - poly
    normal = np.stack([edge[:, 1], -edge[:, 0]], axis=1) / np.linalg.norm(edge, axis=1, keepdims=True)
    # Back corners of quad k: (p_k, -h) and (p_k+1, -h), new vertices after the cap's 1 + K.
    back = np.stack([poly, np.roll(poly, -1, axis=0)], axis=1)  # (K, 2, 2)
    pos = np.concatenate([back, np.full((k, 2, 1), -h)], axis=-1).reshape(-1, 3)
    uv = (back + depth * normal[:, None]).reshape(-1, 2)
    i = np.arange(k)
    ring, ring_next, d, c = 1 + i, 1 + (i + 1) % k, 1 + k + 2 * i, 2 + k + 2 * i
    faces = np.concatenate([np.stack([d, c, ring_next], 1), np.stack([d, ring_next, ring], 1)])
    return Surface(np.concatenate([cap.vertices, pos]), np.concatenate([cap.faces, faces]),
                   np.concatenate([cap.uv, uv]), np.zeros(1 + 3 * k, np.int64))


def face_area(polygon: np.ndarray) -> float:
    """Signed area of a (K, 2) polygon, positive counter-clockwise (shoelace)."""
    x, y = np.asarray(polygon, np.float64).T
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def box(sx: float, sy: float, sz: float) -> Surface:
    """An axis-aligned box centred on the origin: a rectangle in the xz-plane extruded along y,
    so the side band wraps round the four walls with v up (stripes and bricks run level) and
    the top and bottom are the caps."""
    rect = 0.5 * np.array([[-sx, -sz], [sx, -sz], [sx, sz], [-sx, sz]])
    return moved(prism(rect, sy), rotation((1.0, 0.0, 0.0), -90.0))


def tube(path, radius, normal: Sequence[float], sides: int = 12, closed: bool = False) -> Surface:
    """A tube of `radius` (scalar or (P,)) along a planar path (P, 3) whose plane has `normal`;
    `closed` joins the last point to the first (a torus), else each end gets a disc."""
    path = np.asarray(path, np.float64)
    rad = np.broadcast_to(np.asarray(radius, np.float64), (len(path),))
    if closed:
        tangent = np.roll(path, -1, axis=0) - np.roll(path, 1, axis=0)
        path, rad, tangent = (np.concatenate([x, x[:1]]) for x in (path, rad, tangent))
    else:
        tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    binormal = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    side = np.cross(binormal, tangent)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    j = np.arange(sides + 1)
    theta = -2.0 * np.pi * (j % sides) / sides  # decreasing angle: outward faces (see _grid)
    spoke = np.cos(theta)[None, :, None] * side[:, None] + np.sin(theta)[None, :, None] * binormal
    pos = path[:, None] + rad[:, None, None] * spoke
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
    width = 2.0 * np.pi * rad.mean()
    uv = np.stack(np.broadcast_arrays(width * (1.0 - j / sides)[None, :], arc[:, None]), axis=-1)
    band = _grid(pos, uv, wrap=False)
    if closed:
        return band
    ring0, ring1 = pos[0, :sides], pos[-1, :sides][::-1]
    last = (len(path) - 1) * (sides + 1)  # band vertex (i, j) is i (sides + 1) + j
    band = _glue(band, _fan(ring0, rad[0] * _circle(sides)), [0, 1], [1, 2])
    return _glue(band, _fan(ring1, rad[-1] * _circle(sides)), [last, last + 1], [sides, sides - 1])


def cylinder(radius: float, height: float, segments: int = 16, top_radius: float | None = None) -> Surface:
    """A closed (possibly tapered) cylinder standing on y = 0."""
    top = radius if top_radius is None else top_radius
    return lathe([(0.0, 0.0), (radius, 0.0), (top, height), (0.0, height)], segments)


def cone(radius: float, height: float, segments: int = 16, bulge: float = 0.0) -> Surface:
    """A closed cone standing on y = 0; `bulge` > 0 rounds its side outwards (an ogive)."""
    t = np.linspace(0.0, 1.0, 7 if bulge else 2)
    side = np.stack([radius * (1.0 - t) * (1.0 + bulge * t), height * t], axis=1)
    side[-1, 0] = 0.0
    return lathe(np.concatenate([[(0.0, 0.0)], side]), segments)
