# torchmi compare --config compare_world: the ballistic model (shared gravity, per-throw release
# state) on the shipped JuggleBot recordings, exact least squares vs Adam vs L-BFGS.
task: world
methods: [lstsq, adam, lbfgs]
seeds: [0, 1, 2, 3, 4]
train_fraction: 0.5
visible: 0.4
n_iter_adam: 1000
lr_adam: 0.05
n_iter_lbfgs: 200
