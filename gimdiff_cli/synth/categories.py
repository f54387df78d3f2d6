"""The categories, their colours and patterns, the held-out pairs, and `build_object`.

An object is a pure function of (seed, category, index): four numpy Generators seeded from
[seed, category index, index, stream] draw its look (stream 1), geometry (0), textures (3) and
captions (2). So object k never depends on how many objects a run makes, and a change to the
caption templates leaves every mesh as it was. The order of CATEGORIES and palette.COLOURS is
part of that contract: add new entries at the end.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gimdiff_cli.synth import household, outdoor
from gimdiff_cli.synth.assemble import Look, Part, assemble
from gimdiff_cli.synth.captions import make_captions
from gimdiff_cli.synth.palette import COLOUR_NAMES, COLOURS, CONTRAST, jitter
from gimdiff_cli.synth.textures import FREQUENCIES

GENERATORS = {
    "chair": household.chair, "table": household.table, "mushroom": outdoor.mushroom,
    "mug": household.mug, "lamp": household.lamp, "tree": outdoor.tree,
    "snowman": outdoor.snowman, "rocket": outdoor.rocket, "car": outdoor.car,
    "house": outdoor.house, "barrel": household.barrel, "bottle": household.bottle,
}
CATEGORIES = tuple(GENERATORS)

# (category, colour) pairs `synth` never makes unless asked (--include-held-out): the evaluation
# prompts for exactly these, to test whether the model composes a colour it saw on other
# categories with a category it saw in other colours. Each colour stays common elsewhere.
HELD_OUT = frozenset({
    ("chair", "yellow"), ("table", "red"), ("mushroom", "blue"), ("mug", "green"),
    ("lamp", "orange"), ("tree", "red"), ("snowman", "pink"), ("rocket", "purple"),
    ("car", "green"), ("house", "blue"), ("barrel", "yellow"), ("bottle", "orange"),
})

_ANY = dict.fromkeys(COLOUR_NAMES, 1.0)
# category -> (colour weights, pattern weights). Natural colours get more weight where they are
# natural (brown barrels, green trees, white snowmen, red toadstools).
STYLES: dict[str, tuple[dict[str, float], dict[str, float]]] = {
    "chair": ({**_ANY, "brown": 2.0}, {"solid": 3, "wood": 2, "stripes": 1, "checks": 1}),
    "table": ({**_ANY, "brown": 3.0, "white": 1.5}, {"solid": 3, "wood": 3, "checks": 1}),
    "mushroom": ({"red": 4, "brown": 2, "yellow": 1.5, "white": 1.5, "orange": 1, "purple": 1, "blue": 1, "pink": 1, "green": 0.5},
                 {"spots": 4, "solid": 3, "mottled": 1}),
    "mug": (_ANY, {"solid": 3, "stripes": 2, "spots": 2, "checks": 1}),
    "lamp": (_ANY, {"solid": 4, "stripes": 2, "spots": 1, "checks": 1}),
    "tree": ({"green": 6, "yellow": 1, "orange": 1, "red": 1, "pink": 1, "white": 1}, {"solid": 2, "mottled": 3, "spots": 1}),
    "snowman": ({"white": 6, "blue": 1, "pink": 1, "grey": 0.5, "yellow": 0.5, "green": 0.5, "purple": 0.5},
                {"solid": 3, "mottled": 2}),
    "rocket": ({**_ANY, "white": 3.0, "brown": 0.3}, {"solid": 3, "stripes": 2, "checks": 1}),
    "car": ({**_ANY, "brown": 0.5}, {"solid": 5, "stripes": 2, "checks": 0.5}),
    "house": ({**_ANY, "white": 3.0, "yellow": 2.0, "red": 2.0, "black": 0.5}, {"solid": 3, "bricks": 2, "planks": 2}),
    "barrel": ({"brown": 5, "red": 1, "blue": 1, "green": 1, "yellow": 1, "black": 1, "grey": 1, "orange": 1},
               {"planks": 5, "solid": 2, "stripes": 1}),
    "bottle": ({**_ANY, "green": 3.0, "brown": 2.0, "blue": 2.0, "grey": 0.5}, {"solid": 5, "stripes": 1, "spots": 1}),
}
# The texture axis a pattern's lines run along (textures.Paint.axis): wood grain and barrel
# staves run up a part, a house's siding runs level.
_AXIS = {"wood": 1, "planks": 1}
_AXIS_BY_CATEGORY = {("house", "planks"): 0}


@dataclass(frozen=True, eq=False)
class SynthObject:
    """One generated object: its finished parts (unit box) and everything its record says."""

    id: str
    category: str
    look: Look
    parts: list[Part]
    attributes: dict
    captions: list[str]
    main_share: float

    def record(self) -> dict:
        """The captions.jsonl row (docs/synth.md)."""
        return {"id": self.id, "captions": self.captions, "category": self.category,
                "colour": self.look.colour, "rgb": list(self.look.rgb), "pattern": self.look.pattern,
                "pattern_colour": self.look.second, "parts": [p.name for p in self.parts],
                "paints": {p.name: p.paint for p in self.parts},
                "attributes": {k: v.item() if isinstance(v, np.generic) else v for k, v in self.attributes.items()},
                "main_share": round(self.main_share, 3)}


def colour_choices(category: str, include_held_out: bool = False) -> list[str]:
    """The colours `category` is made in (without its held-out ones unless asked)."""
    return [c for c in STYLES[category][0] if include_held_out or (category, c) not in HELD_OUT]


def object_id(category: str, index: int) -> str:
    return f"{category}_{index:04d}"


def build_object(category: str, index: int, seed: int = 0, include_held_out: bool = False) -> SynthObject:
    """Object `index` (>= 0) of `category` for `seed` (>= 0): the same arguments give the same object."""
    if category not in GENERATORS:
        raise ValueError(f"unknown category {category!r} (known: {', '.join(CATEGORIES)})")
    geometry, words, paint = (np.random.default_rng([seed, CATEGORIES.index(category), index, s]) for s in (0, 2, 3))
    look = look_of(category, index, seed, include_held_out)
    specs, attributes = GENERATORS[category](geometry)
    done = assemble(specs, look, paint)
    captions = make_captions(category, done.look, attributes, {p.name: p.paint for p in done.parts}, words)
    return SynthObject(id=object_id(category, index), category=category, look=done.look, parts=done.parts,
                       attributes=attributes, captions=captions, main_share=done.main_share)


def look_of(category: str, index: int, seed: int = 0, include_held_out: bool = False) -> Look:
    """The colour and pattern object `index` of `category` gets (stream 1 alone: cheap). The
    pattern may still turn solid in `assemble` when it would hide the main colour. A held-out
    colour is drawn again from the others (unless included), so every other object is the same
    with and without `include_held_out`."""
    rng = np.random.default_rng([seed, CATEGORIES.index(category), index, 1])
    colours, patterns = STYLES[category]
    colour = _weighted(list(colours), colours, rng.random())
    spare = rng.random()  # always drawn, so that a redraw moves no later draw
    if not include_held_out and (category, colour) in HELD_OUT:
        colour = _weighted(colour_choices(category), colours, spare)
    pattern_names = list(patterns)
    weights = np.array([patterns[p] for p in pattern_names], np.float64)
    woody = [p for p in pattern_names if p in ("wood", "planks")]
    if colour == "brown" and woody:  # brown furniture and barrels are mostly bare wood
        weights[pattern_names.index(woody[0])] += 2.0 * weights.sum()
    pattern = pattern_names[int(rng.choice(len(pattern_names), p=weights / weights.sum()))]
    second = None
    if pattern in ("stripes", "spots"):
        options = CONTRAST[colour]
        # Toadstools have white spots; other spotted things vary.
        second = "white" if category == "mushroom" and colour != "white" else options[int(rng.integers(len(options)))]
    frequency = float(rng.uniform(*FREQUENCIES[pattern]))
    axis = _AXIS_BY_CATEGORY.get((category, pattern), _AXIS.get(pattern, 0))
    return Look(colour=colour, rgb=jitter(COLOURS[colour], rng), pattern=pattern, second=second,
                frequency=frequency, axis=axis)


def _weighted(names: list[str], weights: dict[str, float], u: float) -> str:
    """The name whose share of the cumulative weight holds `u` in [0, 1)."""
    w = np.array([weights[n] for n in names], np.float64)
    return names[min(int(np.searchsorted(np.cumsum(w) / w.sum(), u, side="right")), len(names) - 1)]
