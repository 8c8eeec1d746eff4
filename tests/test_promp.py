"""tm.ProMP checked against Gaussian algebra written out directly, numpy fits and the peers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchmi as tm

F64 = torch.float64


def demos(m: int = 20, n_t: int = 101, seed: int = 0, noise: float = 0.01) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, n_t, dtype=F64)
    a = torch.randn(m, 1, generator=g, dtype=F64)
    b = torch.randn(m, 1, generator=g, dtype=F64)
    y = torch.stack([torch.sin(2 * t) * (1 + 0.2 * a) + 0.1 * b,
                     t * (1 + 0.3 * b) - 0.2 * a * t**2], -1)
    return y + noise * torch.randn(m, n_t, 2, generator=g, dtype=F64)


@pytest.fixture(scope="module")
def promp():
    return tm.ProMP(2, 8).double().imitate(demos(), dt=0.01)


def design(promp: tm.ProMP, t: torch.Tensor, derivative: int = 0) -> torch.Tensor:
    """Block-diagonal observation matrix (T*D, D*N), rows ordered (time, dim), built by kron."""
    phi = promp.basis(t / promp.tau, derivative) / promp.tau ** derivative
    return torch.cat([torch.kron(torch.eye(promp.n_dims, dtype=F64), phi[k:k + 1])
                      for k in range(t.numel())])


def test_ridge_fit_equals_numpy_per_demo_regression_and_np_cov(promp):
    y = demos().numpy()
    t = np.linspace(0, 1, y.shape[1])
    phi = promp.basis(torch.as_tensor(t)).numpy()
    w = np.stack([np.linalg.lstsq(phi, y[m], rcond=None)[0].T.ravel() for m in range(len(y))])
    assert np.allclose(promp.weight_mean.numpy(), w.mean(0), atol=1e-6)
    assert np.allclose(promp.weight_cov.numpy(), np.cov(w, rowvar=False), atol=1e-6)


def test_basis_is_movement_primitives_basis():
    mp = pytest.importorskip("movement_primitives.promp")
    ref = mp.ProMP(n_dims=1, n_weights_per_dim=7)._rbfs_1d_sequence(np.linspace(0, 1, 50))
    ours = tm.ProMP(1, 7).basis(torch.linspace(0, 1, 50, dtype=F64)).numpy().T
    assert np.allclose(ours, ref, atol=1e-12)


def test_conditioning_equals_direct_gaussian_conditioning(promp):
    """Joint Gaussian of (query trajectory, via-points) from Psi Sigma Psi^T, conditioned by the
    Schur complement: positions at two times (one dimension unobserved), a velocity, batched."""
    t_via = torch.tensor([0.3, 0.8], dtype=F64)
    y_via = torch.tensor([[[0.4, math.nan], [0.9, 0.7]],
                          [[0.2, 0.1], [1.1, 0.9]]], dtype=F64)  # (2 batch, K, D)
    yd_via = torch.tensor([[0.5, 1.0], [0.6, 1.2]], dtype=F64)[:, None, :].expand(2, 2, 2)
    std, yd_std = 0.02, 0.1
    cond = promp.condition(t_via, y_via, std=std, yd=yd_via, yd_std=yd_std)
    t_q = torch.linspace(0, 1, 11, dtype=F64)
    mu, sig = promp.weight_mean, promp.weight_cov
    hq = design(promp, t_q)
    for b in range(2):
        obs = torch.cat([y_via[b].reshape(-1), yd_via[b].reshape(-1)])
        h = torch.cat([design(promp, t_via), design(promp, t_via, 1)])
        noise = torch.cat([torch.full((4,), std**2), torch.full((4,), yd_std**2)]).to(F64)
        keep = ~torch.isnan(obs)
        h, obs, noise = h[keep], obs[keep], noise[keep]
        s_oo = h @ sig @ h.T + torch.diag(noise)
        s_qo = hq @ sig @ h.T
        mean_q = hq @ mu + s_qo @ torch.linalg.solve(s_oo, obs - h @ mu)
        cov_q = hq @ sig @ hq.T - s_qo @ torch.linalg.solve(s_oo, s_qo.T)
        got_mean = cond.mean(t_q)[b].reshape(-1)
        got_cov = cond.cov(t_q)[b]  # (T, D, D): the per-time blocks of cov_q
        assert torch.allclose(got_mean, mean_q, atol=1e-9)
        blocks = torch.stack([cov_q[2 * k:2 * k + 2, 2 * k:2 * k + 2] for k in range(11)])
        assert torch.allclose(got_cov, blocks, atol=1e-9)


def test_exact_via_point_is_met_and_start_goal_conditioning(promp):
    cond = promp.condition(torch.tensor([0.0, 1.0], dtype=F64),
                           torch.tensor([[0.1, -0.1], [1.5, 1.2]], dtype=F64))
    ends = cond.mean(torch.tensor([0.0, 1.0], dtype=F64))
    assert torch.allclose(ends, torch.tensor([[0.1, -0.1], [1.5, 1.2]], dtype=F64), atol=1e-6)
    assert cond.std(torch.tensor([0.0, 1.0], dtype=F64)).max() < 1e-4


def test_impossible_via_points_are_refused(promp):
    flat = tm.ProMP(2, 8).double().set_distribution(torch.zeros(16, dtype=F64),
                                                     torch.zeros(16, 16, dtype=F64))
    with pytest.raises(ValueError, match="impossible"):
        flat.condition(0.5, torch.tensor([1.0, 1.0], dtype=F64))
    with pytest.raises(ValueError, match="impossible"):  # two different exact values at once
        promp.condition(torch.tensor([0.5, 0.5], dtype=F64),
                        torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=F64))
    same = promp.condition(torch.tensor([0.5, 0.5], dtype=F64),
                           torch.tensor([[0.3, 0.2], [0.3, 0.2]], dtype=F64))
    assert torch.allclose(same.mean(torch.tensor([0.5], dtype=F64)),
                          torch.tensor([[0.3, 0.2]], dtype=F64), atol=1e-6)


def test_bad_covariances_and_inputs_are_refused():
    p = tm.ProMP(2, 3).double()
    with pytest.raises(ValueError, match="positive semi-definite"):
        p.set_distribution(torch.zeros(6, dtype=F64), -torch.eye(6, dtype=F64))
    with pytest.raises(ValueError, match="symmetric"):
        p.set_distribution(torch.zeros(6, dtype=F64), torch.triu(torch.ones(6, 6, dtype=F64)))
    with pytest.raises(ValueError, match="std: expected standard deviations >= 0"):
        p.condition(0.5, torch.zeros(2, dtype=F64), std=-1.0)
    with pytest.raises(ValueError, match="y: expected"):
        p.condition(0.5, torch.zeros(3, dtype=F64))


def test_samples_have_the_model_mean_and_covariance(promp):
    y = promp.sample(20000, generator=torch.Generator().manual_seed(1))
    assert y.shape == (20000, promp.mean().shape[0], 2)
    assert (y.mean(0) - promp.mean()).abs().max() < 5 * promp.std().max() / math.sqrt(20000)
    emp = torch.einsum("ntd,nte->tde", y - y.mean(0), y - y.mean(0)) / 19999
    assert (emp - promp.cov()).abs().max() < 0.05 * promp.cov().abs().max()
    yd = promp.sample(20000, generator=torch.Generator().manual_seed(1), derivative=1)
    assert (yd.mean(0) - promp.mean(derivative=1)).abs().max() < 5 * promp.std(
        derivative=1).max() / math.sqrt(20000)
    # velocities and accelerations of a rollout are the time derivatives of its positions
    theta = promp.sample_weights(3, generator=torch.Generator().manual_seed(2))
    fine = promp.rollout(theta, t=torch.linspace(0, 1, 4001, dtype=F64) * promp.tau)
    dt = float(fine.t[1])
    fd = torch.gradient(fine.y, spacing=dt, dim=-2)[0]
    assert (fd - fine.yd)[:, 2:-2].abs().max() < 1e-5 * fine.yd.abs().max()
    fdd = torch.gradient(fine.yd, spacing=dt, dim=-2)[0]
    assert (fdd - fine.ydd)[:, 2:-2].abs().max() < 1e-5 * fine.ydd.abs().max()


def test_temporal_scaling(promp):
    t = torch.linspace(0, 1, 21, dtype=F64) * promp.tau
    slow = promp.mean(2 * t, tau=2 * float(promp.tau))
    assert torch.allclose(slow, promp.mean(t), atol=1e-12)
    assert torch.allclose(promp.mean(2 * t, tau=2 * float(promp.tau), derivative=1),
                          promp.mean(t, derivative=1) / 2, atol=1e-12)


def test_em_with_gaps_and_different_lengths_recovers_the_generating_model():
    g = torch.Generator().manual_seed(3)
    true = tm.ProMP(1, 5).double()
    a = torch.randn(5, 5, dtype=F64, generator=g) * 0.3
    true.set_distribution(torch.linspace(0, 1, 5, dtype=F64), a @ a.T)
    m, sigma = 300, 0.05
    w = true.sample_weights(m, generator=g)  # (M, 5)
    lengths = torch.randint(40, 80, (m,), generator=g)
    items = []
    for i in range(m):  # building ragged test data
        s = torch.linspace(0, 1, int(lengths[i]), dtype=F64)
        y = true.basis(s) @ w[i] + sigma * torch.randn(s.numel(), dtype=F64, generator=g)
        y[10:15] = math.nan  # a gap
        items.append(y[:, None])
    fit = tm.ProMP(1, 5).double().imitate(items, dt=0.01, method="em", n_iter=200)
    ll = torch.tensor(fit.history.loglik)
    assert bool((ll[1:] - ll[:-1] >= -1e-9).all())  # EM never decreases the likelihood
    assert abs(fit.noise_var.sqrt().item() - sigma) < 0.1 * sigma
    assert (fit.weight_mean - true.weight_mean).abs().max() < 0.1
    assert (fit.weight_cov - true.weight_cov).abs().max() < 0.25 * true.weight_cov.abs().max()


def test_blend(promp):
    other = promp.condition(0.5, torch.tensor([1.0, 1.0], dtype=F64), std=0.05)
    mean, cov = tm.blend([promp, other], [1.0, 0.0])
    assert torch.allclose(mean, promp.mean(), atol=1e-8)
    mean, cov = tm.blend([promp, promp], [1.0, 1.0])
    assert torch.allclose(cov, promp.cov() / 2, rtol=1e-6, atol=1e-12)
    act = torch.stack([torch.linspace(1, 0, 101), torch.linspace(0, 1, 101)]).to(F64)
    mean, _ = tm.blend([promp, other], act)
    assert torch.allclose(mean[0], promp.mean()[0], atol=1e-8)
    assert torch.allclose(mean[-1], other.mean()[-1], atol=1e-8)


def test_from_dmp_rollouts():
    from torchmi.dmp.examples import minimum_jerk_demo
    t, y = minimum_jerk_demo(200, dtype=F64)
    dmp = tm.DMP(2, 20).double().imitate(y, dt=float(t[1] - t[0]))
    goals = y[-1] + 0.1 * torch.randn(50, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
    traj = dmp.rollout(goal=goals)
    p = tm.ProMP.from_rollouts(traj, n_basis=15)
    p20 = tm.ProMP.from_rollouts(traj, n_basis=25)  # basis error shrinks with more functions
    assert (p20.mean() - traj.y.mean(0)).abs().max() < 0.5 * (p.mean() - traj.y.mean(0)).abs().max()
    assert (p.mean() - traj.y.mean(0)).abs().max() < 2e-2
    assert (p.std()[-1] - traj.y[:, -1].std(0)).abs().max() < 1e-2


def test_save_load_round_trip(promp, tmp_path):
    back = tm.load(tm.save(promp, tmp_path / "promp.pt")).double()
    assert torch.allclose(back.mean(), promp.mean(), atol=1e-6)
    assert torch.allclose(back.cov(), promp.cov(), atol=1e-6)


@pytest.mark.parametrize("demos", [torch.zeros(0, 50, 2), []])
def test_no_demonstration_gets_a_clear_error(demos):
    with pytest.raises(ValueError, match="demos"):
        tm.ProMP(2, 10).imitate(demos, dt=0.01)
