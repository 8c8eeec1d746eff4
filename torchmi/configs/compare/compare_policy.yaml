# torchmi compare --config compare_policy: PoWER vs gradient vs hybrid practice of the catching
# MoMP in imagination (world model fitted to 20 physical flights), open and obstacle scenes,
# same initial MoMP, same imagined budget, held-out success on 300 physical throws; and the same
# learners inside the mental-training loop (physical trials by PoWER).
task: policy
dtype: float32
methods: [power, gradient, hybrid]
scenes: [open, obstacle]
seeds: [0, 1, 2]
n_physical: 20
imagined: 300
batch_size: 10
eval_every: 5
n_eval: 300
fit_iter: 10
learn_timing: true
gradient: {lr: 0.05, max_grad_norm: 10.0, steps: 1}
mental: {eta: 10, chi: 60, cycles: 3}
