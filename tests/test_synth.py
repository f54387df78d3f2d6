"""`gimdiff synth`: primitives, UV layout, colours, captions, held-out pairs, files, conversion.

Object-level checks read the GLB back with trimesh, so they test what training will see.
"""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from gimdiff_cli.cli import COMMANDS, main
from gimdiff_cli.cli.synth import CATEGORY_NAMES
from gimdiff_cli.convert.raster import rasterize_triangles
from gimdiff_cli.synth import (
    CATEGORIES,
    HELD_OUT,
    build_object,
    glb_bytes,
    plan,
    shapes,
    write_dataset,
)
from gimdiff_cli.synth.captions import NOUNS, colour_words
from gimdiff_cli.synth.categories import STYLES, colour_choices, look_of
from gimdiff_cli.synth.layout import face_areas, pack_islands
from gimdiff_cli.synth.palette import (
    COLOUR_NAMES,
    COLOURS,
    classify,
    colour_name,
    jitter,
    shade,
)
from gimdiff_cli.synth.writer import read_glb_parts

# Parts every object of a category has; numbered parts are checked against the attributes.
REQUIRED = {
    "chair": {"seat"}, "table": {"top"}, "mushroom": {"cap", "stem"}, "mug": {"body", "handle"},
    "lamp": {"base", "pole", "shade"}, "tree": {"trunk", "foliage_0"}, "snowman": {"body_0", "head", "nose"},
    "rocket": {"body", "nose", "fin_0"}, "car": {"body", "cabin", "wheel_0", "window_0"},
    "house": {"walls", "roof", "door", "window_0"}, "barrel": {"body", "ring_0"}, "bottle": {"body", "cap"},
}
COUNTED = {"chair": ("leg", "legs"), "rocket": ("fin", "fins"), "car": ("wheel", "wheels"), "barrel": ("ring", "rings"),
           "tree": ("foliage", "foliage"), "house": ("window", "windows")}
PER_CATEGORY = 4  # objects per category in the shared sample


@pytest.fixture(scope="module")
def sample():
    """{category: [(object, reloaded parts)]} for indices 0..PER_CATEGORY-1, seed 0."""
    out = {}
    for c in CATEGORIES:
        objs = [build_object(c, k) for k in range(PER_CATEGORY)]
        out[c] = [(o, read_glb_parts(glb_bytes(o))) for o in objs]
    return out


def _all(sample):
    return [pair for c in CATEGORIES for pair in sample[c]]


# --- primitives and layout ---------------------------------------------------------------------

PRIMITIVES = {
    "cylinder": lambda: shapes.cylinder(0.1, 1.0),
    "slab": lambda: shapes.box(1.4, 0.05, 0.8),
    "box": lambda: shapes.box(0.1, 1.0, 0.2),
    "sphere": lambda: shapes.sphere(1.0, 20, 10),
    "cone": lambda: shapes.cone(0.3, 1.0, bulge=0.3),
    "mug": lambda: shapes.lathe([(0, 0), (1, 0), (1.1, 2), (1.0, 2), (0.9, 0.2), (0, 0.2)], 24),
    "ring": lambda: shapes.lathe([(1, 0), (1.1, 0), (1.1, 0.2), (1, 0.2), (1, 0)]),
    "tube": lambda: shapes.tube(np.c_[np.cos(np.linspace(-2, 2, 9)), np.sin(np.linspace(-2, 2, 9)), np.zeros(9)], 0.2, (0, 0, 1)),
    "torus": lambda: shapes.tube(np.c_[np.cos(np.arange(12) * np.pi / 6), np.zeros(12), np.sin(np.arange(12) * np.pi / 6)], 0.2, (0, 1, 0), closed=True),
    "prism": lambda: shapes.prism([(0, 0), (1, 0), (1.2, 0.5), (0.1, 0.6)], 0.3),
    "mirrored": lambda: shapes.moved(shapes.box(1, 2, 3), shapes.rotation((1, 1, 0), 30), (1, -2, 1)),
}


