"""Where an albedo VAE's round-trip error is: chart borders, colour patterns, flat colour.

    python benchmarks/albedo_roundtrip.py TORCH_BUNDLE [TORCH_BUNDLE ...] [--work DIR] [--slots T.json]
                                          [--background black|bleed] [--json OUT.json]

The references of shape_quality.py (fresh synth objects, seed 1, 12 a category, laid out in the
first bundle's slot templates; `--work` reuses shape_quality's cache), encoded (posterior mean) and
decoded by each bundle's albedo VAE, as training and generation use it. Error: mean absolute
difference inside the mask in 0..255 units, averaged over the three channels. Reported per object
and averaged per category, then over categories (shape_quality's round-trip column), pooled over
all chart pixels, and pooled over three kinds of chart pixel:

- border: on a chart's edge (4-neighbour distance 1 to the background: black, or bled with
  `--background bleed` for a VAE trained so);
- pattern: at least 3 from the edge, next to a colour step (spots, stripes, panels: a neighbour
  differing by more than 0.1 in the sum of |difference| over channels, in [-1, 1] units);
- flat: at least 3 from the edge, no colour step.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402  (sets one thread per library before numpy)

import numpy as np  # noqa: E402

STEP = 0.1  # a colour step: sum over channels of |difference| to a 4-neighbour, [-1, 1] units


def pixel_kinds(albedo: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
    """albedo: (N, 3, H, W) in [-1, 1]; mask: (N, H, W) bool -> kind -> (N, H, W) bool."""
    from scipy import ndimage

    depth = np.stack([ndimage.distance_transform_cdt(m, metric="taxicab") for m in mask])
    step = np.zeros(mask.shape, bool)
    dx = np.abs(np.diff(albedo, axis=3)).sum(1) > STEP
    dy = np.abs(np.diff(albedo, axis=2)).sum(1) > STEP
    step[:, :, 1:] |= dx
    step[:, :, :-1] |= dx
    step[:, 1:] |= dy
    step[:, :-1] |= dy
    inner = depth >= 3
    return {"border": depth == 1, "pattern": inner & step, "flat": inner & ~step}


def load_atlases(paths, albedo_background: str = "black") -> tuple[np.ndarray, np.ndarray]:
    """GIM .npz paths -> (albedo (N, 3, 64, 64) float32 in [-1, 1], mask (N, 64, 64) bool), as training
    reads them (albedo_background: "black" or "bleed", as data.albedo_background)."""
    from gimdiff_cli.train.data import unrotated_arrays

    arrays = [unrotated_arrays(p, 64, "cossin", albedo_background) for p in paths]
    return np.stack([a for _, a in arrays]), np.stack([g[-1] for g, _ in arrays]) > 0


def bleed_all(albedo: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N, 3, H, W) albedo and (N, H, W) bool mask -> each albedo bled (train.data.bled): what
    `load_atlases(..., "bleed")` reads, from arrays already read."""
    from gimdiff_cli.train.data import bled

    return np.stack([bled(np.where(m, 1.0, -1.0)[None], a) for a, m in zip(albedo, mask)])


def round_trip_error(vae, albedo: np.ndarray) -> np.ndarray:
    """(N, 3, H, W) albedo through `vae` (posterior mean) -> (N, H, W) absolute error in /255, channel mean."""
    import torch

    with torch.no_grad():
        rt = vae.decode(vae.encode(torch.from_numpy(albedo)).latent_dist.mean).sample.clamp(-1, 1).numpy()
    return np.abs(rt - albedo).mean(1) * 127.5


def per_object(err: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N, H, W) error and mask -> (N,) mean error inside each object's mask."""
    return np.array([e[m].mean() for e, m in zip(err, mask)])


def summarise(vae, albedo: np.ndarray, mask: np.ndarray, categories: list[str]) -> dict:
    """One VAE's round trip of the (N, 3, H, W) albedos (mask (N, H, W), one category name an
    albedo) -> the numbers of the table: per object (averaged per category, then over categories),
    pooled over chart pixels, per pixel kind, and each kind's share of the chart pixels."""
    err = round_trip_error(vae, albedo)
    objects = per_object(err, mask)
    by_category = [objects[[c == k for c in categories]].mean() for k in dict.fromkeys(categories)]
    kinds = pixel_kinds(albedo, mask)
    return {"per_object": float(np.mean(by_category)), "pooled": float(err[mask].mean()),
            **{k: float(err[sel].mean()) for k, sel in kinds.items()},
            "share": {k: float(sel.sum() / mask.sum()) for k, sel in kinds.items()}}


def measure(bundle_path: Path, albedo: np.ndarray, mask: np.ndarray, categories: list[str]) -> dict:
    """`summarise` for the albedo VAE of the torch bundle at `bundle_path`."""
    from gimdiff_cli.models.bundle import load_bundle

    vae = load_bundle(bundle_path).albedo_vae.float()
    vae.eval()
    return summarise(vae, albedo, mask, categories)


def references(work: Path | None, templates: Path, per_category: int,
               albedo_background: str = "black") -> tuple[np.ndarray, np.ndarray, list[str]]:
    """shape_quality's reported references (synth seed REF_SEED, `per_category` a category, cached
    in `work`, or made in a temporary folder) laid out in the slot `templates` -> (albedo (N, 3,
    64, 64), mask (N, 64, 64) bool, category of each), read as training reads them
    (`albedo_background`)."""
    from shape_quality import REF_SEED, slotted_set

    from gimdiff_cli.synth.categories import CATEGORIES

    with tempfile.TemporaryDirectory(prefix="albedo_roundtrip.") as tmp:
        folder = work or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        sets = slotted_set(folder, REF_SEED, list(CATEGORIES), per_category, 64, templates)
        items = [(c, npz) for c, pairs in sets.items() for _, npz in pairs]
        albedo, mask = load_atlases([npz for _, npz in items], albedo_background)
    return albedo, mask, [c for c, _ in items]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bundles", type=Path, nargs="+", help="torch bundles (their albedo VAEs)")
    ap.add_argument("--per-category", type=int, default=12)
    ap.add_argument("--work", type=Path, help="cache folder for the references (shape_quality's --work)")
    ap.add_argument("--slots", type=Path, metavar="TEMPLATES.json",
                    help="the slot templates (default: those the first bundle's model card names)")
    ap.add_argument("--background", choices=("black", "bleed"), default="black",
                    help="what the encoder reads outside the charts: the bundle's training data.albedo_background")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    from gimdiff_cli.model_card import read_card, slot_templates

    templates = args.slots or slot_templates(read_card(args.bundles[0]))
    if templates is None:
        sys.exit(f"{args.bundles[0]}: no model card names slot templates: pass --slots")
    albedo, mask, categories = references(args.work, templates, args.per_category, args.background)
    rows, doc = [], {"machine": machine(), "objects": len(categories), "background": args.background, "bundles": {}}
    for path in args.bundles:
        r = measure(path, albedo, mask, categories)
        doc["bundles"][str(path)] = r
        rows.append([str(path), f"{r['per_object']:.2f}", f"{r['pooled']:.2f}",
                     *(f"{r[k]:.1f} ({100 * r['share'][k]:.0f} %)" for k in ("border", "pattern", "flat"))])
    print(f"albedo VAE round trip, /255 inside the mask ({len(categories)} references; {doc['machine']})\n")
    print(table(["bundle", "per object", "pooled", "border (share)", "pattern (share)", "flat (share)"], rows))
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
