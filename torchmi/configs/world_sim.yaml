# World model on simulated throws: a gray-box model (learnable gravity and drag plus a small MLP
# residual) learns the ball dynamics of tm.BallPhysics (drag, capture noise) from 32 throws by
# L-BFGS through RK4 rollouts; one step = one fit of n_iter iterations (warm-started).
# val/endpoint_error: mean distance (m) between the predicted and the observed end point of 16
# held-out flights seen for their first 40%.
# Run: torchmi fit --config configs/world_sim.yaml   (about ten seconds on a CPU)
name: world_sim
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 1
  max_epochs: -1
  deterministic: true
  log_every_n_steps: 1
model:
  class_path: torchmi.training.lightning.WorldModelRun
  init_args:
    model:
      class_path: torchmi.world.WorldModel
      init_args:
        kind: graybox
        dt: 0.05
        hidden: 32
    n_iter: 30
    n_physics: 20
    observed: 0.4
data:
  class_path: torchmi.training.data.SimulatedThrowsData
  init_args:
    n_train: 32
    n_val: 16
    seed: 0
