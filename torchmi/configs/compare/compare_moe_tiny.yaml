# A seconds-long comparison for the tests: 60 sine points, 2 seeds, few iterations.
task: moe
data: {name: sine, n_train: 60, n_test: 60, noise: 0.05}
n_experts: 3
gates: [gaussian, softmax]
init: kmeans
seeds: [0, 1]
em: {n_iter: 15}
adam: {n_iter: 30, lr: 0.05}
lbfgs: {n_iter: 8}
