"""torchmi.moe: the mixture of experts, its EM and gradient fits, against independent truths."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from torch.distributions import MultivariateNormal

import torchmi as tm
from torchmi._distributed import Collective
from torchmi.moe.datasets import sine_data, wave2d_data
from torchmi.moe.init import kmeans_labels

F64 = torch.float64
COVS = ("full", "diag", "spherical")


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def random_data(n=200, d=2, o=2, seed=0):
    g = gen(seed)
    x = torch.randn(n, d, generator=g, dtype=F64)
    t = torch.sin(x @ torch.randn(d, o, generator=g, dtype=F64)) \
        + 0.3 * torch.randn(n, o, generator=g, dtype=F64)
    return x, t


def randomise(model: tm.MixtureOfExperts, seed: int = 1) -> tm.MixtureOfExperts:
    """Give every parameter/buffer a random value (a model nobody fitted)."""
    g = gen(seed)
    with torch.no_grad():
        for p in list(model.parameters()) + list(model.buffers()):
            p.copy_(0.5 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return model


def reference_terms(model, x, t):
    """log g_j(x) and log N(t | A_j phi, Sigma_j) by torch.distributions, one expert at a time."""
    k = model.n_experts
    phi = torch.cat([torch.ones_like(x[:, :1])] + [x ** p for p in range(1, model.degree + 1)], 1)

    def cov(raw, kind, d):
        if kind == "full":
            low = torch.tril(raw, -1) + torch.diag_embed(raw.diagonal(dim1=-2, dim2=-1).exp())
        elif kind == "diag":
            low = torch.diag_embed(raw.exp())
        else:
            low = torch.diag_embed(raw.exp()[:, None].expand(-1, d))
        return low @ low.transpose(-1, -2)

    sig = cov(model.expert_scale.detach(), model.expert_covariance, model.out_dim)
    log_e = torch.stack([MultivariateNormal(phi @ model.expert_weight[j].detach().T,
                                            sig[j]).log_prob(t) for j in range(k)], 1)
    if model.gate_type == "softmax":
        w = model.gate_weight.detach()
        log_g = torch.log_softmax(w[:, 0] + x @ w[:, 1:].T, 1)
        return log_g, log_e
    s = cov(model.gate_scale.detach(), model.gate_covariance, model.in_dim)
    prior = torch.softmax(model.gate_logits.detach(), 0)
    log_j = torch.stack([math.log(prior[j]) + MultivariateNormal(model.gate_means[j].detach(),
                                                                 s[j]).log_prob(x)
                         for j in range(k)], 1)
    return log_j - torch.logsumexp(log_j, 1, keepdim=True), log_e


# ---------------------------------------------------------------- EM monotonicity
CASES = [("gaussian", gc, ec) for gc in COVS for ec in COVS] + [("softmax", "full", ec)
                                                                for ec in COVS]


@pytest.mark.parametrize("gate,gate_cov,expert_cov", CASES)
def test_em_never_decreases_loglik(gate, gate_cov, expert_cov):
    x, t = random_data()
    m = tm.MixtureOfExperts(2, 2, 3, gate=gate, gate_covariance=gate_cov,
                            expert_covariance=expert_cov).double()
    hist = m.fit_em(x, t, n_iter=25, tol=0, init="random", generator=gen(3))
    ll = np.array(hist.loglik)
    assert len(ll) == 25 and not hist.events
    assert np.all(np.diff(ll) >= -1e-9 * np.abs(ll[:-1])), np.diff(ll).min()
    assert ll[-1] > ll[0] + 1e-3     # it did move
    # hist.loglik is the objective at the final parameters
    obj = m.joint_log_prob(x, t) if gate == "gaussian" else m.log_prob(x, t)
    assert float(obj.detach().mean()) == pytest.approx(ll[-1], rel=1e-12)
    assert float(m.log_prob(x, t).detach().mean()) == pytest.approx(hist.cond_loglik[-1],
                                                              rel=1e-12)


# ---------------------------------------------------------------- seed experiment
def test_seed_sine_experiment_rmse():
    x, t, clean = sine_data(generator=gen(0), dtype=F64)
    m = tm.MixtureOfExperts(1, 1, 3).double()
    hist = m.fit_em(x, t, n_iter=50, tol=0, init="sections", t_true=clean)
    rmse = float((m.predict(x).detach() - clean).square().mean().sqrt())
    assert rmse < 0.1
    assert hist.rmse[-1] == pytest.approx(rmse, rel=1e-12)
    assert len(hist.seconds) == 50 and all(np.diff(hist.seconds) > 0)


def test_seed_fixed_variance_setting_holds_noise():
    x, t, clean = sine_data(generator=gen(0), dtype=F64)
    for m, kw in ((tm.MixtureOfExperts(1, 1, 3, fixed_variance=0.34).double(), {}),
                  (tm.MixtureOfExperts(1, 1, 3).double(), {"fixed_variance": 0.34})):
        m.fit_em(x, t, n_iter=50, tol=0, init="sections", **kw)
        _, var = m.predict(x[:1], return_var=True)
        # a single expert's variance is 0.34; the mixture's is at least that
        assert float(var.detach()) >= 0.34 - 1e-12
        low = torch.tril(m.expert_scale, -1) + torch.diag_embed(m.expert_scale.diagonal(
            dim1=-2, dim2=-1).exp())
        assert torch.allclose(low @ low.transpose(-1, -2), torch.full((3, 1, 1), 0.34, dtype=F64))
    assert "expert_scale" in dict(tm.MixtureOfExperts(1, 1, 3, fixed_variance=0.3).named_buffers())


# ---------------------------------------------------------------- recovery of a known model
@pytest.mark.parametrize("gate", ["gaussian", "softmax"])
def test_em_recovers_piecewise_linear_model(gate):
    g = gen(5)
    x = 10.0 * torch.rand(1000, 1, generator=g, dtype=F64)
    left = x[:, 0] < 4.0
    t = torch.where(left, 2.0 * x[:, 0] + 1.0, -1.0 * x[:, 0] + 15.0)[:, None]
    t = t + 0.1 * torch.randn(t.shape, generator=g, dtype=F64)
    m = tm.MixtureOfExperts(1, 1, 2, gate=gate).double()
    m.fit_em(x, t, n_iter=200, init="kmeans", generator=gen(1))
    w = m.expert_weight.detach()[:, 0, :]           # (K, [intercept, slope])
    order = torch.argsort(w[:, 1], descending=True)  # the rising expert first
    truth = torch.tensor([[1.0, 2.0], [15.0, -1.0]], dtype=F64)
    assert torch.all(((w[order] - truth) / truth).abs() < 0.05), w[order]
    grid = torch.linspace(0, 10, 10001, dtype=F64)[:, None]
    rising = m.gate(grid)[:, order[0]]
    boundary = float(grid[(rising < 0.5).nonzero()[0, 0], 0])
    assert abs(boundary - 4.0) < 0.05 * 10.0, boundary


# ---------------------------------------------------------------- softmax gate: generalised EM
def _gate_q(x, resp, v):
    """The gate's M-step objective, written out: Q(V) = sum_n sum_j resp_nj log softmax(V psi_n)."""
    psi = torch.cat([torch.ones_like(x), x], 1)
    return float((resp * torch.log_softmax(psi @ v.T, -1)).sum())


