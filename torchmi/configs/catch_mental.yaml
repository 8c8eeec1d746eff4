# The main job (`torchmi catch`): a planar 2-link arm learns to catch thrown balls with a mixture
# of 9 movement primitives (tm.catching_momp) by mental training (seed §4.2): per cycle 10
# physical throws, capture (a gray-box world model and the throw distribution fitted to every
# flight so far), then 30 imagined throws in the learned world model; 4 cycles, one per epoch.
# train/eval_success: catch success on 300 fixed held-out physical throws after each cycle.
# Made the shipped checkpoint torchmi/checkpoints/catch_mental.ckpt (tm.load("catch_mental")).
# Run: torchmi catch   (or torchmi fit --config configs/catch_mental.yaml; ~15 s on a CPU)
name: catch_mental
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
    # the shipped checkpoint was made with the seed's per-flight regression as perception;
    # drop this line to perceive through the learned world model (MentalTraining's default)
    perception: regression
