# A/B of the geometry branch's width on the embedded model's trained base (session 21,
# docs/default-model.md, "Where the proportions go"): a fresh branch, one short pair stage, no EMA
# (an average over 0.999 would reach back to the random start in a run this short).
#
#   python -m gimdiff_cli.train.fresh_branch gimdiff_cli/assets/default_model/torch /tmp/w2_start --width 2
#   gimdiff train configs/width_ab.yaml -o runs/width_ab/w2 --set base.path=/tmp/w2_start
#   python -m gimdiff_cli.train.fresh_branch gimdiff_cli/assets/default_model/torch /tmp/w1_start --width 1
#   gimdiff train configs/width_ab.yaml -o runs/width_ab/w1 --set base.path=/tmp/w1_start [--set "stages.*.steps=2000"]
#   python benchmarks/proportions.py --model runs/width_ab/w2/model --validation --no-samples \
#       --timesteps 0,49,299,499 --slots runs/default/gims_slots/slots.json --per-category 48
#
# runs/default/gims_slots is this machine's `default_data --layout slots` output; where its slot
# templates differ from the shipped model's (6 of 12 categories here), the base paints another
# layout than the branch learns, the same for both arms.

data: {path: runs/default/gims_slots, rotations: [0], num_workers: 0}
base: {path: gimdiff_cli/assets/default_model/torch}   # replaced by --set base.path=START (above)
stages:
  - {kind: pair, resolution: 64, batch_size: 32, steps: 1000, lr: 5.0e-4, warmup: 100, lr_schedule: cosine}
precision: fp32
ema: {enabled: false}
checkpoint_every: 250
keep_checkpoints: 1
log_every: 50
seed: 0
caption_dropout: 0.1
validation: null