def test_softmax_gate_m_step_never_decreases_its_objective():
    # A start with the gate's slopes of the wrong sign: the full Newton step overshoots (Q drops,
    # checked below with autograd's Hessian), the backtracked step of the GEM M-step must not.
    x = torch.linspace(-3, 3, 200, dtype=F64)[:, None]
    resp = torch.stack([torch.sigmoid(4 * x[:, 0]), torch.sigmoid(-4 * x[:, 0])], -1)
    m = tm.MixtureOfExperts(1, 1, 2, gate="softmax").double()
    overshoots = 0
    for slope in (1.5, -3.0, -8.0, -20.0):
        v0 = torch.tensor([[0.0, slope], [0.0, -slope]], dtype=F64)
        flat = v0.reshape(-1)
        psi = torch.cat([torch.ones_like(x), x], 1)

        def q(v, psi=psi):
            return (resp * torch.log_softmax(psi @ v.reshape(2, 2).T, -1)).sum()

        hess = torch.autograd.functional.hessian(q, flat)
        grad = torch.autograd.functional.jacobian(q, flat)
        newton = flat + torch.linalg.lstsq(-hess, grad[:, None]).solution[:, 0]
        overshoots += _gate_q(x, resp, newton.reshape(2, 2)) < _gate_q(x, resp, v0)
        q_prev = _gate_q(x, resp, v0)
        for n_steps in (1, 2, 5):
            with torch.no_grad():
                m.gate_weight.copy_(v0)
                m._softmax_gate_newton(x, resp, n_steps, Collective(None))
            q_new = _gate_q(x, resp, m.gate_weight.detach())
            assert q_new >= q_prev - 1e-9 * abs(q_prev), (slope, n_steps, q_prev, q_new)
            q_prev = q_new
    assert overshoots >= 2  # the case really needs the backtracking
    # enough steps reach the optimum: the gate's posterior matches the responsibilities
    with torch.no_grad():
        m.gate_weight.zero_()
        m._softmax_gate_newton(x, resp, 30, Collective(None))
    torch.testing.assert_close(m.gate(x), resp, atol=1e-6, rtol=0)


