"""Where a patch pair's geometry branch loses its input's proportions: PCA and linear probes.

    python benchmarks/geometry_probe.py [--model TORCH_BUNDLE] [--data runs/default/gims_slots]
        [--categories chair,table,lamp,car] [--per-category 48] [--timesteps 0,300] [--ranks 16,32,48]
        [--validation] [--work DIR] [--slots TEMPLATES.json] [--json OUT.json]

benchmarks/proportions.py measures that one pair call reads an object's proportions only part of
the way from its category's mean (the one-call slope). This asks where in the geometry branch
they go, on shape_quality.py's references (their GIMs, as proportions.py lays them out):

- **rank** (no model call): the training GIMs' patch latents as vectors of C values a latent
  pixel, their first k principal components; the references projected on them and decoded. If k
  components keep the slope near 1, a layer of k channels a pixel can carry the geometry (the
  default model's geometry branch starts with 32 channels for C = 80).
- **probes**: the references noised to t and denoised by one call (proportions.py's one call),
  with the geometry branch's features read at two places: the output of `conv_in` (its first
  layer) and the input of `conv_norm_out` (the last features before its output head). A ridge
  regression from each place's 3 x 3 neighbourhood of features to the clean latent is fitted on
  the even-numbered references of each category and applied to the odd ones; its slope next to
  the model's own x0 on the same odd references. A probe below the model's slope: that layer no
  longer holds the proportions linearly; a probe above it: the information is there and the
  layers after it drop it.

Slopes and errors as proportions.py computes them (mean over the categories; x0 error: mean squared,
latent units, against the identity x_t / alpha's).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402  (sets one thread per library before numpy)

import numpy as np  # noqa: E402

import proportions as pr  # noqa: E402
import shape_quality as sq  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RIDGE = 1e-3  # ridge penalty, relative to the design's mean square: keeps the 289-column solve well posed
PROBES = ("conv_in", "conv_norm_out")  # where the geometry branch's features are read


def pixels(z: np.ndarray) -> np.ndarray:
    """(B, C, H, W) latents -> (B H W, C) one row a latent pixel."""
    return np.ascontiguousarray(z.transpose(0, 2, 3, 1).reshape(-1, z.shape[1]))


def unpixels(rows: np.ndarray, shape: tuple) -> np.ndarray:
    """`pixels`' inverse for latents of `shape` (B, C, H, W)."""
    b, c, h, w = shape
    return rows.reshape(b, h, w, c).transpose(0, 3, 1, 2)


