"""Quality and speed of the embedded default model on prompts outside its training captions.

    python benchmarks/eval_default.py [--model BUNDLE] [--seeds 2] [--captions runs/default/synth/captions.jsonl]
                                      [--grid docs/images/default_model_grid.png] [--json OUT.json] [--no-speed]

For each prompt of PROMPTS (4 a category: the category's held-out colour, which `gimdiff synth`
never makes, and three paraphrases with words the caption templates do not use) and each seed:

- **category**: the generated object is compared with REFS_PER_CATEGORY `gimdiff synth` objects of
  every category (seed 1, which training never saw; held-out colours allowed, colour is not
  looked at): both normalised as `convert` does (bbox centre at the origin, longest side 1),
  2048 area-weighted surface samples each, the symmetric mean nearest-neighbour distance,
  minimised over 8 turns about Y (45 degrees apart). Right when the nearest reference has the
  prompt's category.
- **colour**: every chart pixel of the albedo atlas named by `synth.palette.classify` (the
  synth's own hue/value bins), weighted by the 3D area it stands for
  (`shape_metrics.pixel_areas`); the name covering most of the surface must be the prompt's
  colour (synonyms mapped by `synth.palette.SYNONYMS`). Until session 10 pixels were counted
  alike, which names a layout's colour wherever charts are not at one scale: slot layouts
  stretch each chart onto its slot (a barrel's thin hoops widened, its body shrunk), and even
  convert's packing widens thin charts (on the training data, barrels right by pixel count: 2 of
  30 in slots, 12 of 30 packed; by area 30 of 30 in both). That count is kept as `colour_pixels`.
- **valid**: a non-empty mesh whose GLB reloads in trimesh (and passes the Khronos validator with
  zero errors when node and tests/validator are installed).
- **parts**: parts per sample against the references' chart count, per category; for mugs, the
  share of samples with the handle as a part of its own (a part whose centre lies outside the
  body's radius).

Speed: `gimdiff generate "a red mushroom with white spots" -o x.glb` as a process (start to file
written), median of 3 after one untimed run, on the ONNX path (the default) and with --backend torch.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from _common import guidance_interval_arg, machine, table  # noqa: E402

# (prompt, category, colour). The first of each category is its held-out pair (synth.HELD_OUT).
PROMPTS = [
    ("a yellow chair", "chair", "yellow"), ("a blue chair for the kitchen", "chair", "blue"),
    ("a seat with a backrest, painted red", "chair", "red"), ("a little green chair to sit on", "chair", "green"),
    ("a red table", "table", "red"), ("a white kitchen table", "table", "white"),
    ("a desk painted blue", "table", "blue"), ("a small yellow table for the living room", "table", "yellow"),
    ("a blue mushroom", "mushroom", "blue"), ("a crimson toadstool from a fairy tale", "mushroom", "red"),
    ("a yellow forest mushroom", "mushroom", "yellow"), ("a wild purple fungus", "mushroom", "purple"),
    ("a green mug", "mug", "green"), ("a red cup for hot tea", "mug", "red"),
    ("a white mug for coffee", "mug", "white"), ("a blue ceramic mug", "mug", "blue"),
    ("an orange lamp", "lamp", "orange"), ("a green reading lamp", "lamp", "green"),
    ("a red light for the nightstand", "lamp", "red"), ("a white lamp with a lampshade", "lamp", "white"),
    ("a red tree", "tree", "red"), ("a green evergreen tree", "tree", "green"),
    ("a green tree from the forest", "tree", "green"), ("a yellow autumn tree", "tree", "yellow"),
    ("a pink snowman", "snowman", "pink"), ("a white snowman built in winter", "snowman", "white"),
    ("a frosty white snowman with a hat", "snowman", "white"), ("a blue snowman in the garden", "snowman", "blue"),
    ("a purple rocket", "rocket", "purple"), ("a white rocket ready for launch", "rocket", "white"),
    ("a red spacecraft", "rocket", "red"), ("a blue rocket flying to the moon", "rocket", "blue"),
    ("a green car", "car", "green"), ("a red sports car", "car", "red"),
    ("a blue family car", "car", "blue"), ("a yellow taxi", "car", "yellow"),
    ("a blue house", "house", "blue"), ("a red building with a roof", "house", "red"),
    ("a white family home with windows", "house", "white"), ("a yellow little cabin", "house", "yellow"),
    ("a yellow barrel", "barrel", "yellow"), ("a brown barrel for wine", "barrel", "brown"),
    ("a red oil barrel", "barrel", "red"), ("a blue storage barrel", "barrel", "blue"),
    ("an orange bottle", "bottle", "orange"), ("a green bottle of wine", "bottle", "green"),
    ("a blue water bottle", "bottle", "blue"), ("a brown bottle of beer", "bottle", "brown"),
]
# A second set, for choosing sampling settings without tuning them on the reported prompts.
VALIDATION_PROMPTS = [
    ("an armchair painted green", "chair", "green"), ("a white wooden seat with four legs", "chair", "white"),
    ("a dining table in brown wood", "table", "brown"), ("a green garden table", "table", "green"),
    ("a white mushroom growing in the woods", "mushroom", "white"), ("a brown toadstool with a wide cap", "mushroom", "brown"),
    ("a yellow cup to drink coffee from", "mug", "yellow"), ("a pink mug for breakfast", "mug", "pink"),
    ("a blue lamp standing on a desk", "lamp", "blue"), ("a yellow lamp that lights the room", "lamp", "yellow"),
    ("a tall brown tree", "tree", "brown"), ("an orange tree in the fall", "tree", "orange"),
    ("a snowman with a red scarf", "snowman", "white"), ("a jolly white snowman", "snowman", "white"),
    ("a green rocket ship", "rocket", "green"), ("an orange rocket on the launch pad", "rocket", "orange"),
    ("a white car on the road", "car", "white"), ("an orange little car", "car", "orange"),
    ("a green cottage", "house", "green"), ("a brown hut made of timber", "house", "brown"),
    ("a green barrel in the cellar", "barrel", "green"), ("a white barrel for rain water", "barrel", "white"),
    ("a red glass bottle", "bottle", "red"), ("a white milk bottle", "bottle", "white"),
]
REFS_PER_CATEGORY = 6
REF_SEED = 1          # not the training set's seed 0
POINTS = 2048
TURNS = 8
SPEED_PROMPT = "a red mushroom with white spots"


# -- shapes ------------------------------------------------------------------------------------


def normalised(points: np.ndarray) -> np.ndarray:
    """(N, 3) -> bbox centre at the origin, longest side 1 (as `gimdiff convert`)."""
    lo, hi = points.min(0), points.max(0)
    return (points - (lo + hi) / 2) / max(float((hi - lo).max()), 1e-9)


def surface_samples(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) area-weighted uniform samples of a triangle mesh."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(faces), n, p=area / area.sum())
    u, v = rng.random((2, n))
    flip = u + v > 1
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    t = tri[pick]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def turned(points: np.ndarray, k: int) -> np.ndarray:
    a = 2 * np.pi * k / TURNS
    c, s = np.cos(a), np.sin(a)
    return points @ np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])


def references() -> list[tuple[str, np.ndarray, int]]:
    """(category, normalised samples, charts) of REFS_PER_CATEGORY synth objects a category."""
    from gimdiff_cli.synth.categories import CATEGORIES, build_object

    out = []
    for category in CATEGORIES:
        for k in range(REFS_PER_CATEGORY):
            obj = build_object(category, k, seed=REF_SEED, include_held_out=True)
            offsets = np.cumsum([0] + [len(p.vertices) for p in obj.parts])
            v = np.concatenate([p.vertices for p in obj.parts])
            f = np.concatenate([p.faces + o for p, o in zip(obj.parts, offsets)])
            out.append((category, normalised(surface_samples(v, f, POINTS, k)), len(obj.parts)))
    return out


def nearest_category(points: np.ndarray, refs) -> tuple[str, float]:
    """The category of the nearest reference (symmetric mean NN distance, best turn about Y)."""
    from scipy.spatial import cKDTree

    trees = [cKDTree(turned(points, k)) for k in range(TURNS)]
    best = (None, np.inf)
    for category, q, _ in refs:
        qt = cKDTree(q)
        for k, tree in enumerate(trees):
            d = 0.5 * (qt.query(tree.data)[0].mean() + tree.query(q)[0].mean())
            if d < best[1]:
                best = (category, float(d))
    return best


# -- colour, validity, parts ---------------------------------------------------------------------


def dominant_colour(gim, by_area: bool = True) -> str:
    """The palette name covering most of the GIM's surface (by_area) or most of its mask pixels."""
    from gimdiff_cli.shape_metrics import pixel_areas
    from gimdiff_cli.synth.palette import COLOUR_NAMES, classify

    names = classify(gim.albedo[gim.mask])
    weights = pixel_areas(gim.xyz, gim.mask, gim.chart)[gim.mask] if by_area else None
    return COLOUR_NAMES[int(np.bincount(names, weights=weights, minlength=len(COLOUR_NAMES)).argmax())]