def test_softmax_gate_em_steps_are_monotone_from_a_bad_gate():
    g = gen(2)
    x = 10.0 * torch.rand(400, 1, generator=g, dtype=F64)
    t = torch.where(x[:, 0] < 4.0, 2.0 * x[:, 0] + 1.0, -x[:, 0] + 15.0)[:, None]
    t = t + 0.1 * torch.randn(t.shape, generator=g, dtype=F64)
    m = tm.MixtureOfExperts(1, 1, 2, gate="softmax").double()
    m.fit_em(x, t, n_iter=5, init="kmeans", generator=gen(1))
    with torch.no_grad():
        m.gate_weight.mul_(-5.0)                   # the gate now prefers the wrong expert
    lls = [m.em_step(x, t, newton_steps=1) for _ in range(8)]
    with torch.no_grad():
        lls.append(float(m.log_prob(x, t).mean()))
    assert all(b >= a - 1e-10 * abs(a) for a, b in zip(lls[:-1], lls[1:], strict=True)), lls
    assert lls[-1] > lls[0] + 0.1


# ---------------------------------------------------------------- scikit-learn on the joint
def to_joint_gmm(m):
    """Xu–Jordan–Hinton MoE with linear experts -> Gaussian mixture on z = [x, t]."""
    mu = m.gate_means.detach()
    low = torch.tril(m.gate_scale, -1) + torch.diag_embed(m.gate_scale.diagonal(
        dim1=-2, dim2=-1).exp())
    s = (low @ low.transpose(-1, -2)).detach()
    el = torch.tril(m.expert_scale, -1) + torch.diag_embed(m.expert_scale.diagonal(
        dim1=-2, dim2=-1).exp())
    sig = (el @ el.transpose(-1, -2)).detach()
    a = m.expert_weight.detach()
    b, c = a[:, :, 1:], a[:, :, 0]
    mean_t = c + (b @ mu[:, :, None])[..., 0]
    cov = torch.cat([torch.cat([s, s @ b.transpose(-1, -2)], 2),
                     torch.cat([b @ s, b @ s @ b.transpose(-1, -2) + sig], 2)], 1)
    return torch.softmax(m.gate_logits.detach(), 0), torch.cat([mu, mean_t], 1), cov


