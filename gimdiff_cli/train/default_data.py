"""The default model's training set and start folder, made by this project's own tools.

    python -m gimdiff_cli.train.default_data OUT [--per-category 150] [--workers 2] [--seed 0]

writes
    OUT/synth/          `gimdiff synth all`: GLBs and captions.jsonl (the held-out colour-object
                        pairs left out: the evaluation prompts for them)
    OUT/gims/           `gimdiff convert` batch output at 64 px, captions joined (manifest.jsonl)
    OUT/gims_slots/     with --layout slots: the same objects in one slot layout per category
                        (convert/slots.py), from a conversion at 256 px in OUT/gims256/;
                        templates in OUT/gims_slots/slots.json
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
# Slot layouts are resampled from conversions at this multiple of RESOLUTION, so that large charts
# are averaged down from their pixels rather than picked from them (convert/slots.py).
SLOT_SOURCE_FACTOR = 4
# The base: three UNet levels (16, 8, 4 latent pixels), cross-attention in the first two and the
# middle, 32 channels a head; a 3-level VAE (factor 4). About 3.4 M parameters a UNet, so the
# pair, both VAEs and the encoder ship in under 60 MB (float16 weights).
BASE = dict(unet_channels=(32, 64, 128), layers_per_block=1, vae_channels=(16, 32, 64), sample_size=16, head_width=32)


def make_default_data(out: str | Path, per_category: int = 150, workers: int = 2, seed: int = 0,
                      progress=None, layout: str = "atlas", core_penalty: float | None = None) -> dict[str, Path]:
    """synth -> convert -> tiny SD folder under `out` (module docstring). A rerun reuses the
    converted GIMs (the batch resumes). layout "slots" also writes OUT/gims_slots (core_penalty:
    slots.fit_template's, None for its default). Raises RuntimeError when an object fails to convert."""
    from gimdiff_cli.synth.writer import plan, write_dataset
    from gimdiff_cli.train.tiny_base import write_tiny_sd

    if layout not in ("atlas", "slots"):
        raise ValueError(f"layout {layout!r}: want 'atlas' or 'slots'")
    out = Path(out)
    paths = write_dataset(plan("all", per_category), out / "synth", seed=seed)
    captions = paths[-1]
    convert_all(out / "synth", out / "gims", RESOLUTION, captions, workers, progress, gap=CHART_GAP)
    sd = write_tiny_sd(out / "tiny_sd", seed=seed, text_encoder=ASSETS / "text_encoder", **BASE)
    paths = {"synth": out / "synth", "gims": out / "gims", "tiny_sd": sd}
    if layout == "slots":
        paths["gims_slots"] = make_slot_data(out / "synth", out, captions, workers, progress, core_penalty)
    return paths


def convert_all(synth: Path, out: Path, resolution: int, captions: Path, workers: int, progress, **kw) -> None:
    """`gimdiff convert` of the synth folder (the batch resumes); RuntimeError when an object fails."""
    from gimdiff_cli.convert.batch import run_batch

    summary = run_batch(synth, out, resolution=resolution, workers=workers, captions=captions, progress=progress, **kw)
    bad = [r for r in summary.rows if r["status"] == "error"]
    if bad:
        raise RuntimeError(f"{len(bad)} synth objects did not convert, e.g. {bad[0]['source']}: {bad[0].get('reason')}")


def category_of(source: str) -> str:
    """A synth object's category from its file name (`synth.categories.object_id`: chair_0007.glb)."""
    return Path(source).stem.rsplit("_", 1)[0]


def make_slot_data(synth: Path, out: Path, captions: Path, workers: int = 2, progress=None,
                   core_penalty: float | None = None) -> Path:
    """The synth objects converted at SLOT_SOURCE_FACTOR x RESOLUTION (OUT/gims256), then laid
    out in one slot template per category at RESOLUTION, CHART_GAP apart (OUT/gims_slots)."""
    from gimdiff_cli.convert.slots import slot_folder

    high = out / f"gims{RESOLUTION * SLOT_SOURCE_FACTOR}"
    convert_all(synth, high, RESOLUTION * SLOT_SOURCE_FACTOR, captions, workers, progress)
    extra = {} if core_penalty is None else {"core_penalty": core_penalty}
    slot_folder(high, out / "gims_slots", category_of, RESOLUTION, gap=CHART_GAP, **extra)
    return out / "gims_slots"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--per-category", type=int, default=150)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--layout", choices=("atlas", "slots"), default="atlas",
                    help="slots: also write OUT/gims_slots, one slot layout per category (convert/slots.py)")
    ap.add_argument("--slot-core-penalty", type=float, default=None,
                    help="slots.fit_template's core_penalty (default its own; 0: session 9's first slot run)")
    args = ap.parse_args(argv)

    def progress(done: int, total: int, row: dict) -> None:
        if done % 100 == 0 or done == total:
            print(f"converted {done}/{total}", file=sys.stderr, flush=True)

    paths = make_default_data(args.out, args.per_category, args.workers, args.seed, progress, args.layout,
                              args.slot_core_penalty)
    for path in paths.values():
        print(path)


if __name__ == "__main__":
    main()