def colour_of_word(word: str) -> str:
    from gimdiff_cli.synth.palette import SYNONYMS

    return next((c for c, words in SYNONYMS.items() if word in words), word)


def handle_apart(mesh) -> bool:
    """A mug's handle as its own part: some part's centre lies outside the largest part's radius."""
    if len(mesh.parts) < 2:
        return False
    parts = sorted(mesh.parts, key=lambda p: len(p.faces), reverse=True)
    body = parts[0].vertices
    axis = (body.min(0) + body.max(0)) / 2
    radius = np.linalg.norm((body - axis)[:, [0, 2]], axis=1).max()
    return any(np.linalg.norm((p.vertices.mean(0) - axis)[[0, 2]]) > 0.8 * radius for p in parts[1:])


def glb_ok(data: bytes, folder: Path, name: str) -> tuple[bool, str]:
    import io

    import trimesh

    try:
        scene = trimesh.load(io.BytesIO(data), file_type="glb", force="scene")
    except Exception as e:  # trimesh raises many kinds
        return False, f"trimesh: {e}"
    if not scene.geometry or sum(len(g.faces) for g in scene.geometry.values()) == 0:
        return False, "empty scene"
    validator = ROOT / "tests" / "validator"
    node = shutil.which("node")
    if node and (validator / "node_modules" / "gltf-validator").is_dir():
        path = folder / f"{name}.glb"
        path.write_bytes(data)
        out = subprocess.run([node, str(validator / "validate.js"), str(path)], capture_output=True, text=True)
        report = json.loads(out.stdout.splitlines()[0])
        if report["errors"]:
            return False, f"validator: {report['messages'][:2]}"
    return True, ""


