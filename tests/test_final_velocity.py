"""tm.FinalVelocityDMP: reaches goal and goal velocity at tau; the moving-goal ODE (scipy)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchmi as tm

F64 = torch.float64
integrate = pytest.importorskip("scipy.integrate")


def hitting_demo(n_t: int = 501):
    """Starts at rest, ends moving: x accelerates to 2 m/s, z comes to rest."""
    t = torch.linspace(0, 1, n_t, dtype=F64)
    return torch.stack([2.0 / 3.0 * t**3, 0.5 * (1 - torch.cos(math.pi * t))], -1), 1 / (n_t - 1)


@pytest.fixture(scope="module", params=["hoffmann", "ijspeert"])
def fitted(request):
    y, dt = hitting_demo()
    return tm.FinalVelocityDMP(2, 30, formulation=request.param).double().imitate(y, dt), y


def test_demo_final_velocity_is_read_from_the_demo(fitted):
    dmp, y = fitted
    assert torch.allclose(dmp.demo_goal_velocity, torch.tensor([2.0, 0.0], dtype=F64),
                          atol=1e-6)
    assert torch.allclose(dmp.demo_goal, y[-1])
    assert (dmp.rollout().y - y).abs().max() < 0.02  # reproduction (exact end, 30 kernels)


def test_reaches_any_goal_with_any_velocity_at_tau(fitted):
    dmp, _ = fitted
    g = torch.Generator().manual_seed(0)
    goal = torch.randn(16, 2, dtype=F64, generator=g)
    gd = 2.0 * torch.randn(16, 2, dtype=F64, generator=g)
    dt = 0.001
    tau = torch.round((0.5 + torch.rand(16, dtype=F64, generator=g)) / dt) * dt  # on the grid
    n = int(round(float(tau.max()) / dt)) + 1
    traj = dmp.rollout(goal=goal, goal_velocity=gd, tau=tau, n_steps=n, dt=dt)
    at = torch.round(tau / dt).long()
    idx = torch.arange(16)
    assert (traj.y[idx, at] - goal).abs().max() < 1e-6 * (1 + goal.abs().max())
    assert (traj.yd[idx, at] - gd).abs().max() < 1e-6 * (1 + gd.abs().max())


def test_free_end_rollout_solves_the_moving_goal_system():
    """exact_end=False: tau^2 ydd = a (b (g_m - y) + tau (gd - yd)) + F by DOP853."""
    y, dt = hitting_demo()
    dmp = tm.FinalVelocityDMP(2, 20, exact_end=False).double().imitate(y, dt)
    goal, gd, tau = np.array([1.0, 0.4]), np.array([1.5, -0.5]), 1.2
    y0 = dmp.demo_y0.numpy()
    w = dmp.weights.detach().numpy()
    az, bz, k = dmp.alpha_z, dmp.beta_z, dmp.alpha_z * dmp.beta_z
    start_goal = goal - gd * tau

    def rhs(t, x):
        s = torch.tensor(t / tau, dtype=F64)
        xs = float(dmp.phase.value(s))
        phi = dmp.basis(torch.tensor(xs, dtype=F64)).numpy()
        f = k * xs * (w @ phi - (start_goal - y0))  # the "hoffmann" forcing
        g_m = goal + gd * (t - tau)
        return np.concatenate([x[2:], (az * (bz * (g_m - x[:2]) + tau * (gd - x[2:])) + f)
                               / tau**2])

    t = np.linspace(0, 1.5, 151)
    sol = integrate.solve_ivp(rhs, (0, 1.5), np.concatenate([y0, np.zeros(2)]), t_eval=t,
                              rtol=1e-11, atol=1e-12, method="DOP853")
    traj = dmp.rollout(goal=torch.as_tensor(goal), goal_velocity=torch.as_tensor(gd), tau=tau,
                       n_steps=151, dt=0.01)
    assert np.abs(traj.y.detach().numpy() - sol.y[:2].T).max() < 1e-6 * np.abs(sol.y[:2]).max()


def test_zero_goal_velocity_free_end_is_the_plain_dmp():
    y, dt = hitting_demo()
    rest = y.clone()
    rest[:, 0] = rest[:, 1]
    fv = tm.FinalVelocityDMP(2, 20, exact_end=False).double().imitate(
        rest, dt, goal_velocity=torch.zeros(2, dtype=F64))
    plain = tm.DMP(2, 20, formulation="hoffmann").double().imitate(rest, dt, method="lstsq")
    assert torch.allclose(fv.rollout().y, plain.rollout().y, atol=1e-12)


def test_inside_a_momp_and_through_save_load(tmp_path):
    y, dt = hitting_demo(101)
    prims = tm.FinalVelocityDMP(2, 10, batch_shape=(3,)).double()
    prims.imitate(y.expand(3, -1, -1).contiguous(), dt)
    momp = tm.MoMP(prims, torch.arange(3, dtype=F64)[:, None], bandwidth=1.0)
    plan = momp.plan(torch.tensor([[0.5]], dtype=F64), y[0][None], y[-1][None],
                     torch.ones(1, dtype=F64))
    assert torch.allclose(plan.movement.yd[0, -1], prims.demo_goal_velocity[0], atol=1e-6)
    back = tm.load(tm.save(momp, tmp_path / "momp_fv.pt"))
    assert isinstance(back.primitives, tm.FinalVelocityDMP)
    back.double()
    assert torch.allclose(back.plan(torch.tensor([[0.5]], dtype=F64), y[0][None], y[-1][None],
                                    torch.ones(1, dtype=F64)).movement.y, plan.movement.y,
                          atol=1e-5)


def test_bad_arguments():
    with pytest.raises(ValueError, match="feature_scaling"):
        tm.FinalVelocityDMP(2, 5, feature_scaling=True)
    dmp = tm.FinalVelocityDMP(2, 5)
    with pytest.raises(ValueError, match="goal_velocity"):
        dmp.rollout(goal_velocity=torch.zeros(3))


def test_runs_the_catching_task():
    """A MoMP of final-velocity primitives (demos ending in motion) plans and executes catches."""
    rest = torch.tensor(tm.tasks.scene.REST, dtype=F64)
    goals = tm.tasks.scene.catch_stimuli().double()  # (3, 2)
    s = torch.linspace(0, 1, 101, dtype=F64)[:, None]
    # reach each catch point, arriving with 0.5 m/s along the last direction of travel
    demos = rest + (goals - rest)[:, None, :] * (s**2 * (3 - 2 * s) + 0.25 * s**2 * (s - 1))
    prims = tm.FinalVelocityDMP(2, 15, batch_shape=(3,)).double().imitate(demos, dt=0.01)
    assert (prims.demo_goal_velocity.norm(dim=-1) > 0.1).all()
    momp = tm.MoMP(prims, goals, bandwidth=0.4)
    task = tm.CatchingTask(tm.default_arm(), tm.BallPhysics(dtype=F64))
    reward, info = task.run(momp, 20, generator=torch.Generator().manual_seed(0))
    assert reward.shape == (20,) and torch.isfinite(reward).all()
    assert info.movement.shape[0] == 20 and torch.isfinite(info.movement).all()


def test_momp_goal_velocity_is_passed_exactly_and_needs_final_velocity_primitives():
    """MoMP.plan(goal_velocity=): the gated movement reaches goal + offset with that velocity."""
    y, dt = hitting_demo(101)
    prims = tm.FinalVelocityDMP(2, 10, batch_shape=(3,)).double()
    prims.imitate(y.expand(3, -1, -1).contiguous(), dt)
    momp = tm.MoMP(prims, torch.arange(3, dtype=F64)[:, None], bandwidth=1.0)
    gd = torch.tensor([[0.7, -1.3], [-2.0, 0.4]], dtype=F64)
    goal = torch.tensor([[1.0, 0.5], [0.2, 0.9]], dtype=F64)
    plan = momp.plan(torch.tensor([[0.3], [1.7]], dtype=F64), y[0].expand(2, 2), goal,
                     torch.full((2,), 0.8, dtype=F64), dt=0.01, goal_velocity=gd)
    k = round(0.8 / 0.01)
    assert torch.allclose(plan.movement.y[:, k], goal, atol=1e-9)
    assert torch.allclose(plan.movement.yd[:, k], gd, atol=1e-9)
    plain = tm.catching_momp()
    with pytest.raises(TypeError, match="goal_velocity"):
        plain.plan(plain.stimuli[:1], torch.zeros(2), plain.stimuli[:1], 1.0,
                   goal_velocity=torch.zeros(1, 2))


def _soft_catch(step: float, match: float, balls):
    task = tm.CatchingTask(tm.default_arm(), tm.BallPhysics(), velocity_match=match,
                           phase_step=step)
    _, info = task.run(tm.catching_momp(final_velocity=True).double(), len(balls), balls=balls)
    return task, info


def test_soft_catch_executes_the_prescribed_fraction_of_the_predicted_ball_velocity():
    """The executed hand passes the predicted catch point, at the predicted time, with
    velocity_match times the predicted in-plane ball velocity (finite differences of the
    executed movement converge to it at first order in the grid step)."""
    balls = tm.BallPhysics().throw(40, generator=torch.Generator().manual_seed(3)).to(
        dtype=F64)
    errors = []
    for step in (0.02, 0.005):
        task, info = _soft_catch(step, 0.5, balls)
        ok = info.predicted_ok
        _, _, _, v_pred = task._predict(balls)
        assert torch.allclose(info.goal_velocity[ok], 0.5 * v_pred[ok], atol=1e-12)
        k = round(1 / step)  # s = 1: the predicted catch time
        assert torch.allclose(info.movement[ok, k], info.stimulus[ok], atol=1e-9)
        v_exec = (info.movement[:, k] - info.movement[:, k - 1]) / (step * info.tau[:, None])
        errors.append(float((v_exec - info.goal_velocity)[ok].norm(dim=-1).max()))
        speed = float(info.goal_velocity[ok].norm(dim=-1).mean())
    assert speed > 1.0  # a real velocity is prescribed (m/s)
    assert errors[1] < 0.35 * errors[0] and errors[1] < 0.02 * speed
    # after the catch the hand brakes: it ends (nearly) at rest inside the workspace
    tail = info.movement[ok, -2:]
    assert float(((tail[:, 1] - tail[:, 0]).norm(dim=-1) / (0.005 * info.tau[ok])).max()) < 0.05


def test_soft_catch_lowers_the_impact_speed_and_needs_final_velocity_primitives():
    balls = tm.BallPhysics().throw(60, generator=torch.Generator().manual_seed(4)).to(
        dtype=F64)
    speeds = []
    for match in (0.0, 1.0):
        _, info = _soft_catch(0.02, match, balls)
        ok = info.catchable & info.predicted_ok
        speeds.append(float((info.hand_velocity - info.ball_velocity)[ok].norm(dim=-1).mean()))
        ball_speed = float(info.ball_velocity[ok].norm(dim=-1).mean())
    # arriving at rest the impact speed is the ball's; matching it removes most of it
    assert abs(speeds[0] - ball_speed) < 0.05 * ball_speed
    assert speeds[1] < 0.3 * speeds[0]
    task = tm.CatchingTask(tm.default_arm(), tm.BallPhysics(), velocity_match=0.5)
    with pytest.raises(TypeError, match="velocity_match"):
        task.run(tm.catching_momp(), 5, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="velocity_match"):
        tm.CatchingTask(tm.default_arm(), tm.BallPhysics(), velocity_match=-1.0)