def test_gaussian_gate_em_matches_sklearn_gaussian_mixture():
    from sklearn.mixture import GaussianMixture

    x, t, _ = wave2d_data(n=1000, generator=gen(2), dtype=F64)
    z = torch.cat([x, t], 1).numpy()
    reg = 1e-9

    def sklearn_from(m, max_iter, tol):
        w, mean, cov = to_joint_gmm(m)
        gm = GaussianMixture(4, covariance_type="full", reg_covar=reg, max_iter=max_iter,
                             tol=tol, weights_init=w.numpy(), means_init=mean.numpy(),
                             precisions_init=torch.linalg.inv(cov).numpy())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return gm.fit(z)

    m = tm.MixtureOfExperts(2, 2, 4).double()
    m.initialize(x, t, "kmeans", generator=gen(0), reg_covar=reg)
    start = {k: v.clone() for k, v in m.state_dict().items()}
    # the same fixed point iteration: equal after a few iterations from the same start
    gm = sklearn_from(m, 5, 0.0)
    m.fit_em(x, t, n_iter=5, tol=0, init=None, reg_covar=reg)
    ours = float(m.joint_log_prob(x, t).detach().mean())
    assert ours == pytest.approx(gm.score(z), abs=1e-6)
    # converged
    m.load_state_dict(start)
    gm = sklearn_from(m, 300, 1e-12)
    hist = m.fit_em(x, t, n_iter=300, tol=1e-12, init=None, reg_covar=reg)
    assert abs(hist.loglik[-1] - gm.score(z)) < 1e-3
    _, mean, _ = to_joint_gmm(m)
    assert np.allclose(np.sort(mean.numpy(), 0), np.sort(gm.means_, 0), atol=1e-2)


# ---------------------------------------------------------------- gradient descent
def test_gradient_reaches_em_loglik_from_same_start():
    x, t, clean = sine_data(generator=gen(0), dtype=F64)
    m = tm.MixtureOfExperts(1, 1, 3).double()
    m.initialize(x, t, "sections")
    start = {k: v.clone() for k, v in m.state_dict().items()}
    em = m.fit_em(x, t, n_iter=100, tol=0, init=None, t_true=clean)
    for opt, steps, lr in (("lbfgs", 70, None),):
        m.load_state_dict(start)
        gd = m.fit_gradient(x, t, n_iter=steps, lr=lr, optimizer=opt, t_true=clean)
        assert gd.method == opt and len(gd.loglik) == steps == len(gd.seconds)
        assert len(gd.cond_loglik) == len(gd.rmse) == len(gd.loss) == steps
        assert abs(gd.loglik[-1] - em.loglik[-1]) <= 0.01 * abs(em.loglik[-1]), (opt, gd.loglik[-1])
        assert float(m.joint_log_prob(x, t).mean()) == pytest.approx(gd.loglik[-1], rel=1e-12)
        assert all(np.diff(gd.seconds) > 0)


def test_conditional_objective_beats_em_on_conditional_loglik():
    # EM on the Gaussian gate maximises the joint, not log p(t | x)
    x, t, _ = sine_data(generator=gen(0), dtype=F64)
    m = tm.MixtureOfExperts(1, 1, 3).double()
    em = m.fit_em(x, t, n_iter=50, tol=0, init="sections")
    gd = m.fit_gradient(x, t, n_iter=40, optimizer="lbfgs", objective="conditional")
    assert gd.loglik == gd.cond_loglik
    assert gd.cond_loglik[-1] > em.cond_loglik[-1] + 1e-3
    assert float(m.log_prob(x, t).mean()) == pytest.approx(gd.cond_loglik[-1], rel=1e-12)


def test_softmax_gate_gradient_fit():
    x, t, clean = sine_data(generator=gen(0), dtype=F64)
    m = tm.MixtureOfExperts(1, 1, 3, gate="softmax").double()
    hist = m.fit_gradient(x, t, n_iter=300, optimizer="adam", lr=0.05, init="sections",
                          t_true=clean)
    assert hist.loglik[-1] > hist.loglik[0]
    assert hist.rmse[-1] < 0.15
    with pytest.raises(ValueError, match="objective"):
        m.fit_gradient(x, t, n_iter=2, objective="joint")


# ---------------------------------------------------------------- densities and predictions
@pytest.mark.parametrize("gate,gate_cov,expert_cov", [("gaussian", "full", "full"),
                                                      ("gaussian", "diag", "spherical"),
                                                      ("gaussian", "spherical", "diag"),
                                                      ("softmax", "full", "full")])
