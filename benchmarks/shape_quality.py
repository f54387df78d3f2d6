"""Shape quality of a model's objects: generative metrics and mesh statistics per category.

    python benchmarks/shape_quality.py [--model BUNDLE] [--per-category 12] [--categories chair,table]
        [--points 2048] [--work DIR] [--json OUT.json] [--grid OUT.png] [--no-roundtrip]
        [--steps N] [--guidance G] [--geometry-guidance G] [--chart-gap 2] [--validation] [--extract key=value ...]
        [--slots TEMPLATES.json]

Three sets of objects per category, n of each (--per-category):
- **references**: fresh `gimdiff synth` objects, seed REF_SEED. Synth draws object k of category c
  from numpy Generators seeded [seed, c, k, stream] (synth/categories.py build_object), and the
  default model's training set is `plan("all", 150)` at seed 0 (train/default_data.py), so any
  seed other than 0 gives seed sequences training never used, whatever k. Their point clouds come
  from the synth meshes themselves; their GIMs (converted at the model's resolution) give the
  mask component count and the round trip's input.
- **floor**: a second, disjoint set (seed FLOOR_SEED), converted at the model's resolution as
  `gimdiff convert` does and extracted with `extract_mesh`: what a perfect model of the training
  data would score at this resolution, scored against the references exactly as the samples are.
- **ideal**: the floor's objects as synth made them, unconverted: what a perfect sampler of the
  synth distribution scores against n references (COV about 60 %, 1-NNA about 45-50 %, session
  20), the finite-sample limit of the set metrics; the floor's distance from it is what the
  representation (conversion at the model's resolution, extraction) costs.
- **samples**: the model's generations for prompts outside the training captions
  (benchmarks/eval_default.py's reported prompts, never its validation ones), n a category, sample
  j from prompt j mod P (P prompts a category: 4 reported, 2 validation), prompt i's samples drawn
  from seed SAMPLE_SEED + i, extracted with the same settings as the floor. A seed per prompt, so
  that no two samples start from the same noise: the set metrics assume independent draws, and
  two paraphrases sampled from one noise come out near-copies (session 19: same-noise pairs 1.2-35
  times closer than other pairs in 9 of 12 categories), which a shared seed turned into P copies of
  n / P shapes. `--shared-noise` gives the protocol of sessions 5-18 (every prompt at SAMPLE_SEED).

Point clouds: `--points` area-uniform samples (seeded), bbox centre at 0, longest side 1; Chamfer
with squared distances (PointFlow). 1-NNA (50 % ideal), COV (higher is better) and MMD (Chamfer x
1e3, lower is better) per category (gimdiff_cli/shape_metrics.py), and the spread: the mean
Chamfer between two samples over that between two references (1 ideal; a model that makes one
shape a category scores near 0, which COV and 1-NNA would confuse with poor fidelity). Mesh statistics on the
normalised mesh: speck share (area in pieces under 1 % of the object), long-face share (area in
faces with an edge over 0.1), mean angle between adjacent faces' normals, mask components; and
on the point cloud (references too) the detached share: points in pieces apart in space from the
largest one (`shape_metrics.detached_share`: a shade floating over its pole, a trunk under its
crown), which Chamfer on a few thousand points hardly sees.

Round trip (torch bundle; the default ONNX model's torch form): the references' GIMs as training
feeds them to the VAEs, encoded to the posterior mean and decoded (no latent scaling), turned back
into GIMs as generation does; position error in neighbour spacings, mask IoU, face angle and
long-face share against the input's, and the albedo VAE's error in /255 inside the mask.

`--validation` samples eval_default.py's validation prompts against references and a floor of
their own (synth seeds VALIDATION_SEEDS), for choosing sampling and extraction settings; the
reported run then uses neither.

A model trained on slot layouts (convert/slots.py; `default_data --layout slots` writes the
templates to runs/default/gims_slots/slots.json) gets references and floor converted at 4x the
resolution and laid out with the training set's templates, so that the floor, the mask components
and the round trip are those of the representation the model learned. The templates are the ones
its model card names (a bundle made by `python -m gimdiff_cli.models.default` carries them), or
`--slots TEMPLATES.json`.

References and floor are cached under --work (or a temporary folder) and reused.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import guidance_interval_arg, machine, table  # noqa: E402  (sets one thread per library before numpy)

import numpy as np  # noqa: E402

from gimdiff_cli import shape_metrics as sm  # noqa: E402
from gimdiff_cli.api import MeshOptions, model_smoothing  # noqa: E402

REF_SEED = 1      # synth seed of the references (training used seed 0 only)
FLOOR_SEED = 2    # synth seed of the floor set: disjoint from both
VALIDATION_SEEDS = (3, 4)  # --validation: references and floor of their own, so that settings chosen there never see the reported ones
SAMPLE_SEED = 0   # generation seed: prompt i of a category draws its samples from SAMPLE_SEED + i
# As `gimdiff generate` extracts by default (api.MeshOptions); smoothing comes from the model's defaults.
DEFAULT_EXTRACT = {k: v for k, v in MeshOptions().extract_kwargs().items() if k not in ("smooth", "smooth_radius")}
GRID_SAMPLES = 5


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def parse_extract(pairs: list[str]) -> dict:
    """`key=value` pairs -> extract_mesh keyword arguments over DEFAULT_EXTRACT (values as JSON,
    else strings; `none` is None). The one place the extraction settings are built."""
    out = dict(DEFAULT_EXTRACT)
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"--extract {pair!r}: want key=value")
        try:
            out[key] = None if value.lower() in ("none", "null") else json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


# -- data ---------------------------------------------------------------------------------------


def synth_set(work: Path, seed: int, categories: list[str], n: int, resolution: int,
              gap: int = 2) -> dict[str, list[tuple[Path, Path]]]:
    """Synth objects 0..n-1 of each category at `seed`, converted at `resolution` with `gap`
    empty pixels between charts (both reused when present) -> category -> [(GLB, GIM npz)]."""
    from gimdiff_cli.convert.batch import read_manifest, run_batch
    from gimdiff_cli.synth.categories import object_id
    from gimdiff_cli.synth.writer import write_dataset

    suffix = "" if gap == 2 else f"_gap{gap}"
    synth, gims = work / f"synth_seed{seed}", work / f"synth_seed{seed}_gims{resolution}{suffix}"
    jobs = [(c, k) for c in categories for k in range(n)]
    missing = [j for j in jobs if not (synth / f"{object_id(*j)}.glb").is_file()]
    if missing:
        log(f"synth seed {seed}: {len(missing)} objects -> {synth}")
        write_dataset(missing, synth, seed=seed)
    run_batch(synth, gims, resolution=resolution, workers=1, gap=gap)
    rows = read_manifest(gims)
    out = {}
    for c in categories:
        out[c] = []
        for k in range(n):
            name = object_id(c, k)
            row = rows.get(f"{name}.glb", {})
            if row.get("status") != "ok":
                raise RuntimeError(f"{synth / name}.glb did not convert: {row.get('reason')}")
            out[c].append((synth / f"{name}.glb", gims / f"{name}.npz"))
    return out


def slotted_set(work: Path, seed: int, categories: list[str], n: int, resolution: int,
                templates: Path) -> dict[str, list[tuple[Path, Path]]]:
    """`synth_set` converted at SLOT_SOURCE_FACTOR x `resolution`, then laid out with the slot
    templates in `templates` (laid out afresh each run: the templates may have changed)."""
    from gimdiff_cli.convert.slots import load_templates, slot_folder
    from gimdiff_cli.train.default_data import SLOT_SOURCE_FACTOR, category_of

    high = resolution * SLOT_SOURCE_FACTOR
    sets = synth_set(work, seed, categories, n, high)
    out = work / f"synth_seed{seed}_slots{resolution}"
    slot_folder(work / f"synth_seed{seed}_gims{high}", out, category_of, resolution, templates=load_templates(templates))
    return {c: [(glb, out / npz.name) for glb, npz in items] for c, items in sets.items()}


def soup(mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MeshParts -> (vertices (V, 3), faces (F, 3), part (F,)) of all parts together."""
    if not mesh.parts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    offsets = np.cumsum([0] + [len(p.vertices) for p in mesh.parts])
    v = np.concatenate([p.vertices for p in mesh.parts]).astype(np.float64)
    f = np.concatenate([p.faces.astype(np.int64) + o for p, o in zip(mesh.parts, offsets)])
    part = np.concatenate([np.full(len(p.faces), k) for k, p in enumerate(mesh.parts)])
    return v, f, part


