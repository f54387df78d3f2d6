"""Do two prompts of one category sampled from the same seed come out as near-copies?

    python benchmarks/shared_noise.py [--model BUNDLE] [--samples 3] [--json OUT.json]

Per category: eval_default.py's reported prompts (4 a category), each sampled `--samples` times
from seed 0 (rows 0..S-1 of its starting noise), as shape_quality.py did until session 19. Over
all pairs of these samples, the mean Chamfer (x 1e3, point clouds as shape_quality makes them)
between samples that started from the same noise row (other prompts) and between samples that
did not. A ratio (other / same) far above 1 says the starting noise, not the prompt, decides the
shape: set metrics over such samples see S shapes, not 4 S.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402  (sets one thread per library before numpy)

import numpy as np  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="torch or ONNX bundle (default: the embedded model, ONNX)")
    ap.add_argument("--samples", type=int, default=3, help="samples a prompt, all from seed 0")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    import shape_quality as sq

    from gimdiff_cli import shape_metrics as sm
    from gimdiff_cli.api import model_smoothing
    from gimdiff_cli.generate import GenerateRequest, generate
    from gimdiff_cli.models.default import default_model
    from gimdiff_cli.runtime import open_backend
    from gimdiff_cli.synth.categories import CATEGORIES

    model = args.model or default_model("auto")
    backend = open_backend(model)
    settings = {**sq.DEFAULT_EXTRACT, **model_smoothing(backend.settings.get("defaults", {}))}
    rows, doc = [], {}
    for c in CATEGORIES:
        clouds = []  # (noise row, cloud)
        for prompt in sq.prompts_for(c):
            gims = generate(backend, GenerateRequest(prompt=prompt, num_samples=args.samples, seed=0)).gims
            clouds += [(k, sq.score_gim(g, settings, 2048, 0)[0]) for k, g in enumerate(gims)]
        same, other = [], []
        for (ka, a), (kb, b) in itertools.combinations(clouds, 2):
            if a is not None and b is not None:
                (same if ka == kb else other).append(sm.chamfer(a, b) * 1e3)
        doc[c] = {"same_noise": float(np.mean(same)), "other_noise": float(np.mean(other))}
        rows.append([c, f"{doc[c]['same_noise']:.2f}", f"{doc[c]['other_noise']:.2f}",
                     f"{doc[c]['other_noise'] / doc[c]['same_noise']:.1f}"])
    print(f"{model} ({machine()}); {len(sq.prompts_for('chair'))} prompts a category x {args.samples} samples, seed 0\n")
    print(table(["category", "Chamfer, same noise (other prompt)", "Chamfer, other noise", "ratio"], rows))
    closer = sum(d["other_noise"] > d["same_noise"] for d in doc.values())
    print(f"\nsame-noise pairs closer than the others in {closer} of {len(doc)} categories")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "model": str(model), "samples": args.samples,
                                         "categories": doc}, indent=1) + "\n")
        print(f"json: {args.json}")


if __name__ == "__main__":
    main()
