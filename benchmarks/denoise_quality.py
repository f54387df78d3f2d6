"""How well a model's geometry branch denoises real GIMs, one network call at a time.

    python benchmarks/denoise_quality.py [--model TORCH_BUNDLE] [--timesteps 20,39,150,300,500,700,900]
        [--one-step 39,150,400] [--objects 48] [--work DIR] [--smooth N] [--trajectory STEPS] [--json OUT.json]

Sampling ends on the x0 the pair predicts at its last step (t = 39 of 25 trailing steps, 49 of
20), so the x0 of a single call bounds the surface detail any sample can have. Two tables:

- **x0 error by noise level**: `--objects` training GIMs (runs/default/gims, a fixed random
  choice), each with its first caption; both latents noised to t (one seed per t), one pair call;
  the geometry x0 decoded and turned into a GIM as generation does. Position error inside both
  masks in neighbour spacings (the median 3D distance between 4-neighbour pixels of a chart,
  shape_metrics.neighbour_spacing) and mask IoU, against the noisy input's own x_t / alpha
  (`naive`, below t = 500 only) and a 3 x 3 box filter of it inside the true mask (`box`): a
  denoiser that is no better than the box filter has learnt nothing local.
- **one-step set metrics**: the floor set of benchmarks/shape_quality.py (synth seed 2, converted at
  64 px with 4-pixel gaps, reported prompts as captions) noised to t and denoised in one call,
  extracted with the model's smoothing, scored against the references (seed 1) by 1-NNA, COV, MMD
  and the mesh statistics, exactly as shape_quality.py scores samples. It separates what local
  error costs (one step from t = 39 still knows the layout) from what the sampler's trajectory
  adds (compare shape_quality.py's samples).
- **when the layout is decided** (`--trajectory STEPS`): sampling the reported prompts, the mask
  of the geometry x0 predicted at each step against the sample's final mask (IoU).

A self-conditioned pair (models/pair.py) is called here with zero conditions, as at the first
sampling step: the one-call tables measure the branch without its previous estimate.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402  (sets one thread per library before numpy)

import numpy as np  # noqa: E402
from typing import TYPE_CHECKING  # noqa: E402

if TYPE_CHECKING:
    import torch

import shape_quality as sq  # noqa: E402
from gimdiff_cli import shape_metrics as sm  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def to_gims(codec, latents, azimuth: str) -> list:
    """Geometry latents (B, C, h, w), scaled as diffusion sees them -> GIMs (grey albedo), decoded
    as generation decodes (the codec's scaling_factor divided out)."""
    import torch

    from gimdiff_cli.generate import to_gim

    with torch.no_grad():
        images = codec.decode(latents / float(codec.config.scaling_factor)).sample.permute(0, 2, 3, 1).numpy()
    grey = np.full(images.shape[1:3] + (3,), 128, np.uint8)
    return [to_gim(grey, image, azimuth, meta={}) for image in images]


def encode(bundle, paths, captions, resolution: int, azimuth: str):
    """GIM files -> (geometry latents, albedo latents, text context), as training makes them
    (posterior means, both scaled as diffusion sees them)."""
    import torch

    from gimdiff_cli.train.data import unrotated_arrays

    arrays = [unrotated_arrays(p, resolution, azimuth) for p in paths]
    geometry = torch.from_numpy(np.stack([g for g, _ in arrays]))
    albedo = torch.from_numpy(np.stack([a for _, a in arrays]))
    vae = bundle.albedo_vae
    shift = vae.config.get("shift_factor", None) or 0.0
    with torch.no_grad():
        zg = bundle.geometry_vae.encode(geometry).latent_dist.mean * float(bundle.geometry_vae.config.scaling_factor)
        za = (vae.encode(albedo).latent_dist.mean - shift) * float(vae.config.scaling_factor)
        ctx = bundle.text.encode(list(captions)).float()
    return zg, za, ctx


def open_patch_bundle(path: Path, what: str):
    """A torch bundle with a patch geometry codec -> (bundle, schedule, azimuth, resolution, the
    extraction smoothing of its generated GIMs); exits with one line for a geometry-VAE bundle
    (`what`: what the calling benchmark does with x0)."""
    from gimdiff_cli.api import model_smoothing
    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.models.patch_codec import is_patch_config
    from gimdiff_cli.sampling.schedule import Schedule

    bundle = load_bundle(path)
    if not is_patch_config(bundle.geometry_vae.config):
        sys.exit(f"{path}: its geometry encoding is a VAE; this benchmark {what} patch bundles")
    defaults = bundle.index.get("defaults", {})
    return (bundle, Schedule.from_config(bundle.scheduler_config), bundle.index.get("geometry", {}).get("azimuth", "cossin"),
            int(defaults.get("resolution", 64)), model_smoothing(defaults))


def noised(schedule, zg, za, t: int):
    """Both latents noised to t, from one generator seeded by t -> (x_t albedo, x_t geometry)."""
    import torch

    a, s = schedule.alpha_sigma(t)
    g = torch.Generator().manual_seed(t)
    xa = a * za + s * torch.randn(za.shape, generator=g)
    xg = a * zg + s * torch.randn(zg.shape, generator=g)
    return xa, xg


def one_call(bundle, schedule, zg, za, ctx, t: int):
    """Both latents noised to t (seeded by t), one pair call -> (x_t geometry, x0 geometry)."""
    import torch

    xa, xg = noised(schedule, zg, za, t)
    with torch.no_grad():
        _, x0 = bundle.pair(xa, xg, torch.full((len(zg),), t), ctx)
    return xg, x0


def descent(bundle, schedule, zg, za, ctx, t0: int, grid) -> torch.Tensor:
    """Both latents noised to t0 as `one_call` noises them, then deterministic DDIM (eta 0, no
    guidance) down the sampling grid's timesteps <= t0 (`grid`: descending, e.g. the 20 trailing
    steps 999 ... 49) -> the geometry x0 of the last call, as a sample's. From t0 = grid[-1] it is
    one_call's x0; the calls after the first show what the trajectory adds to what the model read at t0."""
    import torch

    from gimdiff_cli.sampling.schedule import prediction_to_x0_eps

    ts = [int(t) for t in grid if int(t) <= t0]
    if not ts or ts[0] != t0:
        raise ValueError(f"t0 {t0} is not a timestep of the grid {list(grid)}")
    xa, xg = noised(schedule, zg, za, t0)
    with torch.no_grad():
        for i, t in enumerate(ts):
            a, s = schedule.alpha_sigma(t)
            pa, x0g = bundle.pair(xa, xg, torch.full((len(zg),), t), ctx)
            if i + 1 == len(ts):
                return x0g
            x0a, eps_a = prediction_to_x0_eps(pa, xa, a, s, schedule.prediction_type)
            eps_g = (xg - a * x0g) / s
            a_next, s_next = schedule.alpha_sigma(ts[i + 1])
            xa, xg = a_next * x0a + s_next * eps_a, a_next * x0g + s_next * eps_g


def box_filtered(codec, xg, truth_latents, alpha: float):
    """The 3 x 3 mean of x_t / alpha inside the true mask, with the true mask (an oracle box filter)."""
    import torch
    import torch.nn.functional as F

    p = int(codec.config.patch_size)
    naive, truth = F.pixel_shuffle(xg / alpha, p), F.pixel_shuffle(truth_latents, p)
    inside = (truth[:, -1:] > 0).float()
    total = F.avg_pool2d(naive[:, :-1] * inside, 3, 1, 1, divisor_override=1)
    count = F.avg_pool2d(inside, 3, 1, 1, divisor_override=1).clamp_min(1)
    return F.pixel_unshuffle(torch.cat([total / count, truth[:, -1:]], dim=1), p)


def errors(truth: list, back: list) -> tuple[float, float]:
    """Mean position error (neighbour spacings) inside both masks and mean mask IoU."""
    err, iou = [], []
    for t, b in zip(truth, back):
        both = t.mask & b.mask
        spacing = sm.neighbour_spacing(t.xyz, t.mask, t.chart)
        err.append(np.linalg.norm(t.xyz[both] - b.xyz[both], axis=1).mean() / spacing if both.any() else np.nan)
        iou.append(sm.mask_iou(t.mask, b.mask))
    return float(np.nanmean(err)), float(np.mean(iou))


def layout_trajectory(bundle_path: Path, steps: int, per_category: int = 4) -> list[dict]:
    """When sampling decides the layout: for the reported prompts (the first `per_category` of
    each category, seed 0, the bundle's settings), the mask of the geometry x0 that the pair
    predicts at each step (the conditional half of the guided batch) against the sample's final
    mask, by IoU. -> one row per step: {"step", "t", "iou"} (mean over prompts)."""
    import torch

    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.runtime import open_backend
    from gimdiff_cli.synth.categories import CATEGORIES

    backend = open_backend(bundle_path, backend="torch")
    codec = backend.bundle.geometry_vae
    scale, p = float(codec.config.scaling_factor), int(codec.config.patch_size)
    calls, real = [], backend.pair

    def recording(x, t, context):
        out = real(x, t, context)
        g = out[out.shape[0] // 2:, backend.albedo_channels:] / scale  # the conditional half
        calls.append((int(t), torch.nn.functional.pixel_shuffle(g, p)[:, -1] > 0))
        return out

    backend.pair = recording
    ious = []
    for c in CATEGORIES:
        for prompt in sq.prompts_for(c)[:per_category]:
            calls.clear()
            gim = generate(backend, GenerateRequest(prompt=prompt, seed=0, steps=steps)).gims[0]
            final = torch.from_numpy(np.ascontiguousarray(gim.mask))
            ious.append([(t, sm.mask_iou(m[0].numpy(), final.numpy())) for t, m in calls])
    return [{"step": k + 1, "t": ious[0][k][0], "iou": float(np.mean([run[k][1] for run in ious]))}
            for k in range(len(ious[0]))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=REPO / "gimdiff_cli" / "assets" / "default_model" / "torch",
                    help="torch bundle with a patch geometry codec (default: the embedded model's torch form)")
    ap.add_argument("--data", type=Path, default=REPO / "runs" / "default" / "gims",
                    help="the training GIMs (python -m gimdiff_cli.train.default_data runs/default)")
    ap.add_argument("--timesteps", default="20,39,150,300,500,700,900")
    ap.add_argument("--one-step", default="39,150,400", help="timesteps of the one-step set metrics ('' skips them)")
    ap.add_argument("--objects", type=int, default=48)
    ap.add_argument("--work", type=Path, default=Path("/tmp/sqwork"), help="shape_quality.py's cache folder")
    ap.add_argument("--smooth", type=int, help="extraction smoothing of the one-step GIMs (default: the bundle's)")
    ap.add_argument("--trajectory", type=int, default=0, metavar="STEPS",
                    help="also: the layout's IoU to the final mask at each of STEPS sampling steps (0 skips)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    from gimdiff_cli.synth.categories import CATEGORIES
    from gimdiff_cli.train.data import read_items

    bundle, schedule, azimuth, resolution, smoothing = open_patch_bundle(args.model, "reads x0 from")
    if args.smooth is not None:
        smoothing["smooth"] = args.smooth
    doc = {"machine": machine(), "model": str(args.model), "x0": [], "one_step": []}

    items = read_items(args.data)
    pick = np.random.default_rng(0).choice(len(items), min(args.objects, len(items)), replace=False)
    zg, za, ctx = encode(bundle, [items[i].path for i in pick], [items[i].captions[0] for i in pick],
                         resolution, azimuth)
    truth = to_gims(bundle.geometry_vae, zg, azimuth)
    rows = []
    for t in map(int, args.timesteps.split(",")):
        alpha, sigma = schedule.alpha_sigma(t)
        xg, x0 = one_call(bundle, schedule, zg, za, ctx, t)
        model = errors(truth, to_gims(bundle.geometry_vae, x0, azimuth))
        naive = box = (np.nan, np.nan)
        if t < 500:
            naive = errors(truth, to_gims(bundle.geometry_vae, xg / alpha, azimuth))
            box = errors(truth, to_gims(bundle.geometry_vae, box_filtered(bundle.geometry_vae, xg, zg, alpha), azimuth))
        doc["x0"].append({"t": t, "sigma_over_alpha": sigma / max(alpha, 1e-12), "model": model, "naive": naive,
                          "box": box})
        rows.append([t, f"{sigma / alpha:.3f}" if alpha > 0 else "inf", f"{model[0]:.2f}", f"{model[1]:.1%}",
                     f"{naive[0]:.2f}", f"{box[0]:.2f}"])
    print(f"machine: {machine()}\nmodel: {args.model}; {len(pick)} training objects\n")
    print(table(["t", "sigma / alpha", "x0 error (spacings)", "x0 mask IoU", "x_t / alpha error", "3x3 box error"],
                rows))

    if args.one_step:
        categories = list(CATEGORIES)
        refs = sq.references(sq.synth_set(args.work, sq.REF_SEED, categories, 12, resolution, 4), 2048)
        floor = sq.synth_set(args.work, sq.FLOOR_SEED, categories, 12, resolution, 4)
        rows = []
        for t in map(int, args.one_step.split(",")):
            per = []
            for c in categories:
                prompts = sq.prompts_for(c)
                zg_c, za_c, ctx_c = encode(bundle, [npz for _, npz in floor[c]],
                                           [prompts[k % len(prompts)] for k in range(len(floor[c]))], resolution,
                                           azimuth)
                _, x0 = one_call(bundle, schedule, zg_c, za_c, ctx_c, t)
                scored = [sq.score_gim(g, smoothing, 2048, k)
                          for k, g in enumerate(to_gims(bundle.geometry_vae, x0, azimuth))]
                per.append({**sq.set_scores([s[0] for s in scored], refs[c]["clouds"], 2048),
                            **sq.summary([s[1] for s in scored])})
            mean = {k: float(np.nanmean([p[k] for p in per])) for k in per[0]}
            doc["one_step"].append({"t": t, **mean})
            rows.append([t, f"{mean['1-NNA']:.1%}", f"{mean['COV']:.1%}", f"{mean['MMD'] * 1e3:.2f}",
                         f"{mean['long']:.1%}", f"{mean['angle']:.1f}", f"{mean['components']:.1f}"])
        print(f"\n### one step from the floor set (mean over {len(categories)} categories; extraction "
              f"smooth={smoothing['smooth']}, radius {smoothing['smooth_radius']})\n")
        print(table(["t", "1-NNA", "COV", "MMD (CD x 1e3)", "long-face share", "face angle (deg)", "mask components"],
                    rows))
    if args.trajectory:
        doc["trajectory"] = layout_trajectory(args.model, args.trajectory)
        print(f"\n### when the layout is decided ({args.trajectory} steps, 4 reported prompts a category, seed 0)\n")
        print(table(["step", "t", "x0 mask IoU to the final mask"],
                    [[r["step"], r["t"], f"{r['iou']:.3f}"] for r in doc["trajectory"]]))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=1, default=float) + "\n")
        print(f"\njson: {args.json}")


if __name__ == "__main__":
    main()
