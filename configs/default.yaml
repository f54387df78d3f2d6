# The embedded default model (docs/default-model.md): the paper's recipe in miniature, on a CPU.
#
#   python -m gimdiff_cli.train.default_data runs/default --layout slots
#                                                               # synth -> convert (256 px) -> slot layouts at 64 px -> tiny SD-shaped base
#   gimdiff train configs/default.yaml -o runs/default/run     # the seven stages below (about 4 h to 4 h 50 min, 2 cores)
#   python -m gimdiff_cli.models.default runs/default/run/model --steps 20 --guidance 3 --geometry-guidance 2 \
#       --smooth 2 --smooth-radius 4                           # -> gimdiff_cli/assets/default_model
#
# Relative paths are taken from the working directory (run from the repository root).

data:
  # `gimdiff synth all` converted, captions joined, and laid out in one slot layout per category
  # (convert/slots.py, core slots; the templates in its slots.json): the packed atlases' layouts
  # varied within a category and samples blended them (issue 14, session 9). runs/default/gims holds
  # the packed atlases (64 px, charts 4 px apart) that the models before session 10 trained on.
  path: runs/default/gims_slots
  rotations: [0]                  # synth atlases share a layout per category: rotating them only makes a tiny model's task harder
  num_workers: 0

base:
  path: runs/default/tiny_sd      # UNet (32, 64, 128), VAE factor 4, the MiniLM sentence encoder (default_data.py)
  # Geometry as lossless 4x4 pixel patches (80 channels a latent pixel), the geometry branch predicting
  # x0: at 64 px a CPU-trained geometry VAE moved positions by a whole pixel spacing (issue 14).
  geometry_encoding: patch
  # The patches x 0.25 before diffusion (input scaling): at 1 their layout was legible at t = 900 and
  # sampling fixed it within 3-4 of 20 steps; at 0.25 it forms over about 10 (session 8).
  geometry_scale: 0.25

stages:
  # The base's own VAE (it starts random: a base made from scratch). The geometry needs none (patches).
  - {kind: albedo_vae, resolution: 64, batch_size: 16, steps: 1600, lr: 1.0e-3, warmup: 50, lr_schedule: cosine}
  # The base: text -> albedo latents, trained here and then frozen (it stands in for Stable Diffusion).
  - {kind: base,       resolution: 64, batch_size: 32, steps: 2500, lr: 5.0e-4, warmup: 100, lr_schedule: cosine}
  # The method: frozen base, geometry branch + exchange layers, loss on both streams.
  - {kind: pair,       resolution: 64, batch_size: 32, steps: 6000, lr: 5.0e-4, warmup: 200, lr_schedule: cosine}
  # A second pair cycle, warm-restarted lower: the first one's loss was still falling at its end (issue 14).
  - {kind: pair,       resolution: 64, batch_size: 32, steps: 4000, lr: 2.5e-4, warmup: 100, lr_schedule: cosine}
  # A third, warm-restarted again (session 13): the loss still fell (geometry 0.072 -> 0.067) and so did MMD.
  - {kind: pair,       resolution: 64, batch_size: 32, steps: 5000, lr: 2.0e-4, warmup: 100, lr_schedule: cosine}
  # The albedo VAE's decoder alone, last (its encoder and so every latent the base and pair learned
  # stay as they are): 10 minutes that take its training L1 0.107 -> 0.082.
  - {kind: albedo_vae, resolution: 64, batch_size: 16, steps: 1500, lr: 5.0e-4, warmup: 50, lr_schedule: cosine, decoder_only: true}
  # Again, longer, toward bled targets (session 14; configs/default_albedo_decoder.yaml ran it on its
  # own): the decoder is no longer asked for chart edges that no exported texture shows; 20 minutes
  # that take the references' round trip 7.80 -> 6.18/255 per object (borders 11.0 -> 5.9).
  - {kind: albedo_vae, resolution: 64, batch_size: 16, steps: 4000, lr: 5.0e-4, warmup: 50, lr_schedule: cosine, decoder_only: true, bleed_target: true}

precision: fp32                   # bf16 autocast was slower than fp32 for small UNets on this CPU
ema: {enabled: true, decay: 0.999}
checkpoint_every: 250
keep_checkpoints: 2
log_every: 50
seed: 0
caption_dropout: 0.1
validation: {prompts: [a red mushroom with white spots, a blue mug], every: 100000, steps: 20, guidance: 5.0}
gradient_checkpointing: false
compile: false
