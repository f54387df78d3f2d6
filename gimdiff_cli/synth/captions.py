"""Captions: four to eight per object, from varied templates over category synonyms, attribute
phrases and the main colour's name (now and then a synonym).

Every caption names the main colour (or, for bare brown wood, says "wooden") and a noun from
NOUNS[category]. Other colours appear only as the pattern's ("with white spots") or an accent
part's ("with a black top hat"), always after the main colour and the noun.
"""

from __future__ import annotations

import numpy as np

from gimdiff_cli.synth.palette import COLOURS, SYNONYMS

NUMBERS = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven", 8: "eight"}
# Words for accent paint keys (palette.FINISHES); colour names stand for themselves.
_FINISH_WORDS = {"tyre": "black", "brass": "brass", "metal": "metal", "wood": "wooden", "dark_wood": "dark wooden",
                 "terracotta": "red tiled", "slate": "grey slate", "cream": "cream", "cork": "cork", "brick": "brick"}
_PATTERN_ADJECTIVES = {"stripes": ("striped",), "spots": ("spotted", "polka-dot"), "checks": ("checkered",),
                       "wood": ("wooden",), "planks": ("wooden",), "bricks": ("brick",), "mottled": ("speckled",)}

# Every noun a caption of the category may use (tests check each caption has one).
NOUNS: dict[str, tuple[str, ...]] = {
    "chair": ("chair", "dining chair", "side chair", "stool", "bar stool", "seat"),
    "table": ("table", "coffee table", "dining table", "side table", "desk"),
    "mushroom": ("mushroom", "toadstool", "fungus", "mushrooms", "toadstools"),
    "mug": ("mug", "cup", "coffee mug", "coffee cup", "teacup"),
    "lamp": ("lamp", "desk lamp", "table lamp", "bedside lamp", "floor lamp", "standing lamp"),
    "tree": ("tree", "pine tree", "pine", "fir tree", "conifer", "christmas tree", "oak tree", "leafy tree"),
    "snowman": ("snowman", "snow man", "snow figure"),
    "rocket": ("rocket", "rocket ship", "spaceship", "space rocket"),
    "car": ("car", "automobile", "sedan", "vehicle", "van", "minivan", "truck", "pickup truck"),
    "house": ("house", "home", "cottage", "hut", "two-storey house"),
    "barrel": ("barrel", "cask", "keg", "drum"),
    "bottle": ("bottle", "glass bottle", "wine bottle", "beer bottle", "flask", "potion bottle"),
}


def colour_words(colour: str) -> tuple[str, ...]:
    """The words a caption may use for the main colour."""
    return (colour, *SYNONYMS[colour], *(("wooden",) if colour == "brown" else ()))


def make_captions(category: str, look, attributes: dict, paints: dict[str, str], rng: np.random.Generator) -> list[str]:
    """4-8 distinct captions (module docstring). look: assemble.Look; paints: part name -> paint key."""
    nouns, adjectives, features = _PHRASES[category](attributes, look, paints)
    pattern_adj = _PATTERN_ADJECTIVES.get(look.pattern, ())
    if look.second:
        features = features + [f"with {look.second} {look.pattern}"]

    def colour() -> str:  # the plain name four times in five
        words = SYNONYMS[look.colour]
        return words[int(rng.integers(len(words)))] if rng.random() < 0.2 else look.colour

    def one(seq):
        return seq[int(rng.integers(len(seq)))]

    templates = [
        lambda: f"a {colour()} {one(nouns)}",
        lambda: f"a {one(adjectives)} {colour()} {one(nouns)}" if adjectives else None,
        lambda: f"a {colour()} {one(nouns)} {one(features)}" if features else None,
        lambda: f"a {one(adjectives)} {colour()} {one(nouns)} {one(features)}" if adjectives and features else None,
        lambda: f"a {colour()} {one(pattern_adj)} {one(nouns)}" if pattern_adj else None,
        lambda: f"{colour()} {one(nouns)}",
        lambda: f"a 3D model of a {colour()} {one(nouns)}",
        lambda: f"a {one(nouns)} in {colour()}",
        lambda: _two_features(colour(), one(nouns), features, rng),
        lambda: f"a low-poly {colour()} {one(nouns)}",
        lambda: "a wooden " + one(nouns) if look.colour == "brown" and look.pattern in ("wood", "planks") else None,
    ]
    want = int(rng.integers(4, 9))
    out: list[str] = []
    first = f"a {look.colour} {nouns[0]}"  # always one caption with the plain words
    for k in [0, *rng.permutation(len(templates)).tolist(), *rng.integers(len(templates), size=12).tolist()]:
        text = first if not out else templates[k]()
        if text and not _repeats(text):
            text = _articles(" ".join(text.split()))
            if text not in out:
                out.append(text)
        if len(out) == want:
            break
    return out


