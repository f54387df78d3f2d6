"""From a category's draft (named surfaces with paint keys) to finished, textured parts.

A category generator (household.py, outdoor.py) returns `PartSpec`s in its own units. `assemble`
puts the whole object into the unit box (bounding-box centre at the origin, longest side 1), lays
out each part's UV islands (layout.py), draws each part's texture (textures.py) and then makes
sure the main colour dominates: when its albedo-weighted share of the surface area is under
`MIN_MAIN_SHARE`, accent parts take the main colour, largest first, and as a last resort the
main parts drop their pattern for the solid colour.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from gimdiff_cli.synth.layout import face_areas, pack_islands
from gimdiff_cli.synth.palette import COLOUR_NAMES, COLOURS, FINISHES, classify
from gimdiff_cli.synth.shapes import Surface, moved
from gimdiff_cli.synth.textures import Paint, draw

# The evaluation checks that the dominant albedo colour is the caption's; 0.55 leaves a margin
# over a bare majority.
MIN_MAIN_SHARE = 0.55
# Texture sizes: parts with at least this share of the surface get the larger one.
LARGE_TEXTURE, SMALL_TEXTURE, LARGE_SHARE = 128, 64, 0.15


@dataclass(frozen=True, eq=False)
class PartSpec:
    """One part of a draft. paint: "main", a palette.FINISHES key or a palette.COLOURS name;
    accent: the part may take the main colour when the main colour would not dominate;
    dots: optional (points (D, 3) on the surface, radii (D,), paint key) discs (eyes, buttons)."""

    name: str
    surface: Surface
    paint: str = "main"
    accent: bool = False
    dots: tuple[np.ndarray, np.ndarray, str] | None = None


@dataclass(frozen=True)
class Look:
    """The object's main colour and pattern: colour name, jittered sRGB, pattern, the pattern's
    contrast colour name (stripes, spots), frequency (cycles per unit length) and axis."""

    colour: str
    rgb: tuple[int, int, int]
    pattern: str = "solid"
    second: str | None = None
    frequency: float = 6.0
    axis: int = 0

    def paint(self, key: str) -> Paint:
        """The Paint of a paint key (PartSpec.paint)."""
        if key == "main":
            second = COLOURS[self.second] if self.second else None
            if self.pattern == "bricks":
                second = FINISHES["mortar"][1]
            return Paint(self.pattern, self.rgb, second, self.frequency, self.axis)
        if key in FINISHES:
            pattern, rgb = FINISHES[key]
            second = FINISHES["mortar"][1] if pattern == "bricks" else None
            return Paint(pattern, rgb, second, {"wood": 20.0, "bricks": 12.0}.get(pattern, 6.0), 1 if pattern == "wood" else 0)
        return Paint("solid", COLOURS[key])


@dataclass(frozen=True, eq=False)
class Part:
    """A finished part in the unit box: vertices (V, 3) float64, faces (F, 3) int64, uv (V, 2)
    in [0, 1] (v up), texture (S, S, 3) uint8 sRGB (row 0 at v = 1), paint key, closed."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    paint: str
    closed: bool = True


@dataclass(frozen=True, eq=False)
class Assembly:
    """What `assemble` returns: the parts, the look (its pattern may have turned solid) and the
    main colour's albedo-weighted area share."""

    parts: list[Part]
    look: Look
    main_share: float


def assemble(specs: list[PartSpec], look: Look, rng: np.random.Generator) -> Assembly:
    """Normalise, lay out, texture and colour-check a draft (module docstring)."""
    if not specs:
        raise ValueError("a draft needs at least one part")
    allv = np.concatenate([s.surface.vertices for s in specs])
    lo, hi = allv.min(axis=0), allv.max(axis=0)
    centre, scale = 0.5 * (lo + hi), 1.0 / float((hi - lo).max())
    surfaces = [moved(s.surface, scale=scale, offset=-centre * scale) for s in specs]
    layouts = [pack_islands(s) for s in surfaces]
    areas = [face_areas(s.vertices, s.faces) for s in surfaces]
    total = sum(a.sum() for a in areas)
    sizes = [LARGE_TEXTURE if a.sum() >= LARGE_SHARE * total else SMALL_TEXTURE for a in areas]
    dots = [_dots(spec, surf, uv, sc, scale, centre, look) for spec, surf, (uv, sc) in zip(specs, surfaces, layouts)]
    keys = [s.paint for s in specs]

    def texture(i: int, current: Look) -> np.ndarray:
        return draw(current.paint(keys[i]), sizes[i], layouts[i][1], rng, dots[i])

    textures = [texture(i, look) for i in range(len(specs))]
    main = COLOUR_NAMES.index(look.colour)
    fractions = np.array([_main_fraction(t, uv, s.faces, a, main) for t, (uv, _), s, a in zip(textures, layouts, surfaces, areas)])
    weights = np.array([a.sum() for a in areas]) / total
    # Accents take the main colour, largest first, until it dominates.
    for i in sorted((i for i, s in enumerate(specs) if s.accent and keys[i] != "main"), key=lambda i: -weights[i]):
        if fractions @ weights >= MIN_MAIN_SHARE:
            break
        keys[i] = "main"
        textures[i] = texture(i, look)
        fractions[i] = _main_fraction(textures[i], layouts[i][0], surfaces[i].faces, areas[i], main)
    if fractions @ weights < MIN_MAIN_SHARE and look.pattern != "solid":
        look = replace(look, pattern="solid", second=None)
        for i in (i for i, k in enumerate(keys) if k == "main"):
            textures[i] = texture(i, look)
            fractions[i] = _main_fraction(textures[i], layouts[i][0], surfaces[i].faces, areas[i], main)
    parts = [Part(spec.name, surf.vertices, surf.faces, uv, tex, key, surf.closed)
             for spec, surf, (uv, _), tex, key in zip(specs, surfaces, layouts, textures, keys)]
    return Assembly(parts=parts, look=look, main_share=float(fractions @ weights))


def _main_fraction(texture: np.ndarray, uv: np.ndarray, faces: np.ndarray, area: np.ndarray, main: int) -> float:
    """Area share of a part whose texel at the face's UV centroid is named the main colour."""
    size = texture.shape[0]
    centroid = uv[faces].mean(axis=1)
    col = np.clip((centroid[:, 0] * size).astype(int), 0, size - 1)
    row = np.clip(((1.0 - centroid[:, 1]) * size).astype(int), 0, size - 1)
    hit = classify(texture[row, col]) == main
    return float(area[hit].sum() / area.sum())


def _dots(spec: PartSpec, surface: Surface, uv: np.ndarray, uv_scale: float, scale: float,
          centre: np.ndarray, look: Look):
    """A spec's dots as texture discs: each point takes the UV of the part's nearest vertex."""
    if spec.dots is None:
        return None
    points, radii, key = spec.dots
    points = (np.asarray(points, np.float64) - centre) * scale
    nearest = np.argmin(((points[:, None] - surface.vertices[None]) ** 2).sum(axis=-1), axis=1)
    rgb = np.broadcast_to(np.asarray(look.paint(key).base, np.float64), (len(points), 3))
    return uv[nearest], np.asarray(radii, np.float64) * scale * uv_scale, rgb
