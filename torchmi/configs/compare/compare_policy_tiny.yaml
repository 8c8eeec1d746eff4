# A seconds-long smoke run of compare_policy (tests, CI): one seed, a few batches, the arm with
# its body (tm.ArmDynamics), as in compare_policy.
task: policy
dtype: float32
methods: [power, gradient, hybrid]
scenes: [open, obstacle]
seeds: [0]
n_physical: 10
imagined: 20
batch_size: 10
eval_every: 1
n_eval: 50
fit_iter: 3
gradient: {lr: 0.05}
