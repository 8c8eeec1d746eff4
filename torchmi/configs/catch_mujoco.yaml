# catch_mental in MuJoCo (tm.MujocoWorld, the `mujoco` extra): the ball flies with MuJoCo's fluid
# drag and the arm (the same masses, friction, servo and torque limits) moves in MuJoCo, an
# independent physics engine; the robot learns its world model and its body model from what it
# observes there. Otherwise as catch_mental: 4 cycles of 10 physical and 30 imagined throws,
# held-out success on 300 physical (MuJoCo) throws after each cycle.
# Run: torchmi catch --config catch_mujoco
name: catch_mujoco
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
    world: mujoco
    body: true
    body_model: learned
    body_fit_iter: 3
