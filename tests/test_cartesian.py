"""tm.CartesianDMP: unit-quaternion orientation checked against analytic truths."""

from __future__ import annotations

import math

import pytest
import torch

import torchmi as tm
from torchmi.dmp import quaternion as Q
from torchmi.dmp._response import transition

F64 = torch.float64


def pose_demo(T: int = 201):
    t = torch.linspace(0.0, 1.0, T, dtype=F64)
    s = 10 * t**3 - 15 * t**4 + 6 * t**5  # minimum jerk: starts and ends at rest
    pos = torch.stack([s, 0.3 * torch.sin(math.pi * s), s**2], -1)
    axis = torch.tensor([0.0, 0.6, 0.8], dtype=F64)
    q = Q.exp(0.5 * (1.2 * s)[:, None] * axis)
    return pos, q, float(t[1] - t[0])


def random_quaternions(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, dtype=F64, generator=g)
    return q / q.norm(dim=-1, keepdim=True)


@pytest.fixture(scope="module")
def fitted():
    pos, q, dt = pose_demo()
    return tm.CartesianDMP(n_basis=30).double().imitate((pos, q), dt), pos, q


def test_quaternion_maps_are_inverse():
    r = torch.randn(100, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    r = r / r.norm(dim=-1, keepdim=True) * torch.linspace(0, 1.5, 100, dtype=F64)[:, None]
    assert torch.allclose(Q.log(Q.exp(r)), r, atol=1e-12)
    q = random_quaternions(50, 1)
    p = random_quaternions(50, 2)
    # rotation_error(p, q) rotates q onto p
    assert torch.allclose(Q.multiply(Q.exp(0.5 * Q.rotation_error(p, q)), q).abs(), p.abs(),
                          atol=1e-12)


def test_reproduces_the_demonstration(fitted):
    dmp, pos, q = fitted
    traj = dmp.rollout()
    assert (traj.y - pos).abs().max() < 2e-3
    assert Q.rotation_error(q, traj.q).norm(dim=-1).max() < 1e-3


def test_converges_to_any_goal_orientation_and_stays_unit(fitted):
    dmp, _, _ = fitted
    goals = random_quaternions(64, 3)
    goals[0] = -dmp.demo_q0  # the start itself, given with the other sign
    goals[1] = Q.multiply(Q.exp(torch.tensor([0.0, 0.0, 0.5 * (math.pi - 1e-3)], dtype=F64)),
                          dmp.demo_q0)  # nearly half a turn away
    goal = torch.cat([torch.randn(64, 3, dtype=F64), goals], -1)
    traj = dmp.rollout(goal=goal, n_steps=401)  # 2 tau
    err = Q.rotation_error(goals, traj.q[:, -1]).norm(dim=-1)
    assert err.max() < 1e-4
    assert (traj.y[:, -1] - goal[:, :3]).abs().max() < 1e-3
    assert (traj.q.norm(dim=-1) - 1).abs().max() < 1e-9


def test_orientation_matches_the_analytic_single_axis_solution():
    """Zero forcing, start and goal about one axis: the angle obeys the scalar critically damped
    system, whose solution is the closed-form transition matrix."""
    dmp = tm.CartesianDMP(n_basis=10).double()
    axis = torch.tensor([1.0, 2.0, 2.0], dtype=F64) / 3.0
    theta_g = 2.0
    q0 = torch.tensor([1.0, 0, 0, 0], dtype=F64)
    goal = torch.cat([torch.zeros(3, dtype=F64), Q.exp(0.5 * theta_g * axis)])
    start = torch.cat([torch.zeros(3, dtype=F64), q0])
    traj = dmp.rollout(y0=start, goal=goal, tau=1.0, dt=0.01, n_steps=101)
    phi = transition(dmp.alpha_z, dmp.beta_z, traj.t)
    theta = theta_g + phi[:, 0, 0] * (0.0 - theta_g)
    got = 2.0 * Q.log(traj.q) @ axis
    assert (got - theta).abs().max() < 1e-5 * theta_g  # RK4 with h = tau / 300


def test_orientation_matches_a_fine_quaternion_euler_integration():
    """Random forcing weights (rotation about changing axes): the RK4 rollout in the goal's chart
    equals a fine first-order integration written out on the sphere, q <- exp(h omega / 2) q."""
    g = torch.Generator().manual_seed(7)
    dmp = tm.CartesianDMP(n_basis=8).double()
    with torch.no_grad():
        dmp.weights.copy_(30.0 * torch.randn(3, 8, dtype=F64, generator=g))
    q0, qg = random_quaternions(2, 8)
    start = torch.cat([torch.zeros(3, dtype=F64), q0])
    goal = torch.cat([torch.zeros(3, dtype=F64), qg])
    traj = dmp.rollout(y0=start, goal=goal, tau=1.0, dt=0.01, n_steps=101)
    h, sub = 1e-4, 100
    q, eta = q0.clone(), torch.zeros(3, dtype=F64)
    ref = [q]
    for k in range(100 * sub):
        x = math.exp(-dmp.position.phase.alpha_x * k * h)
        f = dmp.position.basis(torch.tensor(x, dtype=F64)) * x @ dmp.weights.detach().T
        err = Q.rotation_error(qg, q)
        eta = eta + h * (dmp.alpha_z * (dmp.beta_z * err - eta) + f)
        q = Q.multiply(Q.exp(0.5 * h * eta), q)
        if (k + 1) % sub == 0:
            ref.append(q)
    ref = torch.stack(ref)
    assert Q.rotation_error(ref, traj.q).norm(dim=-1).max() < 2e-3  # Euler's own O(h) error


def test_batched_goals_equal_single_rollouts(fitted):
    dmp, _, _ = fitted
    goal = torch.cat([torch.randn(3, 3, dtype=F64), random_quaternions(3, 4)], -1)
    both = dmp.rollout(goal=goal)
    for i in range(3):
        one = dmp.rollout(goal=goal[i])
        assert torch.allclose(both.q[i], one.q, atol=1e-12)
        assert torch.allclose(both.y[i], one.y, atol=1e-12)


def test_goal_switching_is_continuous_and_reaches_the_new_goal(fitted):
    dmp, _, _ = fitted
    goals = random_quaternions(2, 5)
    g1 = torch.cat([torch.zeros(3, dtype=F64), goals[0]])
    g2 = torch.cat([torch.ones(3, dtype=F64), goals[1]])
    traj = dmp.rollout(goal=g1, new_goal=g2, switch_time=0.4, n_steps=601)
    assert Q.rotation_error(goals[1], traj.q[-1]).norm() < 1e-4
    assert (traj.y[-1] - 1).abs().max() < 1e-3
    # no jump at the switch: every step is bounded by the largest rate times dt
    dt = float(traj.t[1])
    dq = Q.rotation_error(traj.q[1:], traj.q[:-1]).norm(dim=-1)
    assert dq.max() <= 1.05 * traj.omega.norm(dim=-1).max() * dt
    d_omega = (traj.omega[1:] - traj.omega[:-1]).norm(dim=-1)
    assert d_omega.max() <= 1.05 * traj.omegad.norm(dim=-1).max() * dt


def test_gradients_reach_goal_and_weights(fitted):
    dmp, _, _ = fitted
    goal = torch.cat([torch.ones(3, dtype=F64), random_quaternions(1, 6)[0]]).requires_grad_()
    traj = dmp.rollout(goal=goal, n_steps=50)
    (traj.q.sum() + traj.y.sum()).backward()
    assert torch.isfinite(goal.grad).all() and goal.grad.abs().sum() > 0
    assert dmp.weights.grad is not None and dmp.weights.grad.abs().sum() > 0
    dmp.zero_grad()


def test_non_unit_quaternions_are_refused(fitted):
    dmp, pos, q = fitted
    with pytest.raises(ValueError, match="demo .*unit quaternions"):
        tm.CartesianDMP(10).double().imitate((pos, q * 1.01), 0.005)
    with pytest.raises(ValueError, match="goal .*unit quaternions"):
        dmp.rollout(goal=torch.tensor([0, 0, 0, 1.0, 1.0, 0, 0], dtype=F64))
    with pytest.raises(ValueError, match="goal: expected poses"):
        dmp.rollout(goal=torch.zeros(6, dtype=F64))


def test_save_load_round_trip(fitted, tmp_path):
    dmp, _, _ = fitted
    path = tm.save(dmp, tmp_path / "cart.pt")
    back = tm.load(path)
    assert isinstance(back, tm.CartesianDMP)
    # tm.load rebuilds in the default dtype (float32 here)
    assert torch.allclose(back.double().rollout().q, dmp.rollout().q, atol=1e-5)