def test_log_prob_predict_match_direct_computation(gate, gate_cov, expert_cov):
    m = randomise(tm.MixtureOfExperts(2, 3, 4, gate=gate, gate_covariance=gate_cov,
                                      expert_covariance=expert_cov, degree=2).double())
    x = torch.randn(50, 2, generator=gen(7), dtype=F64)
    t = torch.randn(50, 3, generator=gen(8), dtype=F64)
    log_g, log_e = reference_terms(m, x, t)
    assert torch.allclose(m.log_prob(x, t), torch.logsumexp(log_g + log_e, 1), atol=1e-10)
    assert torch.allclose(m.gate(x), log_g.exp(), atol=1e-12)
    assert torch.allclose(m.responsibilities(x, t), torch.softmax(log_g + log_e, 1), atol=1e-10)
    phi = torch.cat([torch.ones(50, 1, dtype=F64), x, x ** 2], 1)
    means = torch.stack([phi @ m.expert_weight[j].detach().T for j in range(4)], 1)
    expected = (log_g.exp()[:, :, None] * means).sum(1)
    mean, var = m.predict(x, return_var=True)
    assert torch.allclose(m.predict(x), expected, atol=1e-12)
    assert torch.allclose(mean, expected, atol=1e-12)
    # law of total variance, checked against samples
    xs = x[:3].repeat_interleave(20000, 0)
    draws = m.sample(xs, generator=gen(9)).reshape(3, 20000, 3)
    assert torch.allclose(draws.mean(1), mean[:3], atol=0.05 * float(var[:3].max().sqrt()))
    assert torch.allclose(draws.var(1), var[:3], rtol=0.06)


def test_log_prob_does_not_underflow_and_broadcasts():
    m = randomise(tm.MixtureOfExperts(1, 1, 3).double())
    x = torch.tensor([[1e3], [-1e3]], dtype=F64)
    t = torch.tensor([[1e3], [0.0]], dtype=F64)
    lp = m.log_prob(x, t)
    assert torch.isfinite(lp).all() and torch.isfinite(m.gate(x)).all()
    assert torch.allclose(m.gate(x).sum(-1), torch.ones(2, dtype=F64))
    xb = torch.randn(2, 5, 1, dtype=F64)
    tb = torch.randn(2, 5, 1, dtype=F64)
    assert m.log_prob(xb, tb).shape == (2, 5) and m.predict(xb).shape == (2, 5, 1)
    assert torch.allclose(m.log_prob(xb, tb).reshape(-1), m.log_prob(xb.reshape(-1, 1),
                                                                     tb.reshape(-1, 1)))
    assert m.sample(xb).shape == (2, 5, 1)


def test_float32_and_differentiable_after_em():
    x, t, _ = sine_data(generator=gen(0))
    m = tm.MixtureOfExperts(1, 1, 3)
    hist = m.fit_em(x, t, n_iter=20, init="sections")
    assert m.expert_weight.dtype == torch.float32 and math.isfinite(hist.loglik[-1])
    m.log_prob(x, t).sum().backward()
    assert m.expert_weight.grad is not None and torch.isfinite(m.gate_means.grad).all()


def test_em_step_matches_fit_em():
    x, t = random_data()
    m = tm.MixtureOfExperts(2, 2, 3).double()
    m.initialize(x, t, "kmeans", generator=gen(0))
    m2 = type(m)(**m.config()).double()
    m2.load_state_dict(m.state_dict())
    before = float(m.joint_log_prob(x, t).mean())
    assert m.em_step(x, t) == pytest.approx(before, rel=1e-12)
    hist = m2.fit_em(x, t, n_iter=1, tol=0, init=None)
    assert float(m.joint_log_prob(x, t).mean()) == pytest.approx(hist.loglik[0], rel=1e-12)


