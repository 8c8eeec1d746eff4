"""tm.CartesianDMP: unit-quaternion orientation checked against analytic truths."""

from __future__ import annotations

import math

import numpy as np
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
    goal = torch.cat([torch.randn(64, 3, dtype=F64, generator=torch.Generator().manual_seed(3)),
                      goals], -1)
    traj = dmp.rollout(goal=goal, n_steps=601)  # 3 tau: the gate is down to 1e-6
    err = Q.rotation_error(goals, traj.q[:, -1]).norm(dim=-1)
    assert err.max() < 1e-5
    assert (traj.y[:, -1] - goal[:, :3]).abs().max() < 1e-5
    assert (traj.q.norm(dim=-1) - 1).abs().max() < 1e-9


def test_orientation_matches_the_analytic_single_axis_solution():
    """Weights that cancel the forcing (phi . w = g - y0 in the log chart): the log error decays
    as the critically damped spring, whose solution is the closed-form transition matrix."""
    dmp = tm.CartesianDMP(n_basis=10).double()
    axis = torch.tensor([1.0, 2.0, 2.0], dtype=F64) / 3.0
    theta_g = 2.0
    q0 = torch.tensor([1.0, 0, 0, 0], dtype=F64)
    qg = Q.exp(0.5 * theta_g * axis)
    xi0 = Q.rotation_error(qg, q0)
    with torch.no_grad():
        dmp.orientation.weights.copy_((-xi0)[:, None].expand(3, 10))
    goal = torch.cat([torch.zeros(3, dtype=F64), qg])
    start = torch.cat([torch.zeros(3, dtype=F64), q0])
    traj = dmp.rollout(y0=start, goal=goal, tau=1.0, dt=0.01, n_steps=101)
    phi = transition(dmp.alpha_z, dmp.beta_z, traj.t)
    theta = theta_g + phi[:, 0, 0] * (0.0 - theta_g)  # angle travelled from q0 towards qg
    got = 2.0 * Q.log(Q.multiply(traj.q, Q.conjugate(q0))) @ axis
    assert (got - theta).abs().max() < 1e-9 * theta_g


def test_log_error_solves_the_orientation_dmp(fitted):
    """xi = 2 log(g q^*) of the returned quaternions obeys tau^2 xidd = alpha (beta (0 - xi) -
    tau xid) + K x (phi . w + xi0) (the "hoffmann" forcing, written out), by DOP853."""
    integrate = pytest.importorskip("scipy.integrate")
    dmp, _, _ = fitted
    o = dmp.orientation
    qg = random_quaternions(1, 9)[0]
    goal = torch.cat([torch.ones(3, dtype=F64), qg])
    traj = dmp.rollout(goal=goal, tau=1.3, dt=0.01, n_steps=131)
    xi0 = Q.rotation_error(qg, dmp.demo_q0).numpy()
    w = o.weights.detach().numpy()
    az, bz, k, ax = o.alpha_z, o.beta_z, o.alpha_z * o.beta_z, o.phase.alpha_x

    def rhs(t, x):
        phase = math.exp(-ax * t / 1.3)
        phi = o.basis(torch.tensor(phase, dtype=F64)).numpy()
        f = k * phase * (w @ phi + xi0)
        return np.concatenate([x[3:], (az * (bz * (0 - x[:3]) - 1.3 * x[3:]) + f) / 1.3**2])

    sol = integrate.solve_ivp(rhs, (0, 1.3), np.concatenate([xi0, np.zeros(3)]),
                              t_eval=traj.t.numpy(), rtol=1e-11, atol=1e-12, method="DOP853")
    xi = Q.rotation_error(qg, traj.q).detach().numpy()
    assert np.abs(xi - sol.y[:3].T).max() < 1e-6 * np.abs(xi0).max()


