"""A fresh geometry branch on a run's trained base: the start bundle of an A/B run of pair stages.

    python benchmarks/pair_from_checkpoint.py RUN_DIR/checkpoints/step_N OUT [--self-condition] [--seed 0]

Takes the albedo VAE and base UNet (and their latent scales) of a checkpoint taken after the run's
`albedo_vae` and `base` stages, pairs that base with a fresh geometry clone and zero exchange
layers as `init-model` does (seeded the same way), and writes an untrained bundle with the run's
start bundle's settings. A config whose `base.path` is OUT then trains pair stages on exactly
the base the run's own pair stages see, so the two runs differ only in what the config changes
(docs/default-model.md, "Self-conditioning": OUT self-conditioned against the run itself).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine  # noqa: E402,F401  (sets one thread per library before numpy)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, help="a checkpoint after the run's base stage")
    ap.add_argument("out", type=Path, help="the bundle folder to write")
    ap.add_argument("--self-condition", action="store_true", help="a self-conditioned geometry branch")
    ap.add_argument("--seed", type=int, default=0, help="seed of the fresh geometry branch (init-model's)")
    args = ap.parse_args()
    import torch

    from gimdiff_cli.bundle_index import bundle_settings
    from gimdiff_cli.models.bundle import save_bundle
    from gimdiff_cli.models.pair import CollaborativeUNet
    from gimdiff_cli.train.snapshot import models_at

    models, cfg, state = models_at(args.checkpoint)
    kinds = [s.kind for s in cfg.stages][: state["stage"] + (1 if state["stage_done"] else 0)]
    if "base" not in kinds:
        sys.exit(f"{args.checkpoint}: taken before the run's base stage ended (stages done: {kinds})")
    torch.manual_seed(args.seed)
    pair = CollaborativeUNet.from_base(models.pair.base, models.pair.geometry_channels,
                                       geometry_self_condition=args.self_condition)
    settings = bundle_settings(models.index)
    settings["source"] = {**settings.get("source", {}), "base_from_checkpoint": str(args.checkpoint)}
    print(save_bundle(args.out, pair=pair, albedo_vae=models.albedo_vae, geometry_vae=models.geometry_vae,
                      text_model=getattr(models.text, "model", models.text),
                      tokenizer_dir=models.bundle / models.index["components"]["tokenizer"],
                      scheduler_config=models.scheduler_config, settings=settings))


if __name__ == "__main__":
    main()