def cloud(vertices: np.ndarray, faces: np.ndarray, points: int, seed: int) -> np.ndarray | None:
    """Normalised surface samples, or None for a surface without area."""
    try:
        return sm.normalise_points(sm.sample_surface(vertices, faces, points, seed))
    except ValueError:
        return None


def score_gim(gim, settings: dict, points: int, seed: int) -> tuple[np.ndarray | None, dict, object]:
    """A GIM -> (point cloud, mesh statistics + mask components, mesh)."""
    from gimdiff_cli.mesh import extract_mesh

    mesh = extract_mesh(gim, **settings)
    v, f, part = soup(mesh)
    stats = sm.mesh_statistics(v, f, part) if len(f) else {"speck": math.nan, "long": math.nan, "angle": math.nan}
    stats["components"] = sm.mask_components(gim.mask)
    points = cloud(v, f, points, seed)
    stats["detached"] = detached(points)
    return points, stats, mesh


def detached(points: np.ndarray | None) -> float:
    return math.nan if points is None else sm.detached_share(points)


# -- the three sets -----------------------------------------------------------------------------


def references(sets, points: int) -> dict:
    from gimdiff_cli.convert.load import load_mesh
    from gimdiff_cli.gim import load_gim

    out = {}
    for c, items in sets.items():
        clouds, comps = [], []
        for k, (glb, npz) in enumerate(items):
            corners = load_mesh(glb).corners
            clouds.append(cloud(corners.reshape(-1, 3), np.arange(3 * len(corners)).reshape(-1, 3), points, k))
            comps.append(sm.mask_components(load_gim(npz).mask))
        out[c] = {"clouds": clouds, "stats": [{"components": n, "detached": detached(x)} for n, x in zip(comps, clouds)],
                  "glb": [g for g, _ in items]}
    return out


