# The last stage of configs/default.yaml run on its own, from a trained default-model bundle: how the
# shipped model's albedo decoder was made in session 14 (docs/default-model.md, "How the shipped run
# was made"). That session's machine no longer held the run directory of sessions 10-13, so instead
# of resuming it with the stage added, this run started from the bundle shipped at commit 732123f
# (session 13's model; base.path below names the assets folder, which now holds this run's result):
#
#   git archive 732123f gimdiff_cli/assets/default_model | tar -x -C /tmp/v13
#   gimdiff train configs/default_albedo_decoder.yaml -o runs/default/albedo_decoder \
#       --set base.path=/tmp/v13/gimdiff_cli/assets/default_model/torch
#   python -m gimdiff_cli.models.default runs/default/albedo_decoder/model --steps 20 --guidance 3 \
#       --geometry-guidance 2 --smooth 2 --smooth-radius 4
#
# Only the albedo VAE's decoder trains (decoder_only): its encoder, and so every latent the base and
# pair learned, stays bit for bit, and so do the base and pair.

data:
  path: runs/default/gims_slots
  rotations: [0]
  num_workers: 0

base:
  path: gimdiff_cli/assets/default_model/torch   # the embedded model (session 14 ran it on session 13's: above)

stages:
  # Toward bled targets (bleed_target): the encoder reads the atlases as it was trained on them (black
  # outside the charts); the decoder is no longer asked for the sharp chart edge that no exported
  # texture shows (benchmarks/albedo_decoder.py measured it against black targets).
  - {kind: albedo_vae, resolution: 64, batch_size: 16, steps: 4000, lr: 5.0e-4, warmup: 50, lr_schedule: cosine, decoder_only: true, bleed_target: true}

precision: fp32
ema: {enabled: true, decay: 0.999}
checkpoint_every: 250
keep_checkpoints: 2
log_every: 50
seed: 0
validation: null
