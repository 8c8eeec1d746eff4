# torchmi compare --config compare_dmp: DMP imitation of random rest-to-rest demos by LWR
# (eq. 2.10), least squares (eq. 2.8) and Adam on the rollout error.
task: dmp
methods: [lwr, lstsq, ridge, gradient]
n_basis: 30
T: 500
seeds: [0, 1, 2, 3, 4]
n_iter: 500
lr: 0.02
