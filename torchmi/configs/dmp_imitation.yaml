# DMP imitation (seed §2.2.1, Fig. 5.7): a 2-D primitive with 50 basis functions learns a
# minimum-jerk movement with a sine detour by global least squares (closed form, one step).
# Gradient variant: --model.init_args.method gradient --trainer.max_steps 300
# Run: torchmi fit --config configs/dmp_imitation.yaml   (seconds on a CPU)
name: dmp_imitation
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
