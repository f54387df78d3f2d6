# Session 20's A/B of the x0 loss's weight cap (docs/default-model.md, "Proportions"): the shipped pair
# fine-tuned for 1200 more steps with geometry_loss_cap 100 against configs/gradient_ab.yaml's control
# (the same 1200 steps at the default cap 5, without the gradient term): the same batches, noise and
# timesteps (seed 0), this machine's 256 px GIMs laid out with the shipped templates (the data
# command is in configs/gradient_ab.yaml's header).
#
#   gimdiff train configs/loss_cap_ab.yaml -o runs/default/loss_cap_ab/cap100
#   gimdiff train configs/gradient_ab.yaml -o runs/default/gradient_ab/ctrl --set stages.0.geometry_gradient_loss=0
#   python benchmarks/proportions.py --validation --model runs/default/loss_cap_ab/cap100/model

data: {path: runs/default/gims_slots_shipped, rotations: [0], num_workers: 0}
base: {path: gimdiff_cli/assets/default_model/torch}
stages:
  - {kind: pair, resolution: 64, batch_size: 32, steps: 1200, lr: 1.0e-4, warmup: 50, lr_schedule: cosine, geometry_loss_cap: 100.0}
precision: fp32
ema: {enabled: true, decay: 0.999}
checkpoint_every: 250
keep_checkpoints: 2
log_every: 50
seed: 0
caption_dropout: 0.1
validation: null
