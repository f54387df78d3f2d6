"""The default model's training set and start folder, made by this project's own tools.

    python -m gimdiff_cli.train.default_data OUT [--per-category 150] [--workers 2] [--seed 0]

writes
    OUT/synth/          `gimdiff synth all`: GLBs and captions.jsonl (the held-out colour-object
                        pairs left out: the evaluation prompts for them)
    OUT/gims/           `gimdiff convert` batch output at 64 px, captions joined (manifest.jsonl)
    OUT/tiny_sd/        an SD-shaped folder with a random UNet and VAE (the base, trained from
                        scratch by configs/default.yaml) and the shipped MiniLM sentence encoder

and prints those paths. configs/default.yaml trains on exactly this (docs/default-model.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gimdiff_cli.models.default import ASSETS

RESOLUTION = 64  # GIM size: 16 x 16 latents at VAE factor 4, a few thousand triangles an object
# Charts a whole latent cell (the factor, 4 px) apart, not convert's 2 px: the diffusion model fused
# neighbouring charts that lay half a cell apart (issue 14).
CHART_GAP = 4
# The base: three UNet levels (16, 8, 4 latent pixels), cross-attention in the first two and the
# middle, 32 channels a head; a 3-level VAE (factor 4). About 3.4 M parameters a UNet, so the
# pair, both VAEs and the encoder ship in under 60 MB (float16 weights).
BASE = dict(unet_channels=(32, 64, 128), layers_per_block=1, vae_channels=(16, 32, 64), sample_size=16, head_width=32)


def make_default_data(out: str | Path, per_category: int = 150, workers: int = 2, seed: int = 0,
                      progress=None) -> dict[str, Path]:
    """synth -> convert -> tiny SD folder under `out` (module docstring). A rerun reuses the
    converted GIMs (the batch resumes). Raises RuntimeError when an object fails to convert."""
    from gimdiff_cli.convert.batch import run_batch
    from gimdiff_cli.synth.writer import plan, write_dataset
    from gimdiff_cli.train.tiny_base import write_tiny_sd

    out = Path(out)
    paths = write_dataset(plan("all", per_category), out / "synth", seed=seed)
    captions = paths[-1]
    summary = run_batch(out / "synth", out / "gims", resolution=RESOLUTION, workers=workers, captions=captions,
                        progress=progress, gap=CHART_GAP)
    bad = [r for r in summary.rows if r["status"] == "error"]
    if bad:
        raise RuntimeError(f"{len(bad)} synth objects did not convert, e.g. {bad[0]['source']}: {bad[0].get('reason')}")
    sd = write_tiny_sd(out / "tiny_sd", seed=seed, text_encoder=ASSETS / "text_encoder", **BASE)
    return {"synth": out / "synth", "gims": out / "gims", "tiny_sd": sd}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--per-category", type=int, default=150)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    def progress(done: int, total: int, row: dict) -> None:
        if done % 100 == 0 or done == total:
            print(f"converted {done}/{total}", file=sys.stderr, flush=True)

    for path in make_default_data(args.out, args.per_category, args.workers, args.seed, progress).values():
        print(path)


if __name__ == "__main__":
    main()
