# torchmi compare --config compare_moe_multimodal: Bishop's inverse problem (multi-valued
# p(t|x), up to three modes), 5 experts, Gaussian gate.
task: moe
data: {name: multimodal, n_train: 500, n_test: 1000, noise: 0.02}
n_experts: 5
gates: [gaussian]
init: kmeans
seeds: [0, 1, 2, 3, 4]
em: {n_iter: 200}
adam: {n_iter: 1000, lr: 0.05}
lbfgs: {n_iter: 200}