def _welded(vertices, faces) -> trimesh.Trimesh:
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    return mesh


@pytest.mark.parametrize("name", sorted(PRIMITIVES))
def test_primitives_are_closed_outward_and_uv_counter_clockwise(name):
    s = PRIMITIVES[name]()
    mesh = _welded(s.vertices, s.faces)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    # Counter-clockwise UVs on outward faces: the converter needs to mirror no chart.
    assert (face_areas(s.uv, s.faces) > 0).all()


def test_lathe_volume_and_islands():
    s = shapes.cylinder(1.0, 2.0, segments=64)
    polygon = 0.5 * 64 * np.sin(2 * np.pi / 64)  # the area of the 64-gon of radius 1
    assert _welded(s.vertices, s.faces).volume == pytest.approx(2.0 * polygon, rel=1e-9)
    assert s.num_islands == 1  # the small caps hang off the band
    assert shapes.sphere().num_islands == 2  # two hemispheres
    assert shapes.cylinder(0.5, 0.04).num_islands == 2  # a flat disc: rim joins one cap, the other apart


def _overlap_pixels(uv: np.ndarray, faces: np.ndarray, size: int = 256) -> int:
    """Pixel centres covered by two UV triangles (exact top-left rule: shared edges count once)."""
    tri = uv[faces] * size
    tri[..., 1] = size - tri[..., 1]
    return int((rasterize_triangles(tri, size, size).coverage > 1).sum())


def test_pack_islands_is_inside_the_square_equal_area_and_overlap_free():
    s = shapes.merge([PRIMITIVES[n]() for n in ("cylinder", "sphere", "slab", "mug")])
    uv, scale = pack_islands(s)
    assert uv.min() >= 0 and uv.max() <= 1
    assert _overlap_pixels(uv, s.faces) == 0
    # One scale for every island: UV area = scale^2 x surface area, island by island.
    island = s.island[s.faces[:, 0]]
    a3 = np.bincount(island, face_areas(s.vertices, s.faces))
    a2 = np.bincount(island, face_areas(uv, s.faces))
    np.testing.assert_allclose(a2, scale ** 2 * a3, rtol=1e-9)
    # The overlap test can fail: stack an island on another.
    shifted = uv.copy()
    shifted[s.island == 1] += uv[s.island == 0].mean(axis=0) - uv[s.island == 1].mean(axis=0)
    assert _overlap_pixels(shifted, s.faces) > 0


# --- colours -----------------------------------------------------------------------------------

def test_classifier_keeps_names_under_jitter_and_pattern_shading():
    rng = np.random.default_rng(0)
    for name, rgb in COLOURS.items():
        variants = np.array([jitter(rgb, rng) for _ in range(50)])
        for factor in (0.75, 0.84, 1.0, 1.1):  # the shading range textures.py promises
            shaded = np.round(shade((1, 1, 1), factor) * variants / 1.0).clip(0, 255).astype(np.uint8)
            assert (classify(shaded) == COLOUR_NAMES.index(name)).all(), (name, factor)
    assert colour_name((250, 250, 250)) == "white" and colour_name((120, 75, 40)) == "brown"


# --- objects -----------------------------------------------------------------------------------

def test_cli_list_matches_the_registry():
    assert CATEGORY_NAMES == CATEGORIES and COMMANDS["synth"] == "gimdiff_cli.cli.synth:synth"
    assert list(COMMANDS) == sorted(COMMANDS)


