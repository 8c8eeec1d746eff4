"""Mixture-of-experts EM beside scikit-learn GaussianMixture, gmr and pomegranate (one process).

    python benchmarks/bench_moe.py [--n 100000] [--k 16] [--iters 100] [--repeats 2]

(a) the seed's sine experiment (300 points, 3 linear experts, sections init, 50 EM iterations);
(b) N points of the 2-D wave, K components, ``--iters`` EM iterations, all peers from the same
    initialisation (torchmi's k-means++ partition): CPU and wall seconds per iteration and the
    held-out conditional log-likelihood log p(t|x) (joint mixtures conditioned as gmr does);
(c) EM vs Adam vs L-BFGS on (b) after equal wall time, and gradient descent on log p(t|x).
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")   # numpy's BLAS (scikit-learn, gmr) on one thread too

import numpy as np  # noqa: E402
import torch  # noqa: E402
from gmr import GMM  # noqa: E402
from pomegranate.distributions import Normal  # noqa: E402
from pomegranate.gmm import GeneralMixtureModel  # noqa: E402
from sklearn.mixture import GaussianMixture  # noqa: E402
from torch.distributions import MultivariateNormal  # noqa: E402

import torchmi as tm  # noqa: E402
from torchmi.moe.datasets import sine_data, wave2d_data  # noqa: E402

F64 = torch.float64


def timed(fn, repeats: int):
    """Best CPU and wall seconds over ``repeats`` calls of ``fn`` and its last result."""
    best_cpu = best_wall = float("inf")
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        out = fn()
        best_cpu = min(best_cpu, time.process_time() - c0)
        best_wall = min(best_wall, time.perf_counter() - w0)
    return best_cpu, best_wall, out


def joint_params(m: tm.MixtureOfExperts):
    """Xu–Jordan–Hinton MoE with linear experts as a Gaussian mixture on z = [x, t]."""
    with torch.no_grad():
        low = torch.tril(m.gate_scale, -1) + torch.diag_embed(
            m.gate_scale.diagonal(dim1=-2, dim2=-1).exp())
        s = low @ low.transpose(-1, -2)
        el = torch.tril(m.expert_scale, -1) + torch.diag_embed(
            m.expert_scale.diagonal(dim1=-2, dim2=-1).exp())
        b, c, mu = m.expert_weight[:, :, 1:], m.expert_weight[:, :, 0], m.gate_means
        mean = torch.cat([mu, c + (b @ mu[:, :, None])[..., 0]], 1)
        cov = torch.cat([torch.cat([s, s @ b.transpose(-1, -2)], 2),
                         torch.cat([b @ s, b @ s @ b.transpose(-1, -2)
                                    + el @ el.transpose(-1, -2)], 2)], 1)
        return torch.softmax(m.gate_logits, 0), mean, cov


def conditioned(weights, means, covs, x, t):
    """Conditional log-likelihood per point and conditional mean of a joint GMM on [x, t]."""
    weights, means, covs = (torch.as_tensor(np.asarray(v), dtype=F64) for v in
                            (weights, means, covs))
    d = x.shape[1]
    z = torch.cat([x, t], 1)
    log_w = weights.log()
    log_joint = torch.logsumexp(log_w + MultivariateNormal(means, covs).log_prob(z[:, None]), 1)
    log_x = log_w + MultivariateNormal(means[:, :d], covs[:, :d, :d]).log_prob(x[:, None])
    gate = torch.softmax(log_x, 1)
    gain = torch.linalg.solve(covs[:, :d, :d], covs[:, :d, d:]).transpose(1, 2)   # (K, O, D)
    cmeans = means[:, d:] + torch.einsum("kod,nkd->nko", gain, x[:, None] - means[:, :d])
    return log_joint - torch.logsumexp(log_x, 1), torch.einsum("nk,nko->no", gate, cmeans)


def run_peers(x, t, x_test, t_test, k, iters, init_model, repeats, clean=None):
    """Each peer runs ``iters`` EM iterations from ``init_model``'s parameters."""
    w0, mean0, cov0 = joint_params(init_model)
    z = torch.cat([x, t], 1)
    zn = z.numpy()
    state = {k_: v.clone() for k_, v in init_model.state_dict().items()}
    rows = []

    def ours():
        m = type(init_model)(**init_model.config()).double()
        m.load_state_dict(state)
        m.fit_em(x, t, n_iter=iters, tol=0, init=None)
        return m

    cpu, wall, m = timed(ours, repeats)
    rows.append(("torchmi fit_em", cpu, wall, float(m.log_prob(x_test, t_test).detach().mean()),
                 float(m.joint_log_prob(x, t).detach().mean())))

    def sk():
        gm = GaussianMixture(k, covariance_type="full", max_iter=iters, tol=0.0, reg_covar=1e-6,
                             weights_init=w0.numpy(), means_init=mean0.numpy(),
                             precisions_init=torch.linalg.inv(cov0).numpy())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return gm.fit(zn)

    cpu, wall, gm = timed(sk, repeats)
    rows.append(("scikit-learn", cpu, wall,
                 float(conditioned(gm.weights_, gm.means_, gm.covariances_, x_test,
                                   t_test)[0].mean()), float(gm.score(zn))))

    def gmr_fit():
        g = GMM(k, priors=w0.numpy().copy(), means=mean0.numpy().copy(),
                covariances=cov0.numpy().copy(), random_state=0)
        return g.from_samples(zn, R_diff=0.0, n_iter=iters)

    cpu, wall, g = timed(gmr_fit, repeats)
    rows.append(("gmr", cpu, wall,
                 float(conditioned(g.priors, g.means, g.covariances, x_test, t_test)[0].mean()),
                 float(np.log(np.maximum(g.to_probability_density(zn), 1e-300)).mean())))

    def pom():
        dists = [Normal(means=mean0[j].clone(), covs=cov0[j].clone(), covariance_type="full")
                 for j in range(k)]
        gmm = GeneralMixtureModel(dists, priors=w0.clone(), max_iter=iters, tol=-1.0)
        return gmm.fit(z)

    cpu, wall, p = timed(pom, repeats)
    pw = p.priors.detach()
    pm = torch.stack([d_.means.detach() for d_ in p.distributions])
    pc = torch.stack([d_.covs.detach() for d_ in p.distributions])
    rows.append(("pomegranate", cpu, wall, float(conditioned(pw, pm, pc, x_test,
                                                             t_test)[0].mean()),
                 float(p.log_probability(z).mean())))
    if clean is not None:  # conditional-mean RMSE against the noise-free targets
        preds = [m.predict(x).detach(),
                 conditioned(gm.weights_, gm.means_, gm.covariances_, x, t)[1],
                 torch.as_tensor(g.predict(np.arange(x.shape[1]), x.numpy())),
                 conditioned(pw, pm, pc, x, t)[1]]
        rows = [(*r, float((pr - clean).square().mean().sqrt())) for r, pr in zip(rows, preds,
                                                                                   strict=True)]
    return rows, m


