# torchmi compare --config compare_moe: the seed's sine (§5.2.2), both gates, 5 seeds.
# Same model, same initialisation (k-means), same data for every method.
task: moe
data: {name: sine, n_train: 300, n_test: 1000, noise: 0.05}
n_experts: 3
gates: [gaussian, softmax]
init: kmeans
seeds: [0, 1, 2, 3, 4]
em: {n_iter: 100}
adam: {n_iter: 1000, lr: 0.05}
lbfgs: {n_iter: 100}
