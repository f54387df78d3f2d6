"""Does bleeding chart colours into the atlas background help an albedo VAE learn? Two from-scratch runs.

    python benchmarks/albedo_background.py [--data runs/default/gims_slots] [--work DIR] [--slots T.json]
                                           [--steps 800]

Trains the default model's albedo VAE architecture (runs/default/tiny_sd/vae, seed 0) twice on the
same training atlases, the same batches and the schedule of an `albedo_vae` stage (AdamW 1e-3, 50
warmup steps, cosine to 10 %: train.loop.lr_at; batch 16, albedo_vae_loss, gradient clip 1), once
on the atlases as they are (black background) and once with every background pixel set to the
colour of its nearest chart pixel (train.data.bled, as texture padding does), and prints the
round-trip error inside the mask of shape_quality's reported references laid out in the data's
slot templates (albedo_roundtrip.references; `--work` reuses shape_quality's cache) every 200
steps: /255 per object, averaged per category, then over categories. One thread a run; the two
runs take about 10 minutes each on the 2-core development machine.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402  (sets one thread per library before numpy)

import numpy as np  # noqa: E402
from albedo_roundtrip import bleed_all, load_atlases, references, summarise  # noqa: E402


def atlases(folder: Path):
    """Every GIM in `folder`, read once -> torch (N, 3, 64, 64) float32 albedo in [-1, 1] with a black
    background, the same bled, and (N, 1, 64, 64) float32 mask."""
    import torch

    albedo, mask = load_atlases(sorted(folder.glob("*.npz")))
    return (torch.from_numpy(albedo), torch.from_numpy(bleed_all(albedo, mask)),
            torch.from_numpy(mask[:, None].astype(np.float32)))


def run(vae_config: Path, inputs, mask, refs: tuple[np.ndarray, np.ndarray, list[str]], steps: int) -> list[float]:
    """Train one VAE from scratch on `inputs` -> the references' error (/255, per object) every 200 steps."""
    import torch
    from diffusers import AutoencoderKL

    from gimdiff_cli.models.albedo_vae import albedo_vae_loss
    from gimdiff_cli.train.config import StageConfig
    from gimdiff_cli.train.loop import lr_at

    torch.manual_seed(0)
    vae = AutoencoderKL.from_config(AutoencoderKL.load_config(vae_config))
    stage = StageConfig(kind="albedo_vae", steps=steps, lr=1e-3, warmup=50, lr_schedule="cosine")
    opt = torch.optim.AdamW(vae.parameters(), lr=stage.lr, weight_decay=stage.weight_decay)
    g = torch.Generator().manual_seed(0)
    errors = []
    for s in range(steps):
        for group in opt.param_groups:
            group["lr"] = lr_at(stage, s)
        idx = torch.randint(0, len(inputs), (16,), generator=g)
        post = vae.encode(inputs[idx]).latent_dist
        rec = vae.decode(post.mean + post.std * torch.randn(post.mean.shape, generator=g)).sample
        loss = albedo_vae_loss(rec, inputs[idx], mask[idx], post).loss
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vae.parameters(), stage.grad_clip)
        opt.step()
        if (s + 1) % 200 == 0 or s + 1 == steps:
            vae.eval()
            errors.append(summarise(vae, *refs)["per_object"])
            vae.train()
    return errors


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("runs/default/gims_slots"), help="training atlases (64 px)")
    ap.add_argument("--work", type=Path, help="cache folder for the references (shape_quality's --work)")
    ap.add_argument("--slots", type=Path, metavar="TEMPLATES.json", help="default: the data's own slots.json")
    ap.add_argument("--vae", type=Path, default=Path("runs/default/tiny_sd/vae"), help="the VAE's config folder")
    ap.add_argument("--steps", type=int, default=800)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    black, bled, mask = atlases(args.data)
    ref_albedo, ref_mask, categories = references(args.work, args.slots or args.data / "slots.json", 12)
    refs = {"black background": (ref_albedo, ref_mask, categories),
            "bled background": (bleed_all(ref_albedo, ref_mask), ref_mask, categories)}
    rows = {name: run(args.vae, inputs, mask, refs[name], args.steps)
            for name, inputs in (("black background", black), ("bled background", bled))}
    marks = [min(200 * (k + 1), args.steps) for k in range(len(next(iter(rows.values()))))]
    print(f"albedo VAE from scratch, references' round trip (/255 per object, inside the mask); {machine()}\n")
    print(table(["background", *(f"step {m}" for m in marks)], [[n, *(f"{e:.2f}" for e in r)] for n, r in rows.items()]))


if __name__ == "__main__":
    main()