@pytest.mark.parametrize("expert_cov", ["full", "diag"])
def test_em_step_equals_weighted_moments_of_responsibilities(expert_cov):
    """One EM step against the M-step written out from ``responsibilities`` (torch.softmax).

    Narrow gate components make most log-ratios far below -708, where the fast E-step floors
    them: the update must still be the exact weighted-moment one.
    """
    x, t = random_data(n=300)
    m = randomise(tm.MixtureOfExperts(2, 2, 3, expert_covariance=expert_cov).double())
    with torch.no_grad():
        m.gate_means.copy_(x[:3])
        m.gate_scale.copy_(torch.diag_embed(torch.full((3, 2), math.log(0.02), dtype=F64)))
    r = m.responsibilities(x, t).detach()                         # (N, K)
    assert float((torch.log(r) < -708).float().mean()) > 0.3     # the floor is exercised
    reg = 1e-6
    nk = r.sum(0)
    mu = r.T @ x / nk[:, None]
    xc = x[None] - mu[:, None]                                    # (K, N, D)
    s = torch.einsum("nk,kni,knj->kij", r, xc, xc) / nk[:, None, None] + reg * torch.eye(2)
    phi = torch.cat([torch.ones(300, 1, dtype=F64), x], 1)
    w = torch.stack([torch.linalg.lstsq(phi * r[:, j, None].sqrt(), t * r[:, j, None].sqrt())
                     .solution.T for j in range(3)])              # (K, O, F)
    res = t[None] - torch.einsum("kof,nf->kno", w, phi)
    sig = torch.einsum("nk,kni,knj->kij", r, res, res) / nk[:, None, None]
    if expert_cov == "diag":
        sig = torch.diag_embed(sig.diagonal(dim1=-2, dim2=-1))
    sig = sig + reg * torch.eye(2)
    m.em_step(x, t, reg_covar=reg)

    def cov(raw):
        if raw.dim() == 2:                                        # diag: log standard deviations
            return torch.diag_embed((2 * raw).exp())
        low = torch.tril(raw, -1) + torch.diag_embed(raw.diagonal(dim1=-2, dim2=-1).exp())
        return low @ low.transpose(-1, -2)

    with torch.no_grad():
        assert torch.allclose(torch.softmax(m.gate_logits, 0), nk / 300, rtol=1e-10)
        assert torch.allclose(m.gate_means, mu, rtol=1e-9, atol=1e-12)
        assert torch.allclose(cov(m.gate_scale), s, rtol=1e-7, atol=1e-12)
        assert torch.allclose(m.expert_weight, w, rtol=1e-7, atol=1e-9)
        assert torch.allclose(cov(m.expert_scale), sig, rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("gate,degree", [("gaussian", 1), ("softmax", 1), ("gaussian", 3),
                                         ("softmax", 2)])
def test_blocked_e_step_equals_the_direct_computation(gate, degree, monkeypatch):
    """The E-step's blocks (here 37 points, the last one short) against the log-sum-exp path
    of log_prob / responsibilities / predict on all points at once (also with polynomial
    features, whose products the gate's quadratic form skips), and the fit with one block
    against the fit with many."""
    from torchmi.moe.mixture import _EMData, joint_outer

    x, t = random_data(n=300)
    m = tm.MixtureOfExperts(2, 2, 4, gate=gate, degree=degree).double()
    m.initialize(x, t, "kmeans", generator=gen(0))
    with torch.no_grad():
        packed, sums, ll, resp = m._e_step(_EMData(m, x, t, block=37), t)
        r = m.responsibilities(x, t)                              # (N, K)
        cond = m.log_prob(x, t)
        obj = m.joint_log_prob(x, t) if gate == "gaussian" else cond
        u = torch.cat([m.features(x), t], 1)
    assert torch.allclose(resp, r.T, rtol=1e-12, atol=1e-15)
    assert torch.allclose(ll, obj, rtol=1e-12)
    assert torch.allclose(packed, r.T @ joint_outer(u), rtol=1e-12)
    want = torch.stack([obj.sum(), cond.sum(), (m.predict(x) - t).square().sum(),
                        torch.tensor(300.0, dtype=F64)])
    assert torch.allclose(sums, want, rtol=1e-12)
    if gate == "softmax":  # its Newton-fitted logits amplify round-off: compared above only
        return
    fits = []
    for block in (300, 37):
        monkeypatch.setattr(_EMData, "BLOCK", block)
        f = type(m)(**m.config()).double()
        f.load_state_dict(m.state_dict())
        fits.append((f, f.fit_em(x, t, n_iter=10, tol=0, init=None)))
    for key, a in fits[0][0].state_dict().items():
        assert torch.allclose(a, fits[1][0].state_dict()[key], rtol=1e-9, atol=1e-12), key
    assert fits[0][1].loglik == pytest.approx(fits[1][1].loglik, rel=1e-12)


@pytest.mark.parametrize("gate", ["gaussian", "softmax"])
def test_e_step_exact_far_from_the_origin_and_far_from_every_component(gate):
    """The E-step's expanded quadratic forms against the whitened log_prob path where
    expanding would lose digits: data offset by 1e4 (centring keeps the terms at the data's
    spread), and a point so far from every component that each of its log-terms is below
    exp's floor relative to the tables' bound (the block falls back to column maxima)."""
    from torchmi.moe.mixture import _EMData

    x, t = random_data(n=300)
    x, t = x + 1e4, t - 5e3
    x[250], t[250] = x[250] + 10.0, t[250] - 40.0    # ~80 sigma from every expert
    m = tm.MixtureOfExperts(2, 2, 4, gate=gate).double()
    m.initialize(x[:200], t[:200], "kmeans", generator=gen(0))
    with torch.no_grad():
        packed, sums, ll, resp = m._e_step(_EMData(m, x, t, block=64), t)
        cond = m.log_prob(x, t)
        obj = m.joint_log_prob(x, t) if gate == "gaussian" else cond
        r = m.responsibilities(x, t)
    assert float(obj[250]) < obj.median() - 1000     # the far point is far
    assert torch.allclose(ll, obj, rtol=1e-12)
    assert torch.allclose(sums[1], cond.sum(), rtol=1e-12)
    assert torch.allclose(resp, r.T, rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------- initialisers, collapse
def test_initialisers_are_seeded_and_kmeans_finds_clusters():
    g = gen(0)
    centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]], dtype=F64)
    z = centres.repeat_interleave(100, 0) + 0.1 * torch.randn(300, 2, generator=g, dtype=F64)
    labels = kmeans_labels(z, 3, gen(1))
    for block in labels.reshape(3, 100):
        assert torch.all(block == block[0])
    assert len(set(labels.reshape(3, 100)[:, 0].tolist())) == 3
    x, t = random_data()
    for init in ("kmeans", "random", "sections"):
        a = tm.MixtureOfExperts(2, 2, 3).double()
        b = tm.MixtureOfExperts(2, 2, 3).double()
        a.initialize(x, t, init, generator=gen(4))
        b.initialize(x, t, init, generator=gen(4))
        assert all(torch.equal(a.state_dict()[k], b.state_dict()[k]) for k in a.state_dict())
    with pytest.raises(ValueError, match="init"):
        a.fit_em(x, t, init="spectral")