def table(rows, iters, title):
    print(f"\n{title}")
    print(f"{'method':<16} {'CPU s/iter':>11} {'wall s/iter':>12} {'CPU ratio':>10} "
          f"{'held-out log p(t|x)':>20} {'train joint ll':>15}" + (" RMSE" if len(rows[0]) > 5
                                                                    else ""))
    ours = rows[0][1]
    for name, cpu, wall, held, joint, *rmse in rows:
        print(f"{name:<16} {cpu / iters:>11.4f} {wall / iters:>12.4f} {cpu / ours:>9.1f}x "
              f"{held:>20.4f} {joint:>15.4f}" + "".join(f" {r:.4f}" for r in rmse))


def seed_experiment(repeats):
    x, t, clean = sine_data(generator=torch.Generator().manual_seed(0), dtype=F64)
    m = tm.MixtureOfExperts(1, 1, 3).double()
    m.initialize(x, t, "sections")
    rows, fitted = run_peers(x, t, x, t, 3, 50, m, repeats, clean)
    table(rows, 50, "(a) seed sine experiment, 300 points, 3 experts, sections init, 50 EM "
                    "iterations ('held-out' = training data; RMSE vs sin(x), eq. 5.3)")


def gradient_race(x, t, x_test, t_test, init_model, em_seconds):
    """(c): log-likelihoods after the wall time EM needed, and on the conditional objective."""
    state = {k: v.clone() for k, v in init_model.state_dict().items()}
    print(f"\n(c) equal wall time ({em_seconds:.1f} s, as EM's iterations in (b))")
    print(f"{'method':<28} {'steps':>6} {'train joint ll':>15} {'held-out log p(t|x)':>20}")
    for opt, objective, lr in (("adam", "joint", 0.02), ("lbfgs", "joint", None),
                               ("adam", "conditional", 0.02), ("lbfgs", "conditional", None)):
        m = type(init_model)(**init_model.config()).double()
        m.load_state_dict(state)
        probe = m.fit_gradient(x, t, n_iter=3, lr=lr, optimizer=opt, objective=objective)
        m.load_state_dict(state)
        steps = max(1, int(em_seconds / (probe.seconds[-1] / 3)))
        hist = m.fit_gradient(x, t, n_iter=steps, lr=lr, optimizer=opt, objective=objective)
        print(f"{opt + ' on ' + objective:<28} {steps:>6} "
              f"{float(m.joint_log_prob(x, t).detach().mean()):>15.4f} "
              f"{float(m.log_prob(x_test, t_test).detach().mean()):>20.4f}   "
              f"({hist.seconds[-1]:.1f} s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=100_000)
    parser.add_argument("--k", type=int, default=16)
    parser.add_argument("--iters", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--skip-gradient", action="store_true")
    args = parser.parse_args()
    # after the peers' imports: importing pomegranate (numba) lets torch's matmuls use a second
    # OpenMP thread again (CPU time then exceeds wall time)
    torch.set_num_threads(1)
    seed_experiment(args.repeats)
    x, t, _ = wave2d_data(args.n, generator=torch.Generator().manual_seed(0), dtype=F64)
    x_test, t_test, _ = wave2d_data(20_000, generator=torch.Generator().manual_seed(1),
                                    dtype=F64)
    m = tm.MixtureOfExperts(2, 2, args.k).double()
    c0 = time.process_time()
    m.initialize(x, t, "kmeans", generator=torch.Generator().manual_seed(0))
    print(f"\ntorchmi k-means++ init (O(NK) memory): {time.process_time() - c0:.2f} s CPU")
    rows, _ = run_peers(x, t, x_test, t_test, args.k, args.iters, m, args.repeats)
    table(rows, args.iters, f"(b) N={args.n}, K={args.k}, {args.iters} EM iterations, "
                            "same initialisation")
    if not args.skip_gradient:
        em = type(m)(**m.config()).double()
        em.load_state_dict(m.state_dict())
        hist = em.fit_em(x, t, n_iter=args.iters, tol=0, init=None)
        print(f"EM joint ll {hist.loglik[-1]:.4f}, held-out log p(t|x) "
              f"{float(em.log_prob(x_test, t_test).detach().mean()):.4f}")
        gradient_race(x, t, x_test, t_test, m, hist.seconds[-1])


if __name__ == "__main__":
    main()