def floor(sets, settings: dict, points: int) -> dict:
    from gimdiff_cli.gim import load_gim

    out = {}
    for c, items in sets.items():
        res = [score_gim(load_gim(npz), settings, points, k) for k, (_, npz) in enumerate(items)]
        out[c] = {"clouds": [r[0] for r in res], "stats": [r[1] for r in res]}
    return out


def prompts_for(category: str, validation: bool = False) -> list[str]:
    """The reported prompts of eval_default.py for `category`, or (validation) its validation
    prompts, the ones settings are chosen on; the two sets share none."""
    from eval_default import PROMPTS, VALIDATION_PROMPTS

    return [p for p, c, _ in (VALIDATION_PROMPTS if validation else PROMPTS) if c == category]


def sample_seed(prompt_index: int, shared_noise: bool = False, base: int = SAMPLE_SEED) -> int:
    """The seed of a category's prompt_index-th prompt's samples (module docstring)."""
    return base if shared_noise else base + prompt_index


def samples(backend, categories: list[str], n: int, gen: dict, settings: dict, points: int, timing: dict,
            validation: bool = False, shared_noise: bool = False, seed: int = SAMPLE_SEED) -> dict:
    from gimdiff_cli.generate import GenerateRequest, generate

    out = {}
    for c in categories:
        prompts = prompts_for(c, validation)
        t = time.perf_counter()
        gims = [None] * n
        for i, prompt in enumerate(prompts):
            slots = list(range(i, n, len(prompts)))
            if not slots:
                continue
            prompt_seed = sample_seed(i, shared_noise, seed)
            req = GenerateRequest(prompt=prompt, num_samples=len(slots), seed=prompt_seed, **gen)
            for j, gim in zip(slots, generate(backend, req).gims):
                gims[j] = (prompt, gim, prompt_seed)
        timing["generate"] += time.perf_counter() - t
        t = time.perf_counter()
        res = [score_gim(gim, settings, points, j) for j, (_, gim, _) in enumerate(gims)]
        timing["extract and statistics"] += time.perf_counter() - t
        out[c] = {"clouds": [r[0] for r in res], "stats": [r[1] for r in res], "meshes": [r[2] for r in res],
                  "prompts": [p for p, _, _ in gims], "seeds": [s for _, _, s in gims]}
        log(f"samples: {c} done ({n})")
    return out


def filled(clouds, points: int) -> list[np.ndarray]:
    """Clouds with a stand-in (one point at the origin, `points` times) for a shape without surface."""
    blank = np.zeros((points, 3))
    return [blank if x is None else x for x in clouds]


