# The seed's mixture-of-experts experiment (§5.2.2): 3 linear experts on 300 noisy sin(x)
# points, naive "sections" initialisation, 50 EM iterations (one per step, 10 per epoch).
# Run: torchmi fit --config configs/moe_sine_em.yaml   (a few seconds on a CPU)
name: moe_sine_em
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_steps: 50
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
    method: em
    init: sections
data:
  class_path: torchmi.training.data.SineData
  init_args:
    n: 300
    noise: 0.05
    seed: 0
    steps_per_epoch: 10
