# Session 19's A/B of the position-gradient loss (docs/default-model.md, "A loss on position
# gradients"): the shipped pair fine-tuned for 1200 more steps, with the term (1.0) and without it (0),
# the same batches, noise and timesteps (seed 0). The data are this machine's 256 px GIMs laid out
# with the shipped model's slot templates, so that the layout is the one the pair learned:
#
#   python -c "from gimdiff_cli.convert.slots import slot_folder, load_templates; \
#       from gimdiff_cli.train.default_data import category_of, CHART_GAP, RESOLUTION; \
#       slot_folder('runs/default/gims256', 'runs/default/gims_slots_shipped', category_of, RESOLUTION, gap=CHART_GAP, \
#                   templates=load_templates('gimdiff_cli/assets/default_model/torch/slots.json'))"
#   gimdiff train configs/gradient_ab.yaml -o runs/default/gradient_ab/grad
#   gimdiff train configs/gradient_ab.yaml -o runs/default/gradient_ab/ctrl --set stages.0.geometry_gradient_loss=0
#   gimdiff train configs/gradient_ab.yaml -o runs/default/gradient_ab/grad_lo --set stages.0.lr=3.0e-5
#   python benchmarks/shape_quality.py --chart-gap 4 --no-roundtrip --validation --sample-seed S \
#       --model runs/default/gradient_ab/grad/model --steps 20 --guidance 3 --geometry-guidance 2 \
#       --guidance-interval 1,5.42 --extract smooth=2 --extract smooth_radius=4 \
#       --slots gimdiff_cli/assets/default_model/torch/slots.json        # S = 0, 100, 200

data: {path: runs/default/gims_slots_shipped, rotations: [0], num_workers: 0}
base: {path: gimdiff_cli/assets/default_model/torch}
stages:
  - {kind: pair, resolution: 64, batch_size: 32, steps: 1200, lr: 1.0e-4, warmup: 50, lr_schedule: cosine, geometry_gradient_loss: 1.0}
precision: fp32
ema: {enabled: true, decay: 0.999}
checkpoint_every: 250
keep_checkpoints: 2
log_every: 50
seed: 0
caption_dropout: 0.1
validation: null
