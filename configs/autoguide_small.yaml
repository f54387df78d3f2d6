# A small guide for autoguidance (Karras et al. 2024; measured in session 17, not adopted: see
# docs/default-model.md, "Autoguidance"): the recipe's base and first pair stage at about a quarter
# of the width (UNet 16-32-64) and half the pair steps, on the bled data. Its base folder:
#   train.tiny_base.write_tiny_sd(runs/autoguide/small_sd, seed=1, unet_channels=(16, 32, 64),
#       vae_channels=(16, 32, 64), sample_size=16, head_width=16, text_encoder=<the default model's>)
# with the bled run's trained albedo VAE copied in as its vae/ (config and weights), so that the
# guide and the guided model share the albedo latents.
data:
  path: runs/default/gims_slots
  rotations: [0]
  num_workers: 0
  albedo_background: bleed
base:
  path: runs/autoguide/small_sd
  geometry_encoding: patch
  geometry_scale: 0.25
stages:
  - {kind: base, resolution: 64, batch_size: 32, steps: 2500, lr: 5.0e-4, warmup: 100, lr_schedule: cosine}
  - {kind: pair, resolution: 64, batch_size: 32, steps: 3000, lr: 5.0e-4, warmup: 200, lr_schedule: cosine}
precision: fp32
ema: {enabled: true, decay: 0.999}
checkpoint_every: 250
keep_checkpoints: 2
log_every: 50
seed: 0
caption_dropout: 0.1
validation: null
gradient_checkpointing: false
compile: false