def test_sections_init_fits_a_line_per_section():
    x = torch.linspace(0, 3, 300, dtype=F64)[:, None]
    t = torch.where(x < 1, x, torch.where(x < 2, 5 - x, 2 * x))
    m = tm.MixtureOfExperts(1, 1, 3).double()
    m.initialize(x, t, "sections")
    w = m.expert_weight.detach()[:, 0, :]
    order = torch.argsort(m.gate_means.detach()[:, 0])
    assert torch.allclose(w[order], torch.tensor([[0.0, 1.0], [5.0, -1.0], [0.0, 2.0]],
                                                 dtype=F64), atol=1e-6)


def test_collapsed_component_is_reinitialised_and_reported():
    x, t = random_data(n=300)
    m = tm.MixtureOfExperts(2, 2, 3).double()
    m.initialize(x, t, "kmeans", generator=gen(0))
    with torch.no_grad():
        m.gate_means[1] = 1e3            # a component no point belongs to
    hist = m.fit_em(x, t, n_iter=30, tol=0, init=None)
    assert any("collapsed" in e and "[1]" in e for e in hist.events), hist.events
    assert all(math.isfinite(v) for v in hist.loglik)
    assert float(m.responsibilities(x, t)[:, 1].sum()) > 3.0
    with torch.no_grad():
        m.gate_means[2] = -1e3
    with pytest.warns(RuntimeWarning, match="collapsed"):
        m.em_step(x, t)