# -- speed ---------------------------------------------------------------------------------------


def process_seconds(model_args: list[str], repeats: int = 3) -> float:
    times = []
    # A user's shell sets no thread limits: drop the one-core setting of _common for the child.
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    with tempfile.TemporaryDirectory() as tmp:
        # One untimed run first: the first on a machine also optimises and caches onnxruntime's
        # graphs (runtime/onnx_session.py), which every later run reads.
        for i in range(repeats + 1):
            start = time.perf_counter()
            out = subprocess.run([sys.executable, "-m", "gimdiff_cli", "generate", SPEED_PROMPT, "-o",
                                  str(Path(tmp) / "x.glb"), *model_args], capture_output=True, text=True, env=env)
            if i:
                times.append(time.perf_counter() - start)
            if out.returncode:
                raise SystemExit(f"generate failed: {out.stderr[-500:]}")
    return statistics.median(times)


# -- the grid -----------------------------------------------------------------------------------


def picture_grid(rows: list[list[np.ndarray]]) -> np.ndarray:
    """Figure rows (H, W_i, 3) of equal height, several per line -> one image, white gaps."""
    gap = 8
    lines = []
    for figures in rows:
        line = figures[0]
        for f in figures[1:]:
            line = np.concatenate([line, np.full((line.shape[0], gap, 3), 255, np.uint8), f], 1)
        lines.append(line)
    width = max(line.shape[1] for line in lines)
    lines = [np.pad(line, ((0, gap), (0, width - line.shape[1]), (0, 0)), constant_values=255) for line in lines]
    return np.concatenate(lines, 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="bundle (default: the embedded ONNX form)")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. first-seed + seeds - 1")
    ap.add_argument("--steps", type=int)
    ap.add_argument("--guidance", type=float)
    ap.add_argument("--geometry-guidance", type=float, help="as generate's option (default: --guidance)")
    ap.add_argument("--guidance-interval", type=guidance_interval_arg, metavar="LOW,HIGH", help="as generate's option")
    ap.add_argument("--min-chart-pixels", type=int, help="as generate's option (default: one latent cell)")
    ap.add_argument("--smooth", type=int, help="iterations, as generate's option (default: the model's)")
    ap.add_argument("--captions", type=Path, help="training captions.jsonl: prompts found there are reported")
    ap.add_argument("--grid", type=Path, help="PNG: two samples' figure rows per category")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument("--prompts", type=int, help="only the first N prompts (a quick check)")
    ap.add_argument("--validation", action="store_true",
                    help="the validation prompts instead (for choosing settings; report the main set)")
    args = ap.parse_args()

    from exporters.glb import glb_bytes
    from gimdiff_cli.api import model_smoothing
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.mesh import extract_mesh
    from gimdiff_cli.models.default import default_model
    from gimdiff_cli.preview import gim_figure
    from gimdiff_cli.runtime import open_backend

    model = args.model or default_model("onnx")
    prompts = VALIDATION_PROMPTS if args.validation else PROMPTS
    if args.captions:
        seen = {c.lower() for line in args.captions.read_text().splitlines() if line.strip()
                for c in json.loads(line)["captions"]}
        clash = [p for p, _, _ in prompts if p.lower() in seen]
        print(f"prompts also in the training captions: {clash or 'none'}")
    refs = references()
    backend = open_backend(model)
    smoothing = model_smoothing(backend.settings.get("defaults", {}))
    if args.smooth is not None:
        smoothing["smooth"] = args.smooth
    samples, grid = [], collections.defaultdict(list)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for n, (prompt, category, colour) in enumerate(prompts[:args.prompts]):
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                gim = generate(backend, GenerateRequest(prompt=prompt, seed=seed, steps=args.steps, guidance=args.guidance,
                                                        geometry_guidance=args.geometry_guidance,
                                                        guidance_interval=args.guidance_interval,
                                                        min_chart_pixels=args.min_chart_pixels)).gims[0]
                mesh = extract_mesh(gim, **smoothing)
                row = {"prompt": prompt, "category": category, "colour": colour, "seed": seed,
                       "parts": len(mesh.parts), "faces": mesh.num_faces}
                if mesh.parts:
                    whole = mesh.merged().parts[0]
                    row["nearest"], row["distance"] = nearest_category(
                        normalised(surface_samples(whole.vertices.astype(np.float64), whole.faces, POINTS, seed)), refs)
                    row["valid"], row["problem"] = glb_ok(glb_bytes(mesh), Path(tmp), f"{n}_{seed}")
                    row["handle_apart"] = handle_apart(mesh) if category == "mug" else None
                else:
                    row.update(nearest=None, distance=None, valid=False, problem="no surface", handle_apart=False)
                row["dominant"] = dominant_colour(gim) if gim.mask.any() else None
                row["dominant_pixels"] = dominant_colour(gim, by_area=False) if gim.mask.any() else None
                row["category_ok"] = row["nearest"] == category
                row["colour_ok"] = row["dominant"] == colour_of_word(colour)
                row["colour_pixels_ok"] = row["dominant_pixels"] == colour_of_word(colour)
                samples.append(row)
                if args.grid and len(grid[category]) < 2 and n % 4 in (0, 1) and seed == 0:
                    grid[category].append(gim_figure(gim, size=128, mesh=mesh))
                print(f"{prompt!r} seed {seed}: {row['nearest']} ({'ok' if row['category_ok'] else 'wrong'}), "
                      f"{row['dominant']} ({'ok' if row['colour_ok'] else 'wrong'}), {row['parts']} parts",
                      file=sys.stderr, flush=True)
    elapsed = time.perf_counter() - start

    def share(key, rows):
        return sum(bool(r[key]) for r in rows) / max(1, len(rows))

    by_cat = collections.defaultdict(list)
    for r in samples:
        by_cat[r["category"]].append(r)
    ref_parts = collections.defaultdict(list)
    for c, _, k in refs:
        ref_parts[c].append(k)
    print(f"\n{len(samples)} samples on {model} in {elapsed:.0f} s ({machine()})\n")
    print(table(["category", "category right", "colour right", "valid GLB", "parts (median)", "reference parts"],
                [[c, f"{share('category_ok', rs):.0%}", f"{share('colour_ok', rs):.0%}", f"{share('valid', rs):.0%}",
                  statistics.median(r["parts"] for r in rs), statistics.median(ref_parts[c])]
                 for c, rs in by_cat.items()]))
    held = [] if args.validation else [r for r in samples if PROMPTS.index((r["prompt"], r["category"], r["colour"])) % 4 == 0]
    mugs = [r for r in samples if r["category"] == "mug"]
    summary = {"samples": len(samples), "category": share("category_ok", samples), "colour": share("colour_ok", samples),
               "colour_pixels": share("colour_pixels_ok", samples),
               "valid": share("valid", samples), "held_out_category": share("category_ok", held),
               "held_out_colour": share("colour_ok", held), "mug_handle_apart": share("handle_apart", mugs)}
    print("\n" + table(["measure", "value", "target"], [
        ["category right", f"{summary['category']:.1%}", ">= 80 %"], ["colour right", f"{summary['colour']:.1%}", ">= 80 %"],
        ["colour right, pixels counted unweighted (before session 10)", f"{summary['colour_pixels']:.1%}", ""],
        ["valid, non-empty GLB", f"{summary['valid']:.1%}", ">= 98 %"],
        ["held-out pairs: category / colour",
         f"{summary['held_out_category']:.0%} / {summary['held_out_colour']:.0%}" if held else "n/a", ""],
        ["mugs with the handle a part of its own", f"{summary['mug_handle_apart']:.0%}", ""]]))
    if not args.no_speed:
        model_args = ["--model", str(args.model)] if args.model else []
        summary["seconds_onnx"] = process_seconds(model_args)
        torch_model = ["--model", str(args.model.parent / "torch")] if args.model else []
        summary["seconds_torch"] = process_seconds([*torch_model, "--backend", "torch"])
        print("\n" + table(["path", "generate, process start to file (median of 3)", "target"], [
            ["ONNX (default)", f"{summary['seconds_onnx']:.2f} s", "<= 5 s"],
            ["torch", f"{summary['seconds_torch']:.2f} s", "<= 10 s"]]))
    if args.grid:
        from exporters.png import png_bytes

        rows = [grid[c] for c in by_cat if grid[c]]
        args.grid.parent.mkdir(parents=True, exist_ok=True)
        args.grid.write_bytes(png_bytes(picture_grid([r[i:i + 2] for r in rows for i in range(0, len(r), 2)])))
        print(f"\ngrid: {args.grid}")
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "samples": samples}, indent=1))


if __name__ == "__main__":
    main()