def test_angular_velocity_and_acceleration_are_the_derivatives_of_q(fitted):
    dmp, _, _ = fitted
    goal = torch.cat([torch.zeros(3, dtype=F64), random_quaternions(1, 10)[0]])
    traj = dmp.rollout(goal=goal, dt=1e-4, n_steps=10001)
    h = 1e-4
    fd = Q.rotation_error(traj.q[2:], traj.q[:-2]) / (2 * h)  # world-frame angular velocity
    assert (fd - traj.omega[1:-1]).abs().max() < 1e-5 * traj.omega.abs().max()
    fdd = (traj.omega[2:] - traj.omega[:-2]) / (2 * h)
    assert (fdd - traj.omegad[1:-1]).abs().max() < 1e-4 * traj.omegad.abs().max()


def test_closed_form_equals_the_dmp_rollout(fitted):
    from torchmi.dmp.cartesian import _closed_form
    dmp, _, _ = fitted
    p = dmp.position
    goals = torch.randn(4, 3, dtype=F64, generator=torch.Generator().manual_seed(11))
    tau = torch.tensor([0.7, 1.0, 1.2, 2.0], dtype=F64)
    yd0 = torch.tensor([0.3, -0.2, 0.1], dtype=F64)
    ref = p.rollout(goal=goals, tau=tau, yd0=yd0, n_steps=150)
    got = _closed_form(p, p._grid(tau, 150, float(p.dt)), p.demo_y0, yd0, goals, tau,
                       float(p.dt))
    for a, b in ((got.y, ref.y), (got.yd, ref.yd), (got.ydd, ref.ydd)):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-10)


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
    for part in (dmp.position, dmp.orientation):
        assert part.weights.grad is not None and part.weights.grad.abs().sum() > 0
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