# ---------------------------------------------------------------- saving
@pytest.mark.parametrize("kw", [{}, {"gate": "softmax", "expert_covariance": "diag"},
                                {"gate_covariance": "spherical", "fixed_variance": 0.34,
                                 "degree": 3}])
def test_config_state_dict_round_trip(kw):
    import json

    x, t = random_data(d=1, o=1)
    m = tm.MixtureOfExperts(1, 1, 3, **kw).double()
    m.fit_em(x, t, n_iter=5, init="kmeans", generator=gen(0))
    cfg = json.loads(json.dumps(m.config()))
    m2 = type(m)(**cfg).double()
    m2.load_state_dict(m.state_dict())
    assert torch.equal(m.log_prob(x, t), m2.log_prob(x, t))
    assert torch.equal(m.predict(x, return_var=True)[1], m2.predict(x, return_var=True)[1])
    assert torch.equal(m.sample(x, generator=gen(1)), m2.sample(x, generator=gen(1)))


# ---------------------------------------------------------------- bad input
def test_bad_input_is_rejected_with_named_argument():
    x, t = random_data(n=20, d=1, o=1)
    m = tm.MixtureOfExperts(1, 1, 3).double()
    bad = x.clone()
    bad[3] = float("nan")
    with pytest.raises(ValueError, match="x: contains"):
        m.fit_em(bad, t)
    bad[3] = float("inf")
    with pytest.raises(ValueError, match="x: contains"):
        m.log_prob(bad, t)
    with pytest.raises(ValueError, match="t: contains"):
        m.fit_gradient(x, t.clone().fill_(float("inf")))
    with pytest.raises(ValueError, match="n_experts=3"):
        m.fit_em(x[:2], t[:2])
    with pytest.raises(ValueError, match="leading shapes"):
        m.fit_em(x, t[:-1])
    with pytest.raises(ValueError, match="x: expected last dimension 1"):
        m.predict(torch.zeros(5, 2))
    with pytest.raises(ValueError, match="x: expected 2 dimensions"):
        m.fit_em(x.reshape(2, 10, 1), t.reshape(2, 10, 1))
    with pytest.raises(ValueError, match="t: expected last dimension 1"):
        m.log_prob(x, torch.zeros(20, 2))
    with pytest.raises(ValueError, match="n_experts"):
        tm.MixtureOfExperts(1, 1, 0)
    with pytest.raises(TypeError, match="n_experts"):
        tm.MixtureOfExperts(1, 1, 2.5)
    with pytest.raises(ValueError, match="gate"):
        tm.MixtureOfExperts(1, 1, 2, gate="tree")
    with pytest.raises(ValueError, match="expert_covariance"):
        tm.MixtureOfExperts(1, 1, 2, expert_covariance="tied")
    with pytest.raises(ValueError, match="fixed_variance"):
        tm.MixtureOfExperts(1, 1, 2, fixed_variance=-1.0)
    with pytest.raises(ValueError, match="optimizer"):
        m.fit_gradient(x, t, optimizer="sgd")
    with pytest.raises(TypeError, match="x"):
        m.gate("abc")


def test_singular_expert_design_names_x():
    x = torch.ones(30, 1)                                   # a constant input column (float32)
    t = torch.randn(30, 1, generator=torch.Generator().manual_seed(0))
    with pytest.raises(tm.errors.FitError, match="x: "):
        tm.MixtureOfExperts(1, 1, 2).fit_em(x, t, n_iter=5)
