# ProMP from 20 demonstrations (Paraschos et al. 2013): per-demo ridge regression and the
# maximum-likelihood Gaussian over the weights of both dimensions jointly (closed form, one step).
# EM with observation noise: --model.init_args.method em
# ProDMP instead: --model.init_args.model.class_path torchmi.dmp.ProDMP
# Run: torchmi fit --config configs/promp_demos.yaml   (seconds on a CPU)
name: promp_demos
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
      class_path: torchmi.dmp.ProMP
      init_args:
        n_dims: 2
        n_basis: 15
    method: ridge
data:
  class_path: torchmi.training.data.DemoSetData
  init_args:
    n_demos: 20
    shape: min_jerk_sine
    n_steps: 201
    n_dims: 2
    spread: 0.1
    seed: 0
