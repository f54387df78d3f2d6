"""A trained albedo VAE's decoder fine-tuned alone: black against bled targets. One run a variant.

    python benchmarks/albedo_decoder.py TORCH_BUNDLE --target black|bleed [--work DIR] [--slots T.json]
                                        [--data runs/default/gims_slots] [--steps 3000] [--json OUT.json]

The decoder-only stage of configs/default.yaml (`decoder_only: true`: the encoder, and so every
latent the base and pair learned, stays as it is), run outside `gimdiff train` so that the two
variants see the same batches: the stage's schedule (AdamW 5e-4, 50 warmup steps, cosine to 10 %:
train.loop.lr_at), batch 16, albedo_vae_loss, gradient clip 1, posterior samples as training draws
them. The encoder reads the atlases as it was trained on them (black outside the charts); the
decoder's target is either the same atlas (`black`: what the shipped stage did) or the atlas bled,
each background pixel set to its nearest chart pixel's colour (`bleed`): exported textures are
bled anyway, and a bled target asks for no sharp chart edge, which a factor-4 decoder can only ring
around. Prints, every 500 steps, albedo_roundtrip.py's numbers for shape_quality's reported
references laid out in the bundle's slot templates (`--work` reuses shape_quality's cache): /255
per object (averaged per category, then over categories) inside the mask, and on border and
pattern pixels. One thread.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402  (sets one thread per library before numpy)

from albedo_background import atlases  # noqa: E402
from albedo_roundtrip import references, summarise  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bundle", type=Path, help="a torch bundle: its albedo VAE is the start")
    ap.add_argument("--target", choices=("black", "bleed"), required=True)
    ap.add_argument("--work", type=Path, help="cache folder for the references (shape_quality's --work)")
    ap.add_argument("--slots", type=Path, metavar="TEMPLATES.json",
                    help="the slot templates (default: those the bundle's model card names)")
    ap.add_argument("--data", type=Path, default=Path("runs/default/gims_slots"), help="training atlases (64 px)")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    import torch

    from gimdiff_cli.model_card import read_card, slot_templates
    from gimdiff_cli.models.albedo_vae import albedo_vae_loss
    from gimdiff_cli.models.bundle import load_bundle
    from gimdiff_cli.train.config import StageConfig
    from gimdiff_cli.train.loop import lr_at

    templates = args.slots or slot_templates(read_card(args.bundle))
    if templates is None:
        sys.exit(f"{args.bundle}: no model card names slot templates: pass --slots")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    vae = load_bundle(args.bundle).albedo_vae.float()
    for p in vae.parameters():
        p.requires_grad_(False)
    params = [p for p in vae.decoder.parameters()] + [p for p in vae.post_quant_conv.parameters()]
    for p in params:
        p.requires_grad_(True)
    inputs, bled, mask = atlases(args.data)
    targets = bled if args.target == "bleed" else inputs
    refs = references(args.work, templates, 12)
    vae.eval()  # no dropout or batch norm in it: eval only keeps diffusers from tracking anything
    marks = {0: summarise(vae, *refs)}
    stage = StageConfig(kind="albedo_vae", steps=args.steps, lr=args.lr, warmup=50, lr_schedule="cosine",
                        decoder_only=True, bleed_target=args.target == "bleed")
    opt = torch.optim.AdamW(params, lr=stage.lr, weight_decay=stage.weight_decay)
    g = torch.Generator().manual_seed(0)
    for s in range(args.steps):
        for group in opt.param_groups:
            group["lr"] = lr_at(stage, s)
        idx = torch.randint(0, len(inputs), (16,), generator=g)
        with torch.no_grad():
            post = vae.encode(inputs[idx]).latent_dist
            z = post.mean + post.std * torch.randn(post.mean.shape, generator=g)
        rec = vae.decode(z).sample
        loss = albedo_vae_loss(rec, targets[idx], mask[idx]).loss
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, stage.grad_clip)
        opt.step()
        if (s + 1) % 500 == 0 or s + 1 == args.steps:
            marks[s + 1] = summarise(vae, *refs)
            print(f"step {s + 1}: per object {marks[s + 1]['per_object']:.2f}", flush=True)
    print(f"\nalbedo decoder fine-tune, target {args.target}, references' round trip (/255); {machine()}\n")
    print(table(["step", "per object", "border", "pattern", "flat"],
                [[m, *(f"{r[k]:.2f}" for k in ("per_object", "border", "pattern", "flat"))] for m, r in marks.items()]))
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "target": args.target, "steps": args.steps,
                                         "marks": marks}, indent=1))


if __name__ == "__main__":
    main()
