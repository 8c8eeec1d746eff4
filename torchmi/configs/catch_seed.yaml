# The seed's setting, kept so that the earlier tables stay reproducible: catch_mental without a
# body (the hand follows the plan exactly and on time, pure kinematics) in torchmi's world.
# Run: torchmi catch --config catch_seed   (~15 s on a CPU)
name: catch_seed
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
    chi: 30
    cycles: 4
    imagined_reward_weight: 1.0
    n_eval: 300
    world_model: graybox
    fit_iter: 30
    obstacles: false
    preselect: false
    seed: 0
    world: torch
    body: false
