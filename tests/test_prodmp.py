"""tm.ProDMP checked against a fine numerical integration (scipy DOP853) of the same DMP."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import torchmi as tm

F64 = torch.float64
integrate = pytest.importorskip("scipy.integrate")


def reference(p: tm.ProDMP, theta: torch.Tensor, t: torch.Tensor, y0, yd0, t0: float = 0.0,
              tau: float = 1.0) -> np.ndarray:
    """tau^2 ydd = alpha (beta (g - y) - tau yd) + alpha beta gate phi . w, by DOP853."""
    w = theta.view(p.n_dims, p.n_basis + 1).numpy()
    centres, widths = p.basis.centres.numpy(), p.basis.widths.numpy()
    ax, az, bz = p.phase.alpha_x, p.alpha_z, p.beta_z

    def rhs(tt, x):
        y, v = x[:p.n_dims], x[p.n_dims:]
        phase = np.exp(-ax * tt / tau)
        psi = np.exp(-widths * (phase - centres) ** 2)
        f = az * bz * phase * (w[:, :-1] @ (psi / psi.sum()))
        return np.concatenate([v, (az * (bz * (w[:, -1] - y) - tau * v) + f) / tau**2])

    sol = integrate.solve_ivp(rhs, (t0, float(t[-1])), np.concatenate([y0, yd0]),
                              t_eval=t.numpy(), rtol=1e-12, atol=1e-13, method="DOP853")
    return sol.y.T


@pytest.mark.parametrize("times", ["uniform", "irregular"])
def test_positions_equal_a_fine_numerical_integration(times):
    p = tm.ProDMP(2, 10).double()
    theta = torch.randn(22, dtype=F64, generator=torch.Generator().manual_seed(0))
    t = (torch.linspace(0, 1.5, 151, dtype=F64) if times == "uniform"
         else torch.tensor([0.0, 0.0137, 0.31, 0.5, 0.77, 0.91, 1.4], dtype=F64))
    y0, yd0 = np.array([0.3, -0.2]), np.array([0.5, 1.0])
    traj = p.rollout(theta, t=t, tau=1.0, y0=torch.as_tensor(y0), yd0=torch.as_tensor(yd0))
    ref = reference(p, theta, t, y0, yd0)
    assert np.abs(traj.y.numpy() - ref[:, :2]).max() <= 1e-6 * np.abs(ref[:, :2]).max()
    assert np.abs(traj.yd.numpy() - ref[:, 2:]).max() <= 1e-5 * np.abs(ref[:, 2:]).max()


def test_temporal_scaling_equals_integration_with_tau():
    p = tm.ProDMP(1, 6).double()
    theta = torch.randn(7, dtype=F64, generator=torch.Generator().manual_seed(1))
    t = torch.linspace(0, 2.0, 101, dtype=F64)
    traj = p.rollout(theta, t=t, tau=2.0, y0=torch.zeros(1, dtype=F64))
    ref = reference(p, theta, t, np.zeros(1), np.zeros(1), tau=2.0)
    assert np.abs(traj.y.numpy() - ref[:, :1]).max() <= 1e-6 * np.abs(ref[:, :1]).max()


def test_replanning_from_any_state_is_smooth_and_exact():
    p = tm.ProDMP(2, 10).double()
    theta = torch.randn(22, dtype=F64, generator=torch.Generator().manual_seed(2))
    t = torch.linspace(0, 1, 101, dtype=F64)
    y0 = torch.tensor([0.3, -0.2], dtype=F64)
    base = p.rollout(theta, t=t, tau=1.0, y0=y0)
    on = p.rollout(theta, t=t, tau=1.0, y0=base.y[40], yd0=base.yd[40], t0=0.4)
    assert torch.allclose(on.y[40:], base.y[40:], atol=1e-12)  # same state: same movement
    # a perturbed state: starts exactly there, velocity continuous, and matches integration
    yr, ydr = base.y[40] + 0.1, base.yd[40] - 0.5
    new = p.rollout(theta, t=t, tau=1.0, y0=yr, yd0=ydr, t0=0.4)
    assert torch.allclose(new.y[40], yr, atol=1e-12) and torch.allclose(new.yd[40], ydr,
                                                                         atol=1e-12)
    ref = reference(p, theta, t[40:], yr.numpy(), ydr.numpy(), t0=0.4)
    assert np.abs(new.y[40:].numpy() - ref[:, :2]).max() <= 1e-6 * np.abs(ref[:, :2]).max()


def test_imitation_recovers_the_weight_distribution_of_its_own_rollouts():
    true = tm.ProDMP(2, 5).double()
    g = torch.Generator().manual_seed(3)
    a = torch.randn(12, 12, dtype=F64, generator=g) * 0.2
    true.set_distribution(torch.randn(12, dtype=F64, generator=g), a @ a.T)
    theta = true.sample_weights(40, generator=g)
    y0 = torch.randn(40, 2, dtype=F64, generator=g)
    t = torch.linspace(0, 1, 201, dtype=F64)
    demos = true.rollout(theta, t=t, tau=1.0, y0=y0, yd0=torch.zeros_like(y0)).y
    fit = tm.ProDMP(2, 5).double().imitate(demos, dt=0.005, regularization=1e-12,
                                           yd0=torch.zeros_like(y0))
    emp = theta - theta.mean(0)
    assert torch.allclose(fit.weight_mean, theta.mean(0), atol=1e-4)
    assert torch.allclose(fit.weight_cov, emp.T @ emp / 39, atol=1e-4)
    assert torch.allclose(fit.demo_y0, y0.mean(0), atol=1e-12)
    # without the start velocities (estimated by differences) the movements are still the same
    est = tm.ProDMP(2, 5).double().imitate(demos, dt=0.005)
    assert (est.rollout(theta, t=t, y0=y0).y - demos).abs().max() < 1e-2 * demos.abs().max()


def test_distribution_is_conditioned_on_the_start_and_on_via_points():
    p = tm.ProDMP(2, 8).double()
    g = torch.Generator().manual_seed(4)
    a = torch.randn(18, 18, dtype=F64, generator=g) * 0.3
    p.set_distribution(torch.randn(18, dtype=F64, generator=g), a @ a.T)
    y0 = torch.tensor([[0.0, 1.0], [2.0, -1.0]], dtype=F64)  # two starts at once
    t = torch.linspace(0, 1, 101, dtype=F64)
    assert torch.allclose(p.mean(t, tau=1.0, y0=y0)[:, 0], y0, atol=1e-12)
    assert p.std(t, tau=1.0, y0=y0)[..., 0, :].abs().max() < 1e-12  # the start is certain
    cond = p.condition(0.6, torch.tensor([0.5, 0.5], dtype=F64), tau=1.0, y0=y0[0])
    assert torch.allclose(cond.mean(torch.tensor([0.6], dtype=F64), tau=1.0, y0=y0[0]),
                          torch.tensor([[0.5, 0.5]], dtype=F64), atol=1e-6)
    samples = cond.sample(500, t=t, tau=1.0, y0=y0[0], generator=g)
    assert samples.shape == (500, 101, 2)
    assert (samples[:, 60] - 0.5).abs().max() < 1e-5


def test_errors_and_round_trip(tmp_path):
    p = tm.ProDMP(2, 4).double()
    with pytest.raises(ValueError, match="theta: expected"):
        p.rollout(torch.zeros(7, dtype=F64))
    with pytest.raises(ValueError, match="y0: expected"):
        p.rollout(y0=torch.zeros(3, dtype=F64))
    p.set_distribution(torch.ones(10, dtype=F64), torch.eye(10, dtype=F64))
    back = tm.load(tm.save(p, tmp_path / "prodmp.pt")).double()
    assert torch.allclose(back.mean(), p.mean(), atol=1e-6)


def test_rollout_is_differentiable_in_weights_and_start():
    p = tm.ProDMP(2, 5).double()
    t = torch.linspace(0, 1, 7, dtype=F64)
    theta = torch.randn(2, 12, dtype=F64, requires_grad=True)
    y0 = torch.randn(2, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: p.rollout(a, t=t, tau=1.0, y0=b).yd,
                                    (theta, y0))
