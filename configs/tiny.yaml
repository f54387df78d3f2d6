# Every stage in miniature, on the CPU, in about two minutes (docs/training.md):
#
#   python -m gimdiff_cli.train.sample_data runs/sample     # 8 procedural meshes -> GIMs, a tiny SD folder
#   gimdiff train configs/tiny.yaml -o runs/tiny            # vae -> albedo_vae -> base -> pair
#   gimdiff generate "a red box" --model runs/tiny/model -o box.glb
#
# Relative paths are taken from the working directory (run from the repository root). The models
# are a few hundred thousand parameters and 8 objects: the point is that every code path runs and
# every loss falls, not a useful model.

data:
  path: runs/sample/gims          # `gimdiff convert` output: 64 px GIMs, trained at 32 (chart-aware pooling)
  rotations: [0, 90, 180, 270]
  num_workers: 0                  # GIMs of 64 px load in well under a millisecond

base:
  path: runs/sample/tiny_sd       # an SD-shaped folder: made into RUN_DIR/init_bundle by init-model

stages:
  # Tiny models from scratch take learning rates ~30-60x the paper's 3e-5 (which fine-tunes
  # next to a pretrained SD UNet); short warmups because the runs are short.
  - {kind: vae,  resolution: 32, batch_size: 8, steps: 200, lr: 2.0e-3, warmup: 20}
  # A tiny base made from scratch has a random albedo VAE: train it before its UNet learns its latents.
  - {kind: albedo_vae, resolution: 32, batch_size: 8, steps: 150, lr: 2.0e-3, warmup: 20}
  # The base stage trains the tiny base UNet itself (text -> albedo latents): tiny bases only.
  - {kind: base, resolution: 32, batch_size: 8, steps: 150, lr: 1.0e-3, warmup: 20}
  # The method: frozen base, geometry branch + exchange layers, loss on both latents.
  - {kind: pair, resolution: 32, batch_size: 8, steps: 150, lr: 1.0e-3, warmup: 20}

precision: fp32                   # bf16 autocast pays off on GPUs, not on this CPU
ema: {enabled: true, decay: 0.99} # ~100-step average: long enough to smooth, short enough for 150 steps
checkpoint_every: 100
keep_checkpoints: 2
log_every: 10
seed: 0
caption_dropout: 0.1
validation: {prompts: [a red box, a white ball], every: 1000, steps: 10}  # once, at the end of the pair stage
gradient_checkpointing: false     # nothing to save at 32 px; on at 768 px
compile: false