def _two_features(colour: str, noun: str, features: list[str], rng: np.random.Generator) -> str | None:
    if len(features) < 2:
        return None
    a, b = rng.choice(len(features), 2, replace=False)
    return f"a {colour} {noun} {features[a]} and {features[b].removeprefix('with ')}"


_GLUE_WORDS = {"a", "an", "with", "and", "of", "in", "on", "the"}


def _repeats(text: str) -> bool:
    """Whether a content word comes twice ("a four-legged chair with four legs")."""
    words = [w for w in text.replace("-", " ").split() if w not in _GLUE_WORDS]
    return len(words) != len(set(words))


def _articles(text: str) -> str:
    """'a' before a vowel sound -> 'an' (the words here have no silent consonants)."""
    words = text.split(" ")
    for i, w in enumerate(words[:-1]):
        if w.lower() == "a" and words[i + 1][:1].lower() in "aeiou":
            words[i] = "an" if w == "a" else "An"
    return " ".join(words)


def _accent(paints: dict[str, str], part: str) -> str | None:
    key = paints.get(part)
    if key is None or key == "main":
        return None
    return key if key in COLOURS else _FINISH_WORDS.get(key)


def _chair(a, look, paints):
    n = NUMBERS[a["legs"]]
    if a["variant"] == "stool":
        nouns = ["stool", "stool", "bar stool" if a["seat_height"] > 0.6 else "seat"]
        return nouns, [f"{n}-legged", "round", "backless"], [f"with {n} legs", "without a backrest"]
    adjectives = ["four-legged"] + (["high-backed"] if a["back_height"] > 0.42 else ["low-backed"] if a["back_height"] < 0.34 else [])
    features = ["with four legs", "with a backrest"]
    legs = _accent(paints, "leg_0")
    if legs:
        features.append(f"with {legs} legs")
    return ["chair", "chair", "dining chair", "side chair"], adjectives, features


def _table(a, look, paints):
    nouns = ["table", "table"]
    if a["height_m"] < 0.55:
        nouns.append("coffee table")
    elif a["height_m"] > 0.68 and a["shape"] == "rectangular":
        nouns += ["dining table", "desk"]
    elif a["shape"] == "round" and a["width_m"] < 0.85:
        nouns.append("side table")
    adjectives = [a["shape"]] + (["low"] if a["height_m"] < 0.55 else ["large"] if a["width_m"] > 1.3 else [])
    features = ["on a single pedestal", "with a pedestal base"] if a["pedestal"] else [f"with {NUMBERS[a['legs']]} legs"]
    return nouns, adjectives, features


def _mushroom(a, look, paints):
    nouns = ["mushroom", "mushroom", "fungus"] + (["toadstool"] if look.pattern == "spots" else [])
    shape = {"flat": "flat-capped", "round": "domed", "tall": "bell-shaped"}[a["cap_shape"]]
    features = ["with a pale stem", f"with a {a['cap_shape']} cap"]
    if a["mushrooms"] > 1:
        more = a["mushrooms"] - 1
        features.append(f"with {NUMBERS[more]} smaller {'mushroom' if more == 1 else 'mushrooms'} beside it")
    return nouns, [shape], features


def _mug(a, look, paints):
    nouns = ["mug", "mug", "cup", "coffee mug", "coffee cup"] + (["teacup"] if a["saucer"] else [])
    adjectives = ["tall"] if a["aspect"] > 1.2 else ["short", "small"] if a["aspect"] < 0.85 else ["small"]
    features = ["with a handle"] + (["on a saucer"] if a["saucer"] else [])
    return nouns, adjectives, features


def _lamp(a, look, paints):
    floor = a["variant"] == "floor"
    nouns = ["lamp", "floor lamp", "standing lamp"] if floor else ["lamp", "desk lamp", "table lamp", "bedside lamp"]
    features = ["with a conical shade" if a["shade_taper"] < 0.75 else "with a drum shade" if a["shade_taper"] > 0.9 else "with a lampshade"]
    base = _accent(paints, "base")
    if base:
        features.append(f"with a {base} base")
    return nouns, ["tall" if floor else "small"], features