def test_every_category_builds_its_parts(sample):
    for c in CATEGORIES:
        for obj, parts in sample[c]:
            names = [p.name for p in obj.parts]
            assert set(parts) == set(names) and len(set(names)) == len(names), obj.id
            assert REQUIRED[c] <= set(names), (obj.id, names)
            if c in COUNTED:
                prefix, key = COUNTED[c]
                assert sum(n.startswith(prefix + "_") for n in names) == obj.attributes[key], (obj.id, names)
            assert sum(len(p.faces) for p in obj.parts) <= 4000, obj.id
    chairs = [o for o, _ in sample["chair"] if o.attributes["variant"] == "chair"]
    assert all("back" in [p.name for p in o.parts] for o in chairs)


def test_deterministic_and_independent_of_count(tmp_path):
    a, b = build_object("car", 3), build_object("car", 3)
    assert glb_bytes(a) == glb_bytes(b) and a.captions == b.captions
    assert glb_bytes(build_object("car", 3, seed=1)) != glb_bytes(a)
    write_dataset(plan("lamp", 2), tmp_path / "two")
    write_dataset(plan("lamp", 3), tmp_path / "three")
    for k in range(2):
        assert (tmp_path / "two" / f"lamp_{k:04d}.glb").read_bytes() == (tmp_path / "three" / f"lamp_{k:04d}.glb").read_bytes()


def test_objects_fit_the_unit_box(sample):
    for obj, parts in _all(sample):
        v = np.concatenate([p[0] for p in parts.values()])
        assert np.abs(v).max() <= 0.5 + 1e-6, obj.id
        assert (v.max(axis=0) - v.min(axis=0)).max() == pytest.approx(1.0, abs=1e-6), obj.id


def test_parts_are_consistently_wound_and_closed(sample):
    for obj, parts in _all(sample):
        for name, (v, f, _, _) in parts.items():
            mesh = _welded(v, f)
            assert mesh.is_winding_consistent, (obj.id, name)
            if name != "label":  # a bottle's label is an open band
                assert mesh.is_watertight and mesh.volume > 0, (obj.id, name)


def test_uv_islands_inside_square_without_overlap_or_stretch(sample):
    for obj, parts in _all(sample):
        for name, (v, f, uv, tex) in parts.items():
            assert uv.min() >= 0 and uv.max() <= 1, (obj.id, name)
            a2, a3 = face_areas(uv, f), face_areas(v, f)
            assert (a2 > 1e-12).all(), (obj.id, name)  # no zero-area (or mirrored) UV triangle
            assert _overlap_pixels(uv, f) == 0, (obj.id, name)
            # Equal-area islands: 90 % of the surface within a factor 3 of the part's texel density.
            ratio = a2 / a3
            order = np.argsort(ratio)
            cum = np.cumsum(a3[order]) / a3.sum()
            lo, hi = ratio[order][np.searchsorted(cum, 0.05)], ratio[order][np.searchsorted(cum, 0.95)]
            assert hi / lo < 3.0 ** 2, (obj.id, name, hi / lo)
            assert 64 <= tex.shape[0] <= 128 and tex.shape[0] == tex.shape[1], (obj.id, name)


def test_main_colour_dominates_the_albedo(sample):
    for obj, parts in _all(sample):
        hit = total = 0.0
        for v, f, uv, tex in parts.values():
            size = tex.shape[0]
            c = uv[f].mean(axis=1)
            texel = tex[np.clip(((1 - c[:, 1]) * size).astype(int), 0, size - 1), np.clip((c[:, 0] * size).astype(int), 0, size - 1)]
            area = face_areas(v, f)
            hit += area[classify(texel) == COLOUR_NAMES.index(obj.look.colour)].sum()
            total += area.sum()
        assert hit / total >= 0.5, (obj.id, obj.look, hit / total)
        assert colour_name(obj.look.rgb) == obj.look.colour


