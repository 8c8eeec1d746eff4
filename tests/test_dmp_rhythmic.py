"""torchmi.RhythmicDMP: limit-cycle primitive imitating one period."""

from __future__ import annotations

import math

import pytest
import torch

import torchmi as tm

F64 = torch.float64
PERIOD, T = 0.8, 200


def periodic_demo(batch: tuple[int, ...] = ()) -> torch.Tensor:
    """One period (T samples, endpoint excluded) of a two-harmonic 2-D curve."""
    t = torch.arange(T, dtype=F64) * (PERIOD / T)
    th = 2 * math.pi * t / PERIOD
    y = torch.stack([0.5 + torch.sin(th) + 0.3 * torch.cos(2 * th),
                     -1.0 + 0.7 * torch.cos(th) - 0.2 * torch.sin(3 * th)], -1)
    return y.expand(*batch, T, 2).clone()


def fitted(**kw) -> tm.RhythmicDMP:
    return tm.RhythmicDMP(2, 40, **kw).double().imitate(periodic_demo(), dt=PERIOD / T)


def test_reproduces_periodic_demo():
    y = periodic_demo()
    dmp = fitted()
    traj = dmp.rollout(n_steps=T)
    assert abs(float(dmp.tau) - PERIOD) < 1e-12
    assert (traj.y - y).pow(2).mean().sqrt() < 1e-3
    # analytic velocity of the first harmonic term at t = 0: 2 pi / P
    assert abs(float(traj.yd.detach()[0, 0]) - 2 * math.pi / PERIOD) < 1e-2


def test_keeps_oscillating_at_the_imitated_period_from_any_start():
    y = periodic_demo()
    dmp = fitted()
    n = 6 * T
    traj = dmp.rollout(y0=torch.tensor([3.0, 2.0], dtype=F64), yd0=torch.zeros(2, dtype=F64),
                       n_steps=n)
    last = traj.y[-T:]
    # converged onto the demonstrated cycle, with the demonstrated period
    assert (last - y).abs().max() < 1e-2
    assert (traj.y[-T:] - traj.y[-2 * T:-T]).abs().max() < 1e-6
    spectrum = torch.fft.rfft(last[:, 0] - last[:, 0].mean()).abs()
    assert int(spectrum.argmax()) == 1  # the fundamental is one cycle per imitated period


def test_frequency_amplitude_and_anchor_modulation():
    y = periodic_demo()
    dmp = fitted()
    slow = dmp.rollout(tau=2 * PERIOD, n_steps=2 * T, dt=PERIOD / T)
    assert (slow.y[::2] - y).abs().max() < 1e-3   # same cycle, twice the period
    anchor = dmp.demo_goal + torch.tensor([1.0, -2.0], dtype=F64)
    amp = torch.tensor([2.0, 0.5], dtype=F64)
    n = 5 * T
    mod = dmp.rollout(goal=anchor, amplitude=amp, n_steps=n)
    cycle = mod.y[-T:]
    expected = anchor + amp * (y - dmp.demo_goal)  # linear system: the cycle scales about g
    assert (cycle - expected).abs().max() < 1e-3
    # the default start is put on the modulated cycle: no transient at all
    assert (mod.y[:T] - expected).abs().max() < 1e-3


def test_batched_imitation_and_round_trip():
    ys = periodic_demo((3,)) * torch.tensor([1.0, 2.0, -1.0], dtype=F64)[:, None, None]
    dmp = tm.RhythmicDMP(2, 30, batch_shape=(3,)).double().imitate(ys, dt=PERIOD / T)
    alone = tm.RhythmicDMP(2, 30).double().imitate(ys[2], dt=PERIOD / T)
    assert torch.allclose(dmp.weights[2], alone.weights, atol=1e-8)
    clone = tm.RhythmicDMP(**dmp.config()).double()
    clone.load_state_dict(dmp.state_dict())
    assert torch.equal(clone.rollout(n_steps=50).y, dmp.rollout(n_steps=50).y)
    assert dmp.rollout(amplitude=torch.ones(5, 1, 2, dtype=F64)).y.shape == (5, 3, T + 1, 2)


def test_gradient_and_lwr_fits():
    y = periodic_demo()
    for method, tol in (("lwr", 5e-2), ("ridge", 1e-3)):
        dmp = tm.RhythmicDMP(2, 40).double().imitate(y, dt=PERIOD / T, method=method)
        assert (dmp.rollout(n_steps=T).y - y).pow(2).mean().sqrt() < tol
    grad = tm.RhythmicDMP(2, 40).double().imitate(y, dt=PERIOD / T, method="gradient",
                                                  n_iter=150, lr=0.05)
    assert grad.history.loss[-1] < 1e-2 * grad.history.loss[0]


def test_rhythmic_gradcheck_period_and_amplitude():
    dmp = fitted()
    tau = torch.tensor(0.9, dtype=F64, requires_grad=True)
    amp = torch.tensor([1.1, 0.9], dtype=F64, requires_grad=True)

    def f(tau, amp):
        return dmp.rollout(tau=tau, amplitude=amp, n_steps=6, dt=0.1).y

    assert torch.autograd.gradcheck(f, (tau, amp), eps=1e-6, atol=1e-5)


def test_rhythmic_bad_input():
    dmp = tm.RhythmicDMP(2, 10)
    with pytest.raises(ValueError, match="amplitude.*n_dims=2"):
        dmp.rollout(amplitude=torch.ones(3))
    with pytest.raises(ValueError, match="demo.*NaN"):
        dmp.imitate(torch.full((20, 2), float("nan")), dt=0.1)
    with pytest.raises(ValueError, match="n_basis"):
        tm.RhythmicDMP(2, 0)