def principal_components(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, C) -> mean (C,), components (C, C) by decreasing variance, explained variance shares (C,)."""
    mean = rows.mean(0)
    _, s, vt = np.linalg.svd(rows - mean, full_matrices=False)
    return mean, vt, s**2 / (s**2).sum()


def project(rows: np.ndarray, mean: np.ndarray, components: np.ndarray, k: int) -> np.ndarray:
    """(N, C) rows -> their projection on the first k components (still (N, C))."""
    p = components[:k]
    return (rows - mean) @ p.T @ p + mean


def neighbourhoods(h: np.ndarray) -> np.ndarray:
    """(B, C, H, W) features -> (B H W, 9 C + 1): each pixel's 3 x 3 neighbourhood (zero-padded,
    as a 3 x 3 convolution reads it) and a constant 1."""
    b, c, hh, ww = h.shape
    padded = np.pad(h, ((0, 0), (0, 0), (1, 1), (1, 1)))
    shifts = [padded[:, :, i:i + hh, j:j + ww] for i in range(3) for j in range(3)]
    stacked = np.concatenate(shifts, axis=1)  # (B, 9 C, H, W)
    return np.concatenate([pixels(stacked), np.ones((b * hh * ww, 1))], axis=1)


def ridge_fit(x: np.ndarray, y: np.ndarray, penalty: float = RIDGE) -> np.ndarray:
    """Least squares x @ w ~ y with a ridge of `penalty` x mean(x^2) x rows: (N, F), (N, C) -> (F, C)."""
    x, y = x.astype(np.float64), y.astype(np.float64)
    lam = penalty * float(np.mean(x**2)) * len(x)
    return np.linalg.solve(x.T @ x + lam * np.eye(x.shape[1]), x.T @ y)


def odd(a):
    """The odd-numbered items (the held-out half; the probes are fitted on the even ones)."""
    return a[1::2]


def probe_slopes(read, refs: dict, latents: dict, features: dict, x0: dict) -> dict:
    """Per category: the probes' and the model's slopes and errors on the odd references.
    latents/x0: category -> (n, C, H, W); features: category -> {probe: (n, F, H, W)}."""
    out = {name: {"slope": [], "mse": []} for name in (*PROBES, "model")}
    cats = list(latents)
    for name in PROBES:  # one regression a probe over all categories' even references
        x = np.concatenate([neighbourhoods(features[c][name][0::2]) for c in cats])
        w = ridge_fit(x, np.concatenate([pixels(latents[c][0::2]) for c in cats]))
        for c in cats:
            truth = odd(latents[c])
            pred = unpixels(neighbourhoods(odd(features[c][name])) @ w, truth.shape).astype(np.float32)
            out[name]["mse"].append(float(np.mean((pred - truth) ** 2)))
            out[name]["slope"].append(pr.slope_row(read(pred), odd(refs[c]))["slope"])
    for c in cats:
        out["model"]["mse"].append(float(np.mean((odd(x0[c]) - odd(latents[c])) ** 2)))
        out["model"]["slope"].append(pr.slope_row(read(odd(x0[c])), odd(refs[c]))["slope"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=REPO / "gimdiff_cli" / "assets" / "default_model" / "torch",
                    help="torch bundle with a patch geometry codec (default: the embedded model's torch form)")
    ap.add_argument("--data", type=Path, default=REPO / "runs" / "default" / "gims_slots",
                    help="training GIMs for the principal components")
    ap.add_argument("--train-objects", type=int, default=600)
    ap.add_argument("--categories", default="chair,table,lamp,car", help="comma list, or all")
    ap.add_argument("--per-category", type=int, default=48)
    ap.add_argument("--timesteps", default="0,300")
    ap.add_argument("--ranks", default="16,32,48")
    ap.add_argument("--validation", action="store_true", help="eval_default.py's validation prompts and their references")
    ap.add_argument("--work", type=Path, default=Path("/tmp/sqwork"), help="shape_quality.py's cache folder")
    ap.add_argument("--slots", type=Path, metavar="TEMPLATES.json",
                    help="lay the references out with these slot templates (default: those the model card names)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    import torch

    import denoise_quality as dq
    from gimdiff_cli.model_card import read_card, slot_templates
    from gimdiff_cli.synth.categories import CATEGORIES
    from gimdiff_cli.train.data import read_items, unrotated_arrays

    bundle, schedule, azimuth, resolution, smoothing = dq.open_patch_bundle(args.model, "probes")
    codec = bundle.geometry_vae
    categories = list(CATEGORIES) if args.categories == "all" else args.categories.split(",")
    settings = {**sq.DEFAULT_EXTRACT, **smoothing}
    slots = args.slots or slot_templates(read_card(args.model))
    ref_seed = sq.VALIDATION_SEEDS[0] if args.validation else sq.REF_SEED
    sets = sq.slotted_set(args.work, ref_seed, categories, args.per_category, resolution, slots)
    refs = pr.reference_proportions(sets)

    def read(latents: np.ndarray) -> np.ndarray:
        return pr.latent_proportions(codec, latents, azimuth, settings)

    items = read_items(args.data)
    pick = np.random.default_rng(0).choice(len(items), min(args.train_objects, len(items)), replace=False)
    with torch.no_grad():
        train = torch.from_numpy(np.stack([unrotated_arrays(items[i].path, resolution, azimuth)[0] for i in pick]))
        train = (codec.encode(train).latent_dist.mean * float(codec.config.scaling_factor)).numpy()
    mean, components, shares = principal_components(pixels(train).astype(np.float64))
    latents, contexts = {}, {}
    for c in categories:
        zg, za, ctx = dq.encode(bundle, [npz for _, npz in sets[c]], [sq.prompts_for(c, args.validation)[0]] * len(sets[c]),
                                resolution, azimuth)
        latents[c], contexts[c] = zg.numpy(), (zg, za, ctx)
    rank_rows, doc = [], {"machine": machine(), "model": str(args.model), "categories": categories,
                          "per_category": args.per_category, "rank": [], "probes": []}
    for k in [int(k) for k in args.ranks.split(",") if k.strip()]:
        slopes, errs = [], []
        for c in categories:
            back = unpixels(project(pixels(latents[c]).astype(np.float64), mean, components, k), latents[c].shape)
            errs.append(float(np.mean((back - latents[c]) ** 2)))
            slopes.append(pr.slope_row(read(back), refs[c])["slope"])
        doc["rank"].append({"k": k, "explained": float(shares[:k].sum()), "slope": slopes, "mse": errs})
        rank_rows.append([k, f"{shares[:k].sum():.2%}", f"{np.mean(slopes):.2f}", f"{np.mean(errs):.5f}"])
        sq.log(f"rank {k} done")

    geometry = bundle.pair.geometry
    seen = {}
    hooks = [geometry.conv_in.register_forward_hook(lambda m, i, o: seen.__setitem__("conv_in", o.detach())),
             geometry.conv_norm_out.register_forward_hook(
                 lambda m, i, o: seen.__setitem__("conv_norm_out", i[0].detach()))]
    probe_rows = []
    for t in [int(t) for t in args.timesteps.split(",") if t.strip()]:
        features, x0s, identity = {}, {}, []
        a = schedule.alpha_sigma(t)[0]
        for c in categories:
            xg, x0 = dq.one_call(bundle, schedule, *contexts[c], t)
            features[c] = {name: seen[name].numpy() for name in PROBES}
            x0s[c] = x0.numpy()
            identity.append(float(np.mean((xg.numpy() / a - latents[c]) ** 2)))
        result = probe_slopes(read, refs, latents, features, x0s)
        doc["probes"].append({"t": t, "identity_mse": float(np.mean(identity)), **result})
        for name in (*PROBES, "model"):
            probe_rows.append([t, name if name == "model" else f"probe at {name}",
                               f"{np.mean(result[name]['slope']):.2f}", f"{np.mean(result[name]['mse']):.5f}",
                               f"{np.mean(identity):.5f}"])
        sq.log(f"probes at t = {t} done")
    for h in hooks:
        h.remove()

    print(f"machine: {machine()}\nmodel: {args.model}; {args.per_category} references a category of "
          f"{', '.join(categories)} ({'validation' if args.validation else 'reported'} set)\n")
    print(table(["components a pixel", "variance kept", "slope", "error (mse)"], rank_rows))
    print()
    print(table(["t", "read from", "slope (odd references)", "x0 error (mse)", "x_t / alpha error"], probe_rows))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"json: {args.json}")


if __name__ == "__main__":
    main()
