# The seed's mixture-of-experts experiment (§5.2.2): 3 linear experts on 300 noisy sin(x)
# points, naive "sections" initialisation, 500 Adam steps on the same joint log-likelihood (EM variant: moe_sine_em.yaml).
# Run: torchmi fit --config configs/moe_sine_gradient.yaml   (a few seconds on a CPU)
name: moe_sine_gradient
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 500
  max_epochs: -1
  check_val_every_n_epoch: 1
  deterministic: true
  log_every_n_steps: 1
model:
  class_path: torchmi.training.lightning.MoERun
  init_args:
    model:
      class_path: torchmi.moe.MixtureOfExperts
      init_args:
        in_dim: 1
        out_dim: 1
        n_experts: 3
        gate: gaussian
    method: gradient
    optimizer: adam
    lr: 0.01
    init: sections
data:
  class_path: torchmi.training.data.SineData
  init_args:
    n: 300
    noise: 0.05
    seed: 0
    steps_per_epoch: 100
