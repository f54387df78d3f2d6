"""Do a model's objects vary in proportion as much as real ones, and does one denoising call keep them?

    python benchmarks/proportions.py [--model BUNDLE] [--per-category 24] [--categories chair,lamp]
        [--timesteps 0,49,300] [--descent 149,299,499] [--no-samples] [--validation] [--work DIR]
        [--slots TEMPLATES.json] [--json OUT.json]

Proportions: the extents of an object's bounding box over its longest one (three numbers in
[0, 1], one of them 1), per axis of the object's own frame (y up).

- **samples**: n samples a category (shape_quality.py's prompts and seeds: prompt i at seed
  SAMPLE_SEED + i), extracted as `gimdiff generate` extracts them; against n fresh references of
  shape_quality.py (their synth meshes), per category and axis, the ratio of the samples'
  standard deviation to the references' (1 ideal; a model that makes every object of a category
  in the mean proportions scores 0) and the shift of the mean.
- **one call** (torch bundles with a patch codec; `--timesteps`): the references' GIMs, noised to
  t and denoised by one pair call (denoise_quality.py's `one_call`, the first prompt of the
  category as the caption), decoded and extracted: the least-squares slope of the proportions
  read from that x0 on the true ones (1 ideal; 0.5: x0 moves each object only half way from the
  category's mean proportions to its own) and their correlation. `clean` decodes the true latents
  with no call at all: what the extraction itself keeps.
- **descent** (`--descent`, timesteps of the bundle's sampling grid, e.g. 149,299,499 of the 20
  trailing steps): the same noised references, then deterministic DDIM down the rest of the grid
  (denoise_quality.py's `descent`), the same slope: below the one-call slope at t0 if the later
  steps shrink again what the model read at t0, equal if the trajectory keeps it.

`--no-samples` leaves the samples out (the one-call tables alone: minutes for a torch bundle).

Axes whose references vary by less than MIN_STD are left out (the longest axis, which is 1 for
every object, among them). Session 20 found the default model's samples at about half the
references' spread and its one-call slope near 0.5-0.65 at every t, training objects too
(docs/default-model.md, "Proportions").
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402  (sets one thread per library before numpy)

import numpy as np  # noqa: E402

import shape_quality as sq  # noqa: E402

MIN_STD = 0.01  # references' spread below which an axis has no proportion to keep


def proportions(vertices: np.ndarray) -> np.ndarray:
    """(V, 3) positions -> (3,) bounding-box extents over the longest one; NaN for no extent."""
    if not len(vertices):
        return np.full(3, np.nan)
    extent = vertices.max(0) - vertices.min(0)
    return extent / extent.max() if extent.max() > 0 else np.full(3, np.nan)


def mesh_proportions(mesh) -> np.ndarray:
    v, f, _ = sq.soup(mesh)
    return proportions(v[np.unique(f)] if len(f) else v[:0])


def latent_proportions(codec, latents, azimuth: str, settings: dict) -> np.ndarray:
    """Patch latents (B, C, h, w), torch or numpy -> (B, 3) proportions of their extracted meshes."""
    import torch

    import denoise_quality as dq
    from gimdiff_cli.mesh import extract_mesh

    if isinstance(latents, np.ndarray):
        latents = torch.from_numpy(np.ascontiguousarray(latents, dtype=np.float32))
    return np.array([mesh_proportions(extract_mesh(g, **settings)) for g in dq.to_gims(codec, latents, azimuth)])


def spread_row(samples: np.ndarray, refs: np.ndarray) -> dict:
    """(n, 3) and (m, 3) proportions -> per kept axis the std ratio and the mean shift."""
    keep = np.nanstd(refs, axis=0) >= MIN_STD
    ratio = np.nanstd(samples, axis=0)[keep] / np.nanstd(refs, axis=0)[keep]
    shift = np.nanmean(samples, axis=0)[keep] - np.nanmean(refs, axis=0)[keep]
    return {"axes": np.flatnonzero(keep).tolist(), "std_ratio": ratio.tolist(), "mean_shift": shift.tolist()}


def slope_row(pred: np.ndarray, truth: np.ndarray) -> dict:
    """(n, 3) predicted and true proportions -> slope and correlation over the kept axes, pooled
    (each axis centred on its own mean first, so that the slope is within the category)."""
    keep = np.nanstd(truth, axis=0) >= MIN_STD
    p, t = pred[:, keep] - np.nanmean(pred[:, keep], 0), truth[:, keep] - np.nanmean(truth[:, keep], 0)
    ok = np.isfinite(p) & np.isfinite(t)
    p, t = p[ok], t[ok]
    return {"slope": float((p * t).sum() / (t * t).sum()), "corr": float(np.corrcoef(p, t)[0, 1])}


def reference_proportions(sets) -> dict[str, np.ndarray]:
    from gimdiff_cli.convert.load import load_mesh

    return {c: np.array([proportions(load_mesh(glb).corners.reshape(-1, 3)) for glb, _ in items])
            for c, items in sets.items()}


def sample_proportions(backend, categories, n: int, settings: dict, validation: bool) -> dict[str, np.ndarray]:
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.mesh import extract_mesh

    out = {}
    for c in categories:
        prompts = sq.prompts_for(c, validation)
        rows = []
        for i, prompt in enumerate(prompts):
            count = len(range(i, n, len(prompts)))
            if count:
                req = GenerateRequest(prompt=prompt, num_samples=count, seed=sq.sample_seed(i))
                rows += [mesh_proportions(extract_mesh(g, **settings)) for g in generate(backend, req).gims]
        out[c] = np.array(rows)
        sq.log(f"samples: {c} done ({n})")
    return out


def one_call_proportions(bundle_path: Path, sets, timesteps: list[int], settings: dict,
                         validation: bool, descents: list[int] = ()) -> dict[str, dict[str, np.ndarray]]:
    """category -> {"clean", str(t) or f"descent {t0}": (n, 3) proportions of the one-call x0, or
    of the x0 at the end of a descent from t0 (module docstring)."""
    import denoise_quality as dq

    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.sampling.schedule import Schedule

    bundle = load_bundle(bundle_path)
    schedule = Schedule.from_config(bundle.scheduler_config)
    azimuth = bundle.index.get("geometry", {}).get("azimuth", "cossin")
    resolution = int(bundle.index.get("defaults", {}).get("resolution", 64))
    grid = schedule.sampling_timesteps(int(bundle.index.get("defaults", {}).get("steps", 20)))
    if any(t0 not in grid for t0 in descents):
        raise SystemExit(f"--descent: want timesteps of the sampling grid {grid.tolist()}")

    def read(latents) -> np.ndarray:
        return latent_proportions(bundle.geometry_vae, latents, azimuth, settings)

    out = {}
    for c, items in sets.items():
        caption = sq.prompts_for(c, validation)[0]
        zg, za, ctx = dq.encode(bundle, [npz for _, npz in items], [caption] * len(items), resolution, azimuth)
        out[c] = {"clean": read(zg)}
        for t in timesteps:
            out[c][str(t)] = read(dq.one_call(bundle, schedule, zg, za, ctx, t)[1])
        for t0 in descents:
            out[c][f"descent {t0}"] = read(dq.descent(bundle, schedule, zg, za, ctx, t0, grid))
        sq.log(f"one call: {c} done")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="torch or ONNX bundle (default: the embedded model; its torch form for the one-call table)")
    ap.add_argument("--per-category", type=int, default=24)
    ap.add_argument("--categories", default="all", help="comma list, or all")
    ap.add_argument("--timesteps", default="0,49,300", help="one-call timesteps ('' skips the table)")
    ap.add_argument("--descent", default="", help="timesteps of the sampling grid to descend from ('' none; e.g. 149,299,499)")
    ap.add_argument("--no-samples", action="store_true", help="only the one-call and descent tables")
    ap.add_argument("--validation", action="store_true", help="eval_default.py's validation prompts and their references")
    ap.add_argument("--work", type=Path, help="shape_quality.py's cache folder (references reused)")
    ap.add_argument("--slots", type=Path, metavar="TEMPLATES.json",
                    help="lay the references out with these slot templates (default: those the model card names)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    import tempfile

    from gimdiff_cli.api import model_smoothing
    from gimdiff_cli.model_card import read_card, slot_templates
    from gimdiff_cli.models.default import default_model
    from gimdiff_cli.runtime import open_backend
    from gimdiff_cli.synth.categories import CATEGORIES

    categories = list(CATEGORIES) if args.categories == "all" else args.categories.split(",")
    if any(c not in CATEGORIES for c in categories) or args.per_category < 2:
        ap.error(f"categories from {', '.join(CATEGORIES)}; --per-category >= 2")
    model = args.model or default_model("auto")
    backend = open_backend(model)
    defaults = backend.settings.get("defaults", {})
    resolution = int(defaults.get("resolution", 64))
    settings = {**sq.DEFAULT_EXTRACT, **model_smoothing(defaults)}
    tmp = tempfile.TemporaryDirectory(prefix="proportions.") if args.work is None else None
    work = Path(tmp.name) if tmp else args.work
    ref_seed = sq.VALIDATION_SEEDS[0] if args.validation else sq.REF_SEED
    slots = args.slots or slot_templates(read_card(model))
    sets = (sq.slotted_set(work, ref_seed, categories, args.per_category, resolution, slots) if slots
            else sq.synth_set(work, ref_seed, categories, args.per_category, resolution, 4))
    refs = reference_proportions(sets)
    samples = None if args.no_samples else sample_proportions(backend, categories, args.per_category, settings,
                                                                 args.validation)
    spread = {c: spread_row(samples[c], refs[c]) for c in categories} if samples else None

    timesteps = [int(t) for t in args.timesteps.split(",") if t.strip()]
    calls, torch_model = {}, sq.roundtrip_model(Path(model))
    descents = [int(t) for t in args.descent.split(",") if t.strip()]
    if (timesteps or descents) and torch_model is not None:
        calls = one_call_proportions(torch_model, sets, timesteps, settings, args.validation, descents)
    slopes = {c: {k: slope_row(v, refs[c]) for k, v in calls[c].items()} for c in calls}

    print(f"machine: {machine()}\nmodel: {model}; {args.per_category} samples and references a category "
          f"({'validation' if args.validation else 'reported'} prompts)\n")
    keys = ["clean", *map(str, timesteps), *(f"descent {t0}" for t0 in descents)] if calls else []
    header = ["category", "samples' std / references'", "mean shift"] + [
        f"{k if k.startswith('descent') else 'one call ' + k}: slope (corr)" for k in keys]
    rows = []
    for c in categories:
        s = spread[c] if spread else {"std_ratio": [], "mean_shift": []}
        rows.append([c, " ".join(f"{r:.2f}" for r in s["std_ratio"]) or "-",
                     " ".join(f"{m:+.3f}" for m in s["mean_shift"]) or "-"]
                    + [f"{slopes[c][k]['slope']:.2f} ({slopes[c][k]['corr']:.2f})" for k in keys])
    mean_ratio = float(np.mean([np.mean(spread[c]["std_ratio"]) for c in categories])) if spread else None
    rows.append(["mean", "-" if mean_ratio is None else f"{mean_ratio:.2f}", ""]
                + [f"{np.mean([slopes[c][k]['slope'] for c in categories]):.2f}" for k in keys])
    print(table(header, rows))
    if args.json:
        doc = {"machine": machine(), "model": str(model), "per_category": args.per_category,
               "prompts": "validation" if args.validation else "reported", "timesteps": timesteps, "descents": descents,
               "spread": spread, "mean_std_ratio": mean_ratio, "one_call": slopes,
               "proportions": {c: {"references": refs[c].tolist(),
                                   **({"samples": samples[c].tolist()} if samples else {})} for c in categories}}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"json: {args.json}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
