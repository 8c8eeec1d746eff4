# Cartesian DMP (position + unit-quaternion orientation) imitating one pose demonstration
# (closed form, one step); logs the position RMSE (m) and the orientation RMSE (rad).
# Run: torchmi fit --config configs/cartesian_imitation.yaml   (seconds on a CPU)
name: cartesian_imitation
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 1
  max_epochs: -1
  deterministic: true
  log_every_n_steps: 1
model:
  class_path: torchmi.training.lightning.PrimitiveRun
  init_args:
    model:
      class_path: torchmi.dmp.CartesianDMP
      init_args:
        n_basis: 30
data:
  class_path: torchmi.training.data.DemoSetData
  init_args:
    shape: min_jerk
    n_steps: 501
    poses: true
