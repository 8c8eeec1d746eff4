# The main job (`torchmi catch`). Until the mental-training pipeline (tm.MentalTraining) lands,
# this runs the DMP imitation demo of dmp_imitation.yaml and prints its reproduction error.
# Run: torchmi catch   (seconds on a CPU)
name: catch_mental
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 1
  max_epochs: -1
  deterministic: true
  log_every_n_steps: 1
model:
  class_path: torchmi.training.lightning.DMPRun
  init_args:
    model:
      class_path: torchmi.dmp.DMP
      init_args:
        n_dims: 2
        n_basis: 50
        alpha_z: 25.0
    method: lstsq
data:
  class_path: torchmi.training.data.DemoData
  init_args:
    shape: min_jerk_sine
    n_steps: 501
    n_dims: 2
    duration: 1.0