def set_scores(s_clouds, r_clouds, points: int, d_rr: np.ndarray | None = None) -> dict:
    """Generative metrics (`d_rr`: the references' own Chamfer matrix, if known)."""
    return {**sm.set_metrics(filled(s_clouds, points), filled(r_clouds, points), d_rr),
            "empty": sum(x is None for x in s_clouds)}


def summary(stats: list[dict]) -> dict:
    """Per-object statistics -> their means over the objects that have them (NaN where none does)."""
    return {k: float(np.nanmean([s[k] for s in stats])) if any(np.isfinite(s[k]) for s in stats) else math.nan
            for k in stats[0]}


# -- round trip ---------------------------------------------------------------------------------


def roundtrip(bundle_path: Path, sets, settings: dict) -> dict:
    """Geometry and albedo VAE round trips of the references' GIMs, per category (module docstring)."""
    import torch

    from gimdiff_cli.generate import to_gim
    from gimdiff_cli.gim import load_gim
    from gimdiff_cli.mesh import extract_mesh
    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.train.data import unrotated_arrays

    bundle = load_bundle(bundle_path)
    azimuth = bundle.index.get("geometry", {}).get("azimuth", "cossin")
    resolution = int(bundle.index.get("defaults", {}).get("resolution", 64))
    out = {}
    for c, items in sets.items():
        arrays = [unrotated_arrays(npz, resolution, azimuth) for _, npz in items]
        geometry = torch.from_numpy(np.stack([g for g, _ in arrays]))
        albedo = torch.from_numpy(np.stack([a for _, a in arrays]))
        with torch.no_grad():
            g_rt = bundle.geometry_vae.decode(bundle.geometry_vae.encode(geometry).latent_dist.mean).sample
            a_rt = bundle.albedo_vae.decode(bundle.albedo_vae.encode(albedo).latent_dist.mean).sample
        g_rt = g_rt.float().permute(0, 2, 3, 1).numpy()
        a_rt = np.clip(a_rt.float().permute(0, 2, 3, 1).numpy(), -1, 1)
        rows = []
        for k, (_, npz) in enumerate(items):
            g_in = arrays[k][0].transpose(1, 2, 0)
            a_in = arrays[k][1].transpose(1, 2, 0)
            a_u8 = np.clip((a_in + 1.0) * 127.5 + 0.5, 0, 255).astype(np.uint8)
            truth = to_gim(a_u8, g_in, azimuth, meta={})
            back = to_gim(a_u8, g_rt[k], azimuth, meta={})
            source = load_gim(npz)
            chart = source.chart if source.chart.shape == truth.mask.shape else truth.chart
            spacing = sm.neighbour_spacing(truth.xyz, truth.mask, chart)
            both = truth.mask & back.mask
            err = np.linalg.norm(truth.xyz[both] - back.xyz[both], axis=1).mean() if both.any() else math.nan
            st_t = sm.mesh_statistics(*soup(extract_mesh(truth, **settings)))
            vb, fb, pb = soup(extract_mesh(back, **settings))
            st_b = sm.mesh_statistics(vb, fb, pb) if len(fb) else {"angle": math.nan, "long": math.nan}
            inside = truth.mask
            rows.append({"position": float(err / spacing), "iou": sm.mask_iou(truth.mask, back.mask),
                         "angle": st_b["angle"], "angle_gt": st_t["angle"],
                         "long": st_b["long"], "long_gt": st_t["long"],
                         "albedo": float(np.abs(a_rt[k] - a_in)[inside].mean() * 127.5)})
        out[c] = summary(rows)
        log(f"round trip: {c} done")
    return out


# -- output -------------------------------------------------------------------------------------


