"""How alike a model's samples of one category are, against how alike its training GIMs are.

    python benchmarks/sample_diversity.py [--model BUNDLE] [--data GIMS_DIR] [--seeds 3] [--validation]

Per category: the reported prompts of eval_default.py (or its validation ones), `--seeds` seeds
each (prompt i of the category takes seeds i * SEEDS ... i * SEEDS + SEEDS - 1: no two prompts share
a starting noise, which made paraphrases near-copies and read as collapse, until session 19), one
sample a call, the bundle's sampling defaults; and as many of the training set's GIMs
(DATA/CATEGORY_NNNN.npz, the first ones). For each set, over all pairs: the mean absolute
difference of positions (model units, zero outside the mask, over every pixel) and the mean mask
IoU. A category whose samples differ far less than its training objects do has collapsed to a
mode: shape_quality's spread says the same in 3D, at ten times the cost; this reads the GIMs the
sampler makes, before extraction, so it tells the model from the mesh pipeline.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402  (sets one thread per library before numpy)

import numpy as np  # noqa: E402


def pairwise(gims: list) -> tuple[float, float]:
    """GIMs -> (mean |xyz difference| over all pixels, masked; mean mask IoU) over all pairs."""
    xyz = [g.xyz * g.mask[..., None] for g in gims]
    pairs = list(itertools.combinations(range(len(gims)), 2))
    diff = [float(np.abs(xyz[i] - xyz[j]).mean()) for i, j in pairs]
    iou = [float((gims[i].mask & gims[j].mask).sum() / max((gims[i].mask | gims[j].mask).sum(), 1)) for i, j in pairs]
    return float(np.mean(diff)), float(np.mean(iou))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, help="bundle (default: the embedded model, ONNX)")
    ap.add_argument("--data", type=Path, default=Path("runs/default/gims_slots"),
                    help="the training GIMs (default_data's slot folder)")
    ap.add_argument("--seeds", type=int, default=3, help="seeds a prompt")
    ap.add_argument("--validation", action="store_true", help="eval_default.py's validation prompts")
    args = ap.parse_args()

    from shape_quality import prompts_for

    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.gim import load_gim
    from gimdiff_cli.models.default import default_model
    from gimdiff_cli.runtime import open_backend
    from gimdiff_cli.synth.categories import CATEGORIES

    model = args.model or default_model("auto")
    backend = open_backend(model)
    rows, ratios = [], []
    for c in CATEGORIES:
        samples = [generate(backend, GenerateRequest(prompt=p, seed=i * args.seeds + s)).gims[0]
                   for i, p in enumerate(prompts_for(c, args.validation)) for s in range(args.seeds)]
        files = sorted(args.data.glob(f"{c}_*.npz"))[: len(samples)]
        if len(files) < 2:
            raise SystemExit(f"{args.data}: fewer than 2 training GIMs of {c}")
        (sd, si), (td, ti) = pairwise(samples), pairwise([load_gim(f) for f in files])
        ratios.append(sd / td)
        rows.append([c, f"{sd:.4f}", f"{si:.3f}", f"{td:.4f}", f"{ti:.3f}", f"{sd / td:.2f}"])
    rows.append(["**mean**", "", "", "", "", f"**{np.mean(ratios):.2f}**"])
    print(f"{model} ({machine()}); {args.seeds} seeds a prompt, {'validation' if args.validation else 'reported'} prompts\n")
    print(table(["category", "samples: position difference", "samples: mask IoU", "training: position difference",
                 "training: mask IoU", "samples / training"], rows))


if __name__ == "__main__":
    main()
