# Catching with physical practice only (chi = 0): the baseline of catch_mental.yaml, the same
# arm and body, primitives, 10 physical throws per cycle and held-out evaluation, no imagined
# throws.
# Run: torchmi fit --config configs/catch_physical.yaml   (a few seconds on a CPU)
name: catch_physical
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_epochs: -1
  deterministic: true
  log_every_n_steps: 1
model:
  class_path: torchmi.training.lightning.MentalTrainingRun
  init_args:
    eta: 10
    chi: 0
    cycles: 4
    imagined_reward_weight: 1.0
    n_eval: 300
    world_model: graybox
    fit_iter: 30
    obstacles: false
    preselect: false
    seed: 0
    world: torch
    body: true
