# torchmi compare --config compare_policy: PoWER vs gradient vs hybrid practice of the catching
# MoMP in imagination (world model fitted to 20 physical flights), open and obstacle scenes,
# same initial MoMP, same imagined budget, held-out success on 200 physical throws. The arm has
# a body: physical trials execute through tm.ArmDynamics, imagined ones through the same
# dynamics (the robot's body model is the truth here; its fit is MentalTraining's). body: false
# is the kinematic arm; world: mujoco the MuJoCo world (compare_policy_mujoco). mental: {eta,
# chi, cycles} adds the same learners inside the mental-training loop (left out: its budget).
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
world: torch
mental: null