# ------------------------------------------------------------------ Cartesian primitives in a MoMP
def _cartesian_momp(**kw) -> tm.MoMP:
    """Three pose primitives (arcs up, straight, down) towards three goals in the x-y plane, all
    turning to one demonstrated orientation."""
    t = torch.linspace(0, 1, 101, dtype=F64)
    s = (10 * t**3 - 15 * t**4 + 6 * t**5)[:, None]
    goals = torch.tensor([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [-1.0, 0.0, 0.5]], dtype=F64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    bump = torch.tensor([0.3, 0.0, -0.3], dtype=F64)[:, None, None]
    pos = goals[:, None] * s + bump * torch.sin(math.pi * s) * up
    q = Q.exp(0.5 * torch.tensor([0.4, 0.8, 0.2], dtype=F64) * s).expand(3, -1, -1)
    prims = tm.CartesianDMP(15, batch_shape=(3,)).double().imitate((pos, q), dt=0.01)
    return tm.MoMP(prims, goals[:, :2], **{"bandwidth": 0.5, **kw})


def _poses(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    return torch.cat([p, q.expand(*p.shape[:-1], 4)], -1)


def test_momp_of_cartesian_primitives_gates_poses_on_the_unit_sphere(tmp_path):
    momp = _cartesian_momp(bandwidth=1e-3)  # a one-hot gate at each primitive's stimulus
    assert momp.n_params == 6 * 15 + 3
    y0 = _poses(torch.zeros(3, 3, dtype=F64), torch.tensor([1.0, 0, 0, 0], dtype=F64))
    qg = Q.exp(torch.tensor([0.2, -0.4, 0.1], dtype=F64))
    goal = _poses(momp.stimuli.new_tensor([[0.9, 0.1, 0.4], [0.1, 1.1, 0.6], [-1.0, 0.2, 0.5]]),
                  qg)
    plan = momp.plan(momp.stimuli, y0, goal, torch.ones(3, dtype=F64), dt=0.01)
    own = momp.primitives.rollout(y0=y0, goal=goal, tau=1.0, dt=0.01, n_steps=101)
    assert torch.allclose(plan.movement.y, own.y, atol=1e-9)
    assert torch.allclose(plan.movement.q, own.q, atol=1e-9)
    # a blend of all three stays unit and reaches the goal pose
    mixed = _cartesian_momp(bandwidth=2.0)
    x = torch.tensor([[0.3, 0.4]], dtype=F64)
    with torch.no_grad():
        p = mixed.plan(x, y0[:1], goal[:1], torch.full((1,), 1.0, dtype=F64), dt=0.01,
                       n_steps=301)
    assert (p.gate > 0.1).all()
    assert float((p.movement.q.norm(dim=-1) - 1).abs().max()) < 1e-12
    assert float(Q.rotation_error(qg, p.movement.q[:, -1]).norm(dim=-1).max()) < 1e-3
    assert torch.allclose(p.movement.y[:, -1], goal[:1, :3], atol=1e-3)
    back = tm.load(tm.save(mixed, tmp_path / "cart_momp.pt")).double()
    assert isinstance(back.primitives, tm.CartesianDMP)
    assert torch.allclose(back.plan(x, y0[:1], goal[:1], 1.0, dt=0.01, n_steps=301).movement.q,
                          p.movement.q, atol=1e-9)
    with pytest.raises(ValueError, match="y0"):
        mixed.plan(x, torch.zeros(1, 3, dtype=F64), goal[:1], 1.0)


def test_power_practice_with_cartesian_primitives_improves_the_reward():
    """A simple pose task: pass an orientation via-point at mid-movement (0.3 rad about z more
    than demonstrated) and end at a goal shifted by an unknown bias. PoWER must change the
    orientation weights and the position offsets to collect the reward."""
    momp = _cartesian_momp(weight_std=2.0, offset_std=0.03, n_best=10)
    bias = torch.tensor([0.04, -0.03, 0.02], dtype=F64)
    rest = torch.tensor([1.0, 0, 0, 0], dtype=F64)
    qg = Q.exp(0.5 * torch.tensor([0.4, 0.8, 0.2], dtype=F64))
    gen = torch.Generator().manual_seed(0)

    def episode(x, eps=None):
        n = x.shape[0]
        goal = _poses(torch.cat([x, torch.full((n, 1), 0.5, dtype=F64)], -1), qg)
        plan = momp.plan(x, _poses(torch.zeros(n, 3, dtype=F64), rest), goal,
                         torch.ones(n, dtype=F64), dt=0.02, n_steps=51, eps=eps).movement
        want = Q.multiply(Q.exp(torch.tensor([0.0, 0.0, 0.15], dtype=F64)), plan_mid_demo)
        rot = Q.rotation_error(want, plan.q[:, 25]).norm(dim=-1)
        miss = (plan.y[:, -1] - goal[:, :3] - bias).norm(dim=-1)
        return torch.exp(-0.5 * (miss / 0.03) ** 2 - 0.5 * (rot / 0.1) ** 2)

    with torch.no_grad():
        x0 = momp.stimuli[:1]
        plan_mid_demo = momp.plan(x0, _poses(torch.zeros(1, 3, dtype=F64), rest),
                                  _poses(torch.cat([x0, torch.full((1, 1), 0.5, dtype=F64)],
                                                   -1), qg),
                                  1.0, dt=0.02, n_steps=51).movement.q[0, 25]
        held_out = momp.stimuli + 0.1 * torch.randn(3, 2, dtype=F64, generator=gen)
        before = float(episode(held_out).mean())
        w_orient = momp.primitives.orientation.weights.clone()
        for _ in range(40):  # PoWER on 40 batches of 10 explored trials
            x = momp.stimuli[torch.randint(0, 3, (10,), generator=gen)]
            x = x + 0.1 * torch.randn(10, 2, dtype=F64, generator=gen)
            eps = momp.explore(x, generator=gen)
            momp.update(x, eps, episode(x, eps))
        after = float(episode(held_out).mean())
    assert after > before + 0.3, (before, after)
    assert float((momp.primitives.orientation.weights - w_orient).abs().max()) > 0.1
