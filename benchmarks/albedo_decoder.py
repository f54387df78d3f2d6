"""A trained albedo VAE's decoder fine-tuned alone: black against bled targets. One run a variant.

    python benchmarks/albedo_decoder.py TORCH_BUNDLE --target black|bleed --refs DIR
                                        [--data runs/default/gims_slots] [--steps 3000] [--json OUT.json]

The decoder-only stage of configs/default.yaml (`decoder_only: true`: the encoder, and so every
latent the base and pair learned, stays as it is), run outside `gimdiff train` so that the two
variants see the same batches: AdamW 5e-4, 50 warmup steps, cosine to 10 %, batch 16,
albedo_vae_loss, gradient clip 1, posterior samples as training draws them. The encoder reads the
atlases as it was trained on them (black outside the charts); the decoder's target is either the
same atlas (`black`: what the shipped stage did) or the atlas bled, each background pixel set to
its nearest chart pixel's colour (`bleed`): exported textures are bled anyway, and a bled target
asks for no sharp chart edge, which a factor-4 decoder can only ring around. Prints, every 500
steps, the round trip of shape_quality's reported references (`--refs`: their slot-layout GIMs,
e.g. WORK/synth_seed1_slots64 after an albedo_roundtrip.py --work WORK run) in /255 per object
inside the mask, and their border and pattern pixels (albedo_roundtrip.py's kinds). One thread.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402  (sets one thread per library before numpy)

import numpy as np  # noqa: E402
from albedo_background import atlases  # noqa: E402
from albedo_roundtrip import per_object, pixel_kinds, round_trip_error  # noqa: E402


def evaluate(vae, refs_albedo: np.ndarray, inside: np.ndarray, kinds: dict) -> dict:
    err = round_trip_error(vae, refs_albedo)
    return {"per_object": float(per_object(err, inside).mean()),
            **{k: float(err[sel].mean()) for k, sel in kinds.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bundle", type=Path, help="a torch bundle: its albedo VAE is the start")
    ap.add_argument("--target", choices=("black", "bleed"), required=True)
    ap.add_argument("--refs", type=Path, required=True, help="reference GIMs in the bundle's slot templates")
    ap.add_argument("--data", type=Path, default=Path("runs/default/gims_slots"), help="training atlases (64 px)")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    import torch

    from gimdiff_cli.models.albedo_vae import albedo_vae_loss
    from gimdiff_cli.models.bundle import load_bundle

    torch.set_num_threads(1)
    torch.manual_seed(0)
    vae = load_bundle(args.bundle).albedo_vae.float()
    for p in vae.parameters():
        p.requires_grad_(False)
    params = [p for p in vae.decoder.parameters()] + [p for p in vae.post_quant_conv.parameters()]
    for p in params:
        p.requires_grad_(True)
    inputs, mask = atlases(args.data, bleed=False)
    targets = atlases(args.data, bleed=True)[0] if args.target == "bleed" else inputs
    ra, rm = atlases(args.refs, bleed=False)
    refs_albedo, inside = ra.numpy(), rm[:, 0].numpy() > 0
    kinds = {k: v for k, v in pixel_kinds(refs_albedo, inside).items() if k != "flat"}
    vae.eval()  # no dropout or batch norm in it: eval only keeps diffusers from tracking anything
    marks = {0: evaluate(vae, refs_albedo, inside, kinds)}
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=0.01)
    g = torch.Generator().manual_seed(0)
    for s in range(args.steps):
        f = (s + 1) / 50 if s < 50 else 0.1 + 0.45 * (1 + math.cos(math.pi * (s - 50) / (args.steps - 50)))
        for group in opt.param_groups:
            group["lr"] = args.lr * f
        idx = torch.randint(0, len(inputs), (16,), generator=g)
        with torch.no_grad():
            post = vae.encode(inputs[idx]).latent_dist
            z = post.mean + post.std * torch.randn(post.mean.shape, generator=g)
        rec = vae.decode(z).sample
        loss = albedo_vae_loss(rec, targets[idx], mask[idx]).loss
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if (s + 1) % 500 == 0 or s + 1 == args.steps:
            marks[s + 1] = evaluate(vae, refs_albedo, inside, kinds)
            print(f"step {s + 1}: {marks[s + 1]}", flush=True)
    print(f"\nalbedo decoder fine-tune, target {args.target}, references' round trip (/255); {machine()}\n")
    print(table(["step", "per object", "border", "pattern"],
                [[m, *(f"{r[k]:.2f}" for k in ("per_object", "border", "pattern"))] for m, r in marks.items()]))
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "target": args.target, "steps": args.steps,
                                         "marks": marks}, indent=1))


if __name__ == "__main__":
    main()