def pct(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{100 * x:.1f}%"


def num(x: float, digits: int = 2) -> str:
    return "-" if not np.isfinite(x) else f"{x:.{digits}f}"


COMPONENT_TOLERANCE = 0.1  # issue 14: a category's mean mask components within 10 % of the references'


def components_within(results: dict) -> dict[str, int]:
    """Per set ("samples", "floor"), how many categories' mean mask components lie within
    COMPONENT_TOLERANCE of their references' mean. The floor's count is what a perfect model of the
    training data scores at this sample size: two sets of fresh objects differ by that much."""
    return {name: sum(abs(r[name]["components"] / r["references"]["components"] - 1) <= COMPONENT_TOLERANCE
                      for r in results.values() if r["references"]["components"] > 0)
            for name in ("samples", "floor")}


HEADER = ["set", "1-NNA", "COV", "MMD (CD x 1e3)", "spread", "speck share", "long-face share", "face angle (deg)",
          "mask components", "detached share"]


def rows_for(entry: dict) -> list[list]:
    rows = []
    for name in ("samples", "floor", "ideal"):
        e = {k: math.nan for k in ("speck", "long", "angle")} | entry[name]
        rows.append([name, pct(e["1-NNA"]), pct(e["COV"]), num(1e3 * e["MMD"]), num(e["spread"]), pct(e["speck"]), pct(e["long"]),
                     num(e["angle"], 1), num(e["components"], 1), pct(e["detached"])])
    r = entry["references"]
    rows.append(["references", "", "", "", "", "", "", "", num(r["components"], 1), pct(r["detached"])])
    return rows


def grid_picture(refs: dict, samp: dict, size: int = 128) -> np.ndarray:
    """One row per category: a reference (left, after a gap) then GRID_SAMPLES samples, clay renders."""
    from PIL import Image, ImageDraw

    from gimdiff_cli.convert.load import load_mesh
    from gimdiff_cli.render import render, soup_from_mesh_parts, soup_from_source

    blank = np.full((size, size, 3), 245, np.uint8)
    rows = []
    for c in samp:
        label = Image.new("RGB", (size, size), (255, 255, 255))
        ImageDraw.Draw(label).text((8, size // 2 - 6), c, fill=(0, 0, 0))
        panels = [np.asarray(label), render(soup_from_source(load_mesh(refs[c]["glb"][0])), size, textured=False),
                  np.full((size, 12, 3), 255, np.uint8)]
        for mesh in samp[c]["meshes"][:GRID_SAMPLES]:
            panels.append(render(soup_from_mesh_parts(mesh), size, textured=False) if mesh.parts else blank)
        panels += [blank] * (GRID_SAMPLES + 3 - len(panels))
        rows.append(np.concatenate(panels, axis=1))
    return np.concatenate(rows, axis=0)


def roundtrip_model(model: Path) -> Path | None:
    """The torch bundle to round-trip with: the model itself, or the default model's torch form."""
    from gimdiff_cli.bundle_index import read_index
    from gimdiff_cli.models.default import ASSETS, default_model

    if read_index(model).get("backend", "torch") == "torch":
        return model
    if model.resolve() == (ASSETS / "onnx").resolve():
        return default_model("torch")
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="torch or ONNX bundle (default: the embedded model, ONNX)")
    ap.add_argument("--roundtrip-model", type=Path, help="torch bundle for the round trip when --model is ONNX")
    ap.add_argument("--per-category", type=int, default=12)
    ap.add_argument("--categories", default="all", help="comma list, or all")
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--work", type=Path, help="cache folder for references and floor (reused)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--grid", type=Path)
    ap.add_argument("--no-roundtrip", action="store_true")
    ap.add_argument("--steps", type=int)
    ap.add_argument("--guidance", type=float)
    ap.add_argument("--geometry-guidance", type=float)
    ap.add_argument("--guidance-interval", type=guidance_interval_arg, metavar="LOW,HIGH",
                    help="guide only at noise levels sigma/alpha in (LOW, HIGH]; HIGH inf for no bound")
    ap.add_argument("--sample-seed", type=int, default=SAMPLE_SEED,
                    help="the samples' base seed (prompt i draws from it + i); another value measures how much "
                         "the numbers move with the noise alone")
    ap.add_argument("--shared-noise", action="store_true",
                    help="every prompt's samples from the one seed --sample-seed (sessions 5-18's protocol; "
                         "paraphrases then share their starting noise)")
    ap.add_argument("--validation", action="store_true",
                    help="sample eval_default.py's validation prompts (for choosing settings; report the default set)")
    ap.add_argument("--chart-gap", type=int, default=2,
                    help="empty pixels between charts when converting references and floor: the model's "
                         "training data's (2, convert's default; the default model since issue 14: 4)")
    ap.add_argument("--slots", type=Path, metavar="TEMPLATES.json",
                    help="lay references and floor out with these slot templates (default: those the "
                         "model card names, if the model was trained on slot layouts)")
    ap.add_argument("--zero-condition", action="store_true",
                    help="a self-conditioned model sampled with zero conditions at every step (an ablation)")
    ap.add_argument("--guide-model", type=Path, metavar="BUNDLE",
                    help="autoguidance: a weaker version of --model (an earlier checkpoint's bundle) to guide away from")
    ap.add_argument("--autoguidance", type=float, default=2.0, help="autoguidance scale (with --guide-model)")
    ap.add_argument("--autoguide-streams", choices=("geometry", "both"), default="geometry",
                    help="the streams autoguidance acts on (with --guide-model)")
    ap.add_argument("--extract", action="append", default=[], metavar="KEY=VALUE",
                    help="extract_mesh keyword (JSON value), repeatable; default " + json.dumps(DEFAULT_EXTRACT))
    args = ap.parse_args()

    from gimdiff_cli.models.default import default_model
    from gimdiff_cli.runtime import open_backend
    from gimdiff_cli.synth.categories import CATEGORIES

    start = time.perf_counter()
    categories = list(CATEGORIES) if args.categories == "all" else args.categories.split(",")
    unknown = [c for c in categories if c not in CATEGORIES]
    if unknown or args.per_category < 1:
        ap.error(f"unknown categories {unknown} (known: {', '.join(CATEGORIES)})" if unknown else "--per-category >= 1")
    settings = parse_extract(args.extract)
    gen = {"steps": args.steps, "guidance": args.guidance, "geometry_guidance": args.geometry_guidance,
           "guidance_interval": args.guidance_interval}
    autoguidance = None if args.guide_model is None else {
        "guide_model": str(args.guide_model), "scale": args.autoguidance, "streams": args.autoguide_streams}
    model = args.model or default_model("auto")
    backend = open_backend(model)
    if args.zero_condition:
        if not backend.self_conditioned:
            ap.error(f"--zero-condition: {model} is not self-conditioned")
        backend.self_conditioned = False  # generate then feeds the pair no previous prediction: zeros
    if args.guide_model is not None:
        from gimdiff_cli.sampling.guidance import autoguided

        guide = open_backend(args.guide_model)
        if backend.self_conditioned or guide.self_conditioned or \
                (guide.albedo_channels, guide.geometry_channels) != (backend.albedo_channels, backend.geometry_channels):
            ap.error(f"--guide-model {args.guide_model}: want a model of --model's streams, neither self-conditioned")
        streams = slice(backend.albedo_channels, None) if args.autoguide_streams == "geometry" else slice(0, None)
        backend.pair = autoguided(backend.pair, guide.pair, scale=args.autoguidance, channels=streams)
    defaults = backend.settings.get("defaults", {})
    resolution = int(defaults.get("resolution", 64))
    if args.slots is None:
        from gimdiff_cli.model_card import read_card, slot_templates

        args.slots = slot_templates(read_card(model))
    for key, value in model_smoothing(defaults).items():  # as `gimdiff generate` extracts
        settings.setdefault(key, value)
    n, timing = args.per_category, {"generate": 0.0, "extract and statistics": 0.0}
    tmp = None
    if args.work is None:
        tmp = tempfile.TemporaryDirectory(prefix="shape_quality.")
        work = Path(tmp.name)
    else:
        work = args.work
        work.mkdir(parents=True, exist_ok=True)

    t = time.perf_counter()
    ref_seed, floor_seed = VALIDATION_SEEDS if args.validation else (REF_SEED, FLOOR_SEED)

    def objects(seed: int) -> dict[str, list[tuple[Path, Path]]]:
        if args.slots:
            return slotted_set(work, seed, categories, n, resolution, args.slots)
        return synth_set(work, seed, categories, n, resolution, args.chart_gap)

    ref_sets = objects(ref_seed)
    refs = references(ref_sets, args.points)
    timing["references (synth, convert, sample)"] = time.perf_counter() - t
    log(f"references ready ({timing['references (synth, convert, sample)']:.1f} s)")
    t = time.perf_counter()
    floor_sets = objects(floor_seed)
    flo = floor(floor_sets, settings, args.points)
    ideal = references(floor_sets, args.points)
    timing["floor (synth, convert, extract)"] = time.perf_counter() - t
    log(f"floor ready ({timing['floor (synth, convert, extract)']:.1f} s)")
    samp = samples(backend, categories, n, gen, settings, args.points, timing, args.validation, args.shared_noise,
                   args.sample_seed)

    t = time.perf_counter()
    results = {}
    for c in categories:
        d_rr = sm.chamfer_matrix(filled(refs[c]["clouds"], args.points))
        results[c] = {name: {**set_scores(group[c]["clouds"], refs[c]["clouds"], args.points, d_rr), **summary(group[c]["stats"])}
                      for name, group in (("samples", samp), ("floor", flo), ("ideal", ideal))}
        results[c]["references"] = summary(refs[c]["stats"])
    overall = {name: {k: float(np.nanmean([results[c][name][k] for c in categories])) for k in results[categories[0]][name]}
               for name in ("samples", "floor", "ideal", "references")}
    timing["set metrics"] = time.perf_counter() - t

    rt, rt_model = None, None
    if not args.no_roundtrip:
        rt_model = args.roundtrip_model or roundtrip_model(Path(model))
        if rt_model is None:
            log(f"round trip skipped: {model} is an ONNX bundle; pass --roundtrip-model TORCH_BUNDLE")
        else:
            t = time.perf_counter()
            rt = roundtrip(rt_model, ref_sets, settings)
            rt["overall"] = {k: float(np.nanmean([rt[c][k] for c in categories])) for k in rt[categories[0]]}
            timing["round trip"] = time.perf_counter() - t
    if args.grid:
        from exporters import atomic_write_bytes
        from exporters.png import png_bytes

        t = time.perf_counter()
        args.grid.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(args.grid, png_bytes(grid_picture(refs, samp)))
        timing["grid"] = time.perf_counter() - t
    timing["total"] = time.perf_counter() - start

    print(f"machine: {machine()}\nmodel: {model}; {n} samples and references a category, {args.points} points; "
          f"generation {json.dumps({k: v for k, v in gen.items() if v is not None} or 'bundle defaults')}; "
          f"extract_mesh {json.dumps(settings)}"
          f"{f'; autoguidance {json.dumps(autoguidance)}' if autoguidance else ''}"
          f"{f'; slot layouts {args.slots}' if args.slots else ''}\n")
    for c in categories:
        print(f"### {c}\n\n{table(HEADER, rows_for(results[c]))}\n")
    print(f"### overall (mean over {len(categories)} categories)\n\n{table(HEADER, rows_for(overall))}\n")
    within = components_within(results)
    print(f"mask components within {100 * COMPONENT_TOLERANCE:.0f} % of the references': samples in {within['samples']} "
          f"of {len(categories)} categories, floor in {within['floor']}\n")
    if rt is not None:
        print(f"### round trip ({rt_model}, the references' GIMs at {resolution} px)\n")
        print(table(["category", "position error (spacings)", "mask IoU", "face angle rt / gt (deg)",
                     "long-face share rt / gt", "albedo error (/255)"],
                    [[c, num(r["position"]), pct(r["iou"]), f"{num(r['angle'], 1)} / {num(r['angle_gt'], 1)}",
                      f"{pct(r['long'])} / {pct(r['long_gt'])}", num(r["albedo"], 1)] for c, r in rt.items()]))
        print()
    print(table(["part", "seconds"], [[k, f"{v:.1f}"] for k, v in timing.items()]))
    if args.grid:
        print(f"\ngrid: {args.grid} (per row: a reference, then {GRID_SAMPLES} samples; clay)")
    if args.json:
        per_object = {c: {"samples": samp[c]["stats"], "prompts": samp[c]["prompts"], "seeds": samp[c]["seeds"],
                          "floor": flo[c]["stats"], "ideal": ideal[c]["stats"],
                          "references": refs[c]["stats"]} for c in categories}
        doc = {"machine": machine(), "model": str(model), "roundtrip_model": str(rt_model) if rt_model else None,
               "per_category": n, "points": args.points, "generation": gen, "autoguidance": autoguidance, "extract": settings,
               "chart_gap": args.chart_gap, "zero_condition": args.zero_condition, "slots": str(args.slots) if args.slots else None, "prompts": "validation" if args.validation else "reported",
               "seeds": {"references": ref_seed, "floor": floor_seed, "samples": args.sample_seed,
                         "samples_rule": "shared: every prompt at samples" if args.shared_noise else "samples + prompt index"},
               "categories": results, "overall": overall, "components_within": within, "roundtrip": rt, "seconds": timing, "objects": per_object}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=1, default=float) + "\n")
        print(f"json: {args.json}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