def _tree(a, look, paints):
    pine = a["variant"] == "pine"
    nouns = ["pine tree", "pine", "fir tree", "conifer", "tree"] if pine else ["tree", "leafy tree", "oak tree"]
    if pine and look.colour == "green":
        nouns.append("christmas tree")
    adjectives = {"orange": ["autumn"], "red": ["autumn"], "yellow": ["autumn"], "pink": ["blossoming"],
                  "white": ["snowy", "frosted"]}.get(look.colour, []) + (["tall"] if a["height_m"] > 6 else ["small"] if a["height_m"] < 4 else [])
    features = ["with a brown trunk", f"with {NUMBERS[a['foliage']]} tiers"] if pine else ["with a brown trunk", "with a round crown"]
    return nouns, adjectives, features


def _snowman(a, look, paints):
    features = ["with a carrot nose", f"made of {NUMBERS[a['balls']]} snowballs", "with coal eyes"]
    if a["hat"]:
        features.append(f"with a {_accent(paints, 'hat')} top hat")
    if a["arms"]:
        features.append("with stick arms")
    if a["scarf"]:
        features.append(f"with a {_accent(paints, 'scarf') or look.colour} scarf")
    return ["snowman", "snowman", "snow man", "snow figure"], ["cheerful", "little"], features


def _rocket(a, look, paints):
    features = [f"with {NUMBERS[a['fins']]} fins"]
    nose = _accent(paints, "nose")
    if nose:
        features.append(f"with a {nose} nose cone")
    if a["windows"]:
        features.append("with a porthole" if a["windows"] == 1 else f"with {NUMBERS[a['windows']]} portholes")
    if a["nozzle"]:
        features.append("with an engine nozzle")
    return ["rocket", "rocket", "rocket ship", "spaceship", "space rocket"], ["tall"] if a["height_m"] > 0.9 else ["toy"], features


def _car(a, look, paints):
    nouns = {"car": ["car", "car", "automobile", "sedan", "vehicle"], "van": ["van", "minivan", "vehicle"],
             "truck": ["truck", "pickup truck", "vehicle"]}[a["variant"]]
    features = [f"with {NUMBERS[a['wheels']]} wheels", "with black tyres", "with tinted windows"]
    return nouns, ["small"] if a["length_m"] < 4.0 else ["long"] if a["length_m"] > 5.0 else [], features


def _house(a, look, paints):
    nouns = ["house", "house", "home"] + (["two-storey house"] if a["storeys"] == 2 else ["cottage"] + (["hut"] if a["width_m"] < 7 else []))
    adjectives = ["small"] if a["storeys"] == 1 else ["tall"]
    roof = _accent(paints, "roof")
    features = [f"with {'a pyramid' if a['roof'] == 'pyramid' else 'a gabled'} roof", f"with {NUMBERS[a['windows']]} windows"
                if a["windows"] > 1 else "with a window", "with a front door"]
    if roof:
        features.append(f"with a {roof} roof")
    if a["chimney"]:
        features.append("with a chimney")
    return nouns, adjectives, features


def _barrel(a, look, paints):
    wooden = look.pattern == "planks"
    nouns = ["barrel", "barrel", "cask"] + (["keg"] if a["height_m"] < 0.9 else []) + ([] if wooden else ["drum"])
    return nouns, ["round", "bulging"] if a["bulge"] > 1.14 else ["round"], [f"with {NUMBERS[a['rings']]} metal rings", "bound with metal hoops"]


def _bottle(a, look, paints):
    nouns = ["bottle", "bottle", "glass bottle", {"wine": "wine bottle", "beer": "beer bottle", "flask": "flask"}[a["style"]]]
    if a["style"] == "flask":
        nouns.append("potion bottle")
    cap = _accent(paints, "cap")
    features = ["with a cork" if a["cap"] == "cork" else f"with a {cap} cap"]
    if a["label"]:
        features += ["with a label", f"with a {_accent(paints, 'label') or look.colour} label"]
    return nouns, ["tall"] if a["height_m"] > 0.28 else ["small"], features


_PHRASES = {"chair": _chair, "table": _table, "mushroom": _mushroom, "mug": _mug, "lamp": _lamp, "tree": _tree,
            "snowman": _snowman, "rocket": _rocket, "car": _car, "house": _house, "barrel": _barrel, "bottle": _bottle}
