# torchmi compare --config compare_policy_mujoco: compare_policy in the MuJoCo world
# (tm.MujocoWorld, the `mujoco` extra): physical flights, held-out throws and the physical arm
# are MuJoCo's; imagination is the world model fitted to MuJoCo's flights, and imagined trials
# execute through tm.ArmDynamics with the parameters MuJoCo's arm was built from.
task: policy
dtype: float32
methods: [power, gradient, hybrid]
scenes: [open, obstacle]
seeds: [0, 1, 2]
n_physical: 20
imagined: 200
batch_size: 20
eval_every: 2
n_eval: 200
fit_iter: 10
learn_timing: true
gradient: {lr: 0.05, max_grad_norm: 10.0, steps: 1}
body: true
world: mujoco
mental: null
