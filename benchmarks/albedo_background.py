"""Does bleeding chart colours into the atlas background help an albedo VAE learn? Two from-scratch runs.

    python benchmarks/albedo_background.py [--data runs/default/gims_slots] [--refs DIR] [--steps 800]

Trains the default model's albedo VAE architecture (runs/default/tiny_sd/vae, seed 0) twice on the
same training atlases, the same batches and learning rates (AdamW 1e-3, 50 warmup steps, cosine to
10 %, batch 16, albedo_vae_loss, gradient clip 1), once on the atlases as they are (black
background) and once with every background pixel set to the colour of its nearest chart pixel
(mesh.texture.bleed_texture, as texture padding does), and prints the round-trip error inside the
mask of the references in `--refs` (shape_quality's reported references in the slot templates,
e.g. /tmp/sqwork/synth_seed1_slots64 after a shape_quality run) every 200 steps: mean absolute
error per object in /255. One thread a run; the two runs take about 10 minutes each on the 2-core
development machine.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402  (sets one thread per library before numpy)

import numpy as np  # noqa: E402
from albedo_roundtrip import load_atlases, per_object, round_trip_error  # noqa: E402


def atlases(folder: Path, bleed: bool):
    """(N, 3, 64, 64) float32 albedo in [-1, 1] and (N, 1, 64, 64) float32 mask of every GIM in `folder`,
    the background black or bled (data.albedo_background)."""
    import torch

    albedo, mask = load_atlases(sorted(folder.glob("*.npz")), "bleed" if bleed else "black")
    return torch.from_numpy(albedo), torch.from_numpy(mask[:, None].astype(np.float32))


def run(vae_config: Path, train, refs, steps: int) -> list[float]:
    """Train one VAE from scratch -> the references' error (/255, per object) every 200 steps."""
    import torch
    from diffusers import AutoencoderKL

    from gimdiff_cli.models.albedo_vae import albedo_vae_loss

    torch.manual_seed(0)
    vae = AutoencoderKL.from_config(AutoencoderKL.load_config(vae_config))
    opt = torch.optim.AdamW(vae.parameters(), lr=1e-3, weight_decay=0.01)
    g = torch.Generator().manual_seed(0)
    (ta, tm), (ra, rm) = train, refs
    refs_albedo, inside = ra.numpy(), rm[:, 0].numpy() > 0
    errors = []
    for s in range(steps):
        f = (s + 1) / 50 if s < 50 else 0.1 + 0.45 * (1 + math.cos(math.pi * (s - 50) / (steps - 50)))
        for group in opt.param_groups:
            group["lr"] = 1e-3 * f
        idx = torch.randint(0, len(ta), (16,), generator=g)
        post = vae.encode(ta[idx]).latent_dist
        rec = vae.decode(post.mean + post.std * torch.randn(post.mean.shape, generator=g)).sample
        loss = albedo_vae_loss(rec, ta[idx], tm[idx], post).loss
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(vae.parameters(), 1.0)
        opt.step()
        if (s + 1) % 200 == 0 or s + 1 == steps:
            vae.eval()
            errors.append(float(per_object(round_trip_error(vae, refs_albedo), inside).mean()))
            vae.train()
    return errors


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("runs/default/gims_slots"), help="training atlases (64 px)")
    ap.add_argument("--refs", type=Path, required=True, help="reference atlases in the same templates")
    ap.add_argument("--vae", type=Path, default=Path("runs/default/tiny_sd/vae"), help="the VAE's config folder")
    ap.add_argument("--steps", type=int, default=800)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    rows = {}
    for name, bleed in (("black background", False), ("bled background", True)):
        rows[name] = run(args.vae, atlases(args.data, bleed), atlases(args.refs, bleed), args.steps)
    marks = [min(200 * (k + 1), args.steps) for k in range(len(next(iter(rows.values()))))]
    print(f"albedo VAE from scratch, references' round trip (/255 per object, inside the mask); {machine()}\n")
    print(table(["background", *(f"step {m}" for m in marks)], [[n, *(f"{e:.2f}" for e in r)] for n, r in rows.items()]))


if __name__ == "__main__":
    main()