def test_captions_name_colour_and_category(sample):
    for obj, _ in _all(sample):
        assert 4 <= len(obj.captions) <= 8 and len(set(obj.captions)) == len(obj.captions), obj.id
        for text in obj.captions:
            assert any(w in text for w in colour_words(obj.look.colour)), (obj.id, text)
            assert any(n in text for n in NOUNS[obj.category]), (obj.id, text)
    # The plain colour word dominates; synonyms appear now and then.
    words = [t for o, _ in _all(sample) for t in o.captions]
    plain = sum(o.look.colour in t for o, _ in _all(sample) for t in o.captions)
    assert 0.6 < plain / len(words) < 1.0


def test_held_out_pairs_only_with_the_flag():
    assert {c for c, _ in HELD_OUT} == set(CATEGORIES)
    for category, colour in HELD_OUT:
        assert colour in STYLES[category][0] and colour not in colour_choices(category)
        seen = {look_of(category, k).colour for k in range(300)}
        assert colour not in seen, (category, colour)
        assert colour in {look_of(category, k, include_held_out=True).colour for k in range(300)}
    # Objects that draw no held-out colour are the same either way.
    for k in range(50):
        with_flag = look_of("car", k, include_held_out=True)
        if with_flag.colour != "green":
            assert look_of("car", k) == with_flag


def test_cli_writes_glbs_and_rewrites_captions(tmp_path):
    from gimdiff_cli.convert.batch import load_captions

    out = tmp_path / "set"
    runner = CliRunner()
    result = runner.invoke(main, ["synth", "mushroom", "-n", "3", "-o", str(out), "--seed", "2"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["captions.jsonl", "mushroom_0000.glb", "mushroom_0001.glb", "mushroom_0002.glb"]
    rows = [json.loads(line) for line in (out / "captions.jsonl").read_text().splitlines()]
    assert [r["id"] for r in rows] == ["mushroom_0000", "mushroom_0001", "mushroom_0002"]
    assert {"captions", "category", "colour", "rgb", "pattern", "parts", "attributes"} <= set(rows[0])
    assert set(load_captions(out / "captions.jsonl")) == {r["id"] for r in rows}
    first = (out / "mushroom_0000.glb").read_bytes()
    n = struct.unpack("<I", first[12:16])[0]
    gltf = json.loads(first[20:20 + n])
    assert {i["mimeType"] for i in gltf["images"]} == {"image/png"} and len(gltf["materials"]) == len(rows[0]["parts"])
    assert runner.invoke(main, ["synth", "mushroom", "-n", "1", "-o", str(out), "--seed", "2"]).exit_code == 0
    assert len((out / "captions.jsonl").read_text().splitlines()) == 1
    assert (out / "mushroom_0000.glb").read_bytes() == first
    bad = runner.invoke(main, ["synth", "spoon", "-o", str(out)])
    assert bad.exit_code == 2 and "chair, table" in bad.output
    assert runner.invoke(main, ["synth", "mug", "-n", "0", "-o", str(out)]).exit_code == 2


@pytest.mark.parametrize("category", ["chair", "mug", "snowman", "car", "house", "bottle"])
def test_converts_at_training_resolution(tmp_path, category):
    from gimdiff_cli.convert.pipeline import convert_mesh

    obj = build_object(category, 1)
    path = tmp_path / f"{obj.id}.glb"
    path.write_bytes(glb_bytes(obj))
    report = convert_mesh(path, resolution=64).report
    assert report["charts"] >= len(obj.parts)
    # Every chart from our own UVs, none mirrored or re-unwrapped, none lost at 64 px.
    assert report["charts_xatlas"] == 0 and report["charts_mirrored"] == 0 and report["charts_reunwrapped"] == 0
    assert report["charts_too_small"] == 0 and not report["warnings"]


def test_glbs_pass_the_khronos_validator(tmp_path, sample, gltf_validate):
    paths = []
    for c in CATEGORIES:
        obj = sample[c][0][0]
        paths.append(tmp_path / f"{obj.id}.glb")
        paths[-1].write_bytes(glb_bytes(obj))
    for report in gltf_validate(*paths):
        assert report["errors"] == 0 and report["warnings"] == 0, report
