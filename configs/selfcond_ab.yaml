# The self-conditioning A/B of session 15 (docs/default-model.md, "Self-conditioning"): the first
# pair stage of configs/default.yaml, on bled atlases, from the trained albedo VAE and base of the
# bled recipe run, with a fresh self-conditioned geometry branch:
#
#   gimdiff train configs/default.yaml -o runs/default/run_bleed --set data.albedo_background=bleed
#                                          # the control: stages 1-2 make the base, stage 3 is the A
#   python benchmarks/pair_from_checkpoint.py runs/default/run_bleed/checkpoints/step_NNNNNNNN \
#       runs/default/selfcond_start --self-condition          # any checkpoint after its base stage
#   gimdiff train configs/selfcond_ab.yaml -o runs/default/selfcond_run    # the B
#
# Session 15 ran it with the start bundle and run in /work/ab (`--set base.path=/work/ab/selfcond_start`),
# from a checkpoint of step 6250. Checkpoints every 100 steps, so that both runs can be measured at
# the same stage step (`python -m gimdiff_cli.train.snapshot`).
data:
  path: runs/default/gims_slots
  rotations: [0]
  num_workers: 0
  albedo_background: bleed
base:
  path: runs/default/selfcond_start
  geometry_encoding: patch
  geometry_scale: 0.25
  geometry_self_condition: true
stages:
  - {kind: pair, resolution: 64, batch_size: 32, steps: 6000, lr: 5.0e-4, warmup: 200, lr_schedule: cosine}
precision: fp32
ema: {enabled: true, decay: 0.999}
checkpoint_every: 100
keep_checkpoints: 3
log_every: 50
seed: 0
caption_dropout: 0.1
validation: null
gradient_checkpointing: false
compile: false
