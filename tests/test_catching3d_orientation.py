"""Cartesian (position + orientation) primitives for the 3-D catching task: the quaternion
helpers, orientation goal offsets in the MoMP (PoWER, gradient), the task's planned cup axis and
a save/load round trip."""

from __future__ import annotations

import math

import pytest
import torch

import torchmi as tm
from torchmi.dmp import quaternion as Q

F64 = torch.float64
EZ = torch.tensor([0.0, 0.0, 1.0], dtype=F64)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _unit(n: int, seed: int) -> torch.Tensor:
    v = torch.randn(n, 3, dtype=F64, generator=gen(seed))
    return v / v.norm(dim=-1, keepdim=True)


def _rodrigues(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """R = I + sin(t) [k]x + (1 - cos(t)) [k]x^2 (an independent construction)."""
    k = axis
    zero = torch.zeros_like(k[..., 0])
    kx = torch.stack([torch.stack([zero, -k[..., 2], k[..., 1]], -1),
                      torch.stack([k[..., 2], zero, -k[..., 0]], -1),
                      torch.stack([-k[..., 1], k[..., 0], zero], -1)], -2)
    s, c = angle.sin()[..., None, None], angle.cos()[..., None, None]
    return torch.eye(3, dtype=F64) + s * kx + (1 - c) * kx @ kx


def test_quaternion_from_matrix_rotate_and_between():
    axis, angle = _unit(500, 0), torch.rand(500, dtype=F64, generator=gen(1)) * math.pi
    angle[:3] = math.pi                                   # half turns: the trace formula fails
    rot = _rodrigues(axis, angle)
    q = Q.from_matrix(rot)
    want = Q.exp(0.5 * angle[:, None] * axis)             # the same rotation, up to the sign
    sign = torch.where((q * want).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    torch.testing.assert_close(q, sign * want, atol=1e-12, rtol=0)
    v = torch.randn(500, 3, dtype=F64, generator=gen(2))
    torch.testing.assert_close(Q.rotate(q, v), (rot @ v[..., None])[..., 0], atol=1e-12,
                               rtol=0)
    # minimal rotation: takes a onto b, by the angle between them, about an axis normal to both
    a, b = _unit(500, 3), _unit(500, 4)
    b[:2] = -a[:2]                                        # opposite vectors: a half turn
    turn = Q.between(a, b)
    assert float((turn.norm(dim=-1) - 1).abs().max()) < 1e-12
    torch.testing.assert_close(Q.rotate(turn, a), b, atol=1e-12, rtol=0)
    r = 2 * Q.log(turn)
    torch.testing.assert_close(r.norm(dim=-1), torch.acos((a * b).sum(-1).clamp(-1, 1)),
                               atol=1e-7, rtol=0)
    assert float((r * a).sum(-1).abs().max()) < 1e-12


def _cart_momp(**kw) -> tm.MoMP:
    """Two pose primitives (a reach and an arc), both turning 1 rad about an oblique axis."""
    t = torch.linspace(0, 1, 101, dtype=F64)
    s = (10 * t**3 - 15 * t**4 + 6 * t**5)[:, None]
    goals = torch.tensor([[0.5, 0.0, 0.3], [0.0, 0.5, 0.3]], dtype=F64)
    pos = goals[:, None] * s + torch.tensor([0.0, 0.1], dtype=F64)[:, None, None] * torch.sin(
        math.pi * s)
    turn = torch.tensor([0.6, -0.48, 0.64], dtype=F64)
    q = Q.exp(0.5 * s * turn).expand(2, -1, -1)
    prims = tm.CartesianDMP(12, batch_shape=(2,)).double().imitate((pos, q), dt=0.01)
    return tm.MoMP(prims, goals, **{"bandwidth": 0.3, "learn_orientation_offsets": True,
                                    **kw}).double()


def _pose(p, q):
    return torch.cat([p, q.expand(*p.shape[:-1], 4)], -1)


def test_orientation_offsets_turn_the_goal_and_stay_unit():
    momp = _cart_momp()
    assert momp.n_params == 6 * 12 + 3 + 3
    rho = torch.tensor([[0.3, -0.2, 0.1], [-0.1, 0.4, 0.2]], dtype=F64)
    with torch.no_grad():
        momp.orientation_offset.copy_(rho)
    theta = momp.theta()
    torch.testing.assert_close(theta[:, -3:], rho)
    momp.set_theta(theta + 1.0)
    torch.testing.assert_close(momp.orientation_offset.detach(), rho + 1.0)
    momp.set_theta(theta)
    q0 = Q.exp(torch.tensor([0.1, 0.2, -0.3], dtype=F64))
    qg = Q.exp(torch.tensor([-0.4, 0.3, 0.5], dtype=F64))
    y0 = _pose(torch.zeros(3, dtype=F64), q0)
    goal = _pose(momp.stimuli, qg)
    with torch.no_grad():    # converged (s = 6): each primitive ends at exp(rho_i / 2) q_g
        each = momp.rollouts(y0, goal, torch.ones((), dtype=F64), n_steps=601, dt=0.01)
        mixed = momp.plan(torch.tensor([[0.25, 0.25, 0.3]], dtype=F64), y0, goal[:1],
                          1.0, n_steps=301, dt=0.01)
    want = Q.multiply(Q.exp(0.5 * rho), qg)                            # (K, 4)
    err = Q.rotation_error(want, each.q[torch.arange(2), torch.arange(2), -1])
    assert float(err.norm(dim=-1).max()) < 1e-6
    assert (mixed.gate > 0.2).all()            # a real blend of both, still on the unit sphere
    assert float((mixed.movement.q.norm(dim=-1) - 1).abs().max()) < 1e-9
    assert float((each.q.norm(dim=-1) - 1).abs().max()) < 1e-9
    with pytest.raises(ValueError, match="learn_orientation_offsets"):
        tm.MoMP(tm.DMP(3, 5, batch_shape=(2,)), torch.zeros(2, 3), 0.3,
                learn_orientation_offsets=True)


def test_power_updates_orientation_offsets_by_hand():
    """Two trials of primitive 0 (one-hot shares) with orientation exploration (0.1, 0, 0) and
    (-0.1, 0.2, 0), rewards 0.75 and 0.25: PoWER's offset is the reward-weighted mean
    (0.75 (0.1, 0, 0) + 0.25 (-0.1, 0.2, 0)) / 1 = (0.05, 0.05, 0), its adapted scale
    sqrt(mean_d sum_j w_j eps_jd^2) = sqrt((0.01 + 0.01 + 0) / 3); primitive 1 (no share) keeps
    its parameters."""
    momp = _cart_momp(weight_std=0.0, offset_std=0.0)
    eps = torch.zeros(2, momp.n_params, dtype=F64)
    eps[0, -3:] = torch.tensor([0.1, 0.0, 0.0], dtype=F64)
    eps[1, -3:] = torch.tensor([-0.1, 0.2, 0.0], dtype=F64)
    shares = torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=F64)
    theta = momp.theta().detach().clone()
    stats = momp.update(momp.stimuli[[0, 0]], eps, torch.tensor([0.75, 0.25], dtype=F64),
                        shares=shares)
    torch.testing.assert_close(momp.orientation_offset[0].detach(),
                               torch.tensor([0.05, 0.05, 0.0], dtype=F64), atol=1e-15, rtol=0)
    torch.testing.assert_close(momp.theta()[1].detach(), theta[1])
    assert abs(float(momp.std[0, 2]) - math.sqrt(0.02 / 3)) < 1e-15
    assert float(momp.std[1, 2]) == 0.1 and "orientation_std" in stats
    # exploration draws the orientation block with its own scale
    draws = momp.explore(momp.stimuli[[1]].expand(4000, 3), generator=gen(5))
    assert abs(float(draws[:, -3:].std()) - 0.1) < 0.005


def test_gradient_learner_steps_the_orientation_offsets():
    """Adam's first step moves every coordinate with a gradient by lr times its unit: the
    orientation offsets by lr * orientation_std, towards a target orientation."""
    momp = _cart_momp(orientation_std=0.2)
    learner = tm.GradientLearner(momp, lr=0.1, max_grad_norm=None)
    assert any(p is momp.orientation_offset for p in learner.parameters)
    y0 = _pose(torch.zeros(3, dtype=F64), Q.exp(torch.zeros(3, dtype=F64)))
    goal = _pose(momp.stimuli[:1], Q.exp(torch.tensor([0.2, 0.1, 0.0], dtype=F64)))
    target = Q.exp(torch.tensor([0.4, -0.2, 0.1], dtype=F64))

    def objective():
        q = momp.plan(momp.stimuli[:1], y0, goal, 1.0, n_steps=201, dt=0.01).movement.q
        return -Q.rotation_error(target, q[:, -1]).square().sum()

    with torch.no_grad():
        before = float(objective())
    rho = momp.orientation_offset.detach().clone()
    learner.step(objective)
    step = (momp.orientation_offset.detach() - rho).abs()
    torch.testing.assert_close(step[0], torch.full((3,), 0.02, dtype=F64), atol=1e-6, rtol=0)
    with torch.no_grad():
        assert float(objective()) > before


@pytest.fixture(scope="module")
def setup():
    world = tm.BallPhysics(drag=0.0, noise_std=0.0, release=tm.iiwa_release(), dtype=F64)
    arm = tm.SerialArm.iiwa()
    task = tm.SerialCatchingTask(arm, world)
    momp = tm.serial_catching_momp(task, world.throw(8, generator=gen(1)), orientation=True)
    return world, arm, task, momp


def test_the_task_plans_the_cup_orientation(setup):
    world, arm, task, momp = setup
    assert isinstance(momp.primitives, tm.CartesianDMP) and momp.learn_orientation_offsets
    # the rest orientation is the rest flange's; the catch orientation points the cup at -v
    torch.testing.assert_close(Q.rotate(task.rest_quat, EZ), task.rest_axis, atol=1e-12, rtol=0)
    balls = world.throw(10, generator=gen(2))
    point, _, axis, ok = task.predict_catch(balls)
    q_goal = task.catch_orientation(axis)
    torch.testing.assert_close(Q.rotate(q_goal, EZ), axis, atol=1e-12, rtol=0)
    # zero offsets: the planned orientation converges to the catch orientation, and its cup
    # axis to the facing axis (plan to s = 4)
    y0 = torch.cat([task.rest, task.rest_quat])
    with torch.no_grad():
        plan = momp.plan(point, y0, torch.cat([point, q_goal], -1), 1.0, n_steps=101,
                         dt=0.04).movement
    assert float((plan.q.norm(dim=-1) - 1).abs().max()) < 1e-9
    assert float((Q.rotate(plan.q[:, -1], EZ) - axis).norm(dim=-1).max()) < 1e-6
    # the episode: IK follows the planned cup axis (kinematic execution: q is the IK path)
    reward, info = task.run(momp, 10, balls=balls)
    k = int(round(1.0 / task.phase_step))
    assert info.orientation.shape == (10, info.q.shape[1], 4)
    assert float((info.orientation.norm(dim=-1) - 1).abs().max()) < 1e-9
    torch.testing.assert_close(info.orientation[:, 0], task.rest_quat.expand(10, 4))
    cup = arm.pose(info.q)[..., :3, 2]
    planned_cup = Q.rotate(info.orientation, EZ)
    good = ~info.unreachable
    assert int(good.sum()) >= 8
    assert float((cup - planned_cup).norm(dim=-1)[good].max()) < 1e-3
    assert float((cup[:, k] - axis).norm(dim=-1)[good].max()) < 0.05   # ~facing at the catch


def test_practice_learns_orientation_offsets_and_round_trips(setup, tmp_path):
    world, arm, task, _ = setup
    momp = tm.serial_catching_momp(task, world.throw(8, generator=gen(1)), orientation=True)
    task.practice(momp, 10, batch_size=10, generator=gen(3))
    assert float(momp.orientation_offset.detach().abs().max()) > 1e-3   # PoWER moved them
    balls = world.throw(10, generator=gen(4))
    reward, _ = task.run(momp, 10, balls=balls)
    back = tm.load(tm.save(momp, tmp_path / "cart.pt"))
    assert back.learn_orientation_offsets and isinstance(back.primitives, tm.CartesianDMP)
    again, _ = task.run(back, 10, balls=balls)
    assert torch.equal(reward, again)
    skill = tm.load(tm.save(tm.Skill.from_task(task, momp, name="cart"), tmp_path / "s.pt"))
    via, _ = task.run(skill.policy(task), 10, balls=balls)
    assert torch.equal(reward, via)
    # further practice continues identically (PoWER memory, exploration scales saved)
    task.practice(momp, 10, batch_size=10, generator=gen(6))
    task.practice(back, 10, batch_size=10, generator=gen(6))
    assert torch.equal(momp.theta(), back.theta())


def test_primitives_from_recorded_hand_paths(setup):
    """demos=: two recorded pose paths (an arc, turning the cup) become the primitives; the MoMP
    planned at a demo's own end, from its start, replays it (one-hot gate)."""
    _, _, task, _ = setup
    t = torch.linspace(0, 1, 51, dtype=F64)[:, None]
    s = 10 * t**3 - 15 * t**4 + 6 * t**5                 # recorded at rest at both ends
    ends = torch.tensor([[0.5, 0.2, 0.7], [0.45, -0.25, 0.6]], dtype=F64)
    rest = task.rest
    pos = rest + s * (ends[:, None] - rest) + 0.1 * torch.sin(math.pi * s) * EZ
    turn = torch.tensor([[0.0, 0.5, 0.3], [0.2, -0.6, 0.0]], dtype=F64)
    q = Q.multiply(Q.exp(0.5 * s * turn[:, None]), task.rest_quat)
    momp = tm.serial_catching_momp(task, None, demos=torch.cat([pos, q], -1), orientation=True,
                                   bandwidth=1e-3)
    torch.testing.assert_close(momp.stimuli, ends)
    with torch.no_grad():
        plan = momp.plan(ends, torch.cat([pos[:, 0], q[:, 0]], -1),
                         torch.cat([pos[:, -1], q[:, -1]], -1), 1.0, n_steps=51, dt=0.02).movement
    assert float((plan.y - pos).norm(dim=-1).max()) < 5e-3
    assert float(Q.rotation_error(q, plan.q).norm(dim=-1).max()) < 5e-3
    with pytest.raises(ValueError, match="demos"):
        tm.serial_catching_momp(task, None, demos=pos, orientation=True)
    with pytest.raises(ValueError, match="balls"):
        tm.serial_catching_momp(task, None)


def test_a_cartesian_iiwa_skill_projects_onto_the_plane(setup):
    """Serial -> planar transfer of a Cartesian skill: the plane keeps the position part, each
    planar primitive the projection of the iiwa primitive's position path (any 3-D goal)."""
    world, _, task, _ = setup
    g = gen(7)
    own = tm.serial_catching_momp(task, world.throw(8, generator=gen(1)), orientation=True)
    with torch.no_grad():
        own.goal_offset.add_(0.03 * torch.randn(own.goal_offset.shape, generator=g, dtype=F64))
        own.orientation_offset.add_(0.2 * torch.randn(own.n_primitives, 3, generator=g,
                                                      dtype=F64))
    planar_task = tm.CatchingTask(tm.default_arm(), tm.BallPhysics(dtype=F64))
    moved = tm.transfer_skill(tm.Skill.from_task(task, own), planar_task)
    frame = tm.TaskFrame(**moved.info["frame"])
    planar = moved.policy(planar_task)
    assert type(planar.primitives) is tm.DMP and planar.n_params == 2 * own.primitives.n_basis + 2
    goal = task.rest + torch.rand(5, 3, dtype=F64, generator=g) * 0.4
    one = torch.ones((), dtype=F64)
    y0 = torch.cat([task.rest, task.rest_quat])
    q_goal = task.catch_orientation(-goal / goal.norm(dim=-1, keepdim=True))
    with torch.no_grad():
        r3 = own.rollouts(y0, torch.cat([goal, q_goal], -1), one, n_steps=31, dt=0.04).y
        r2 = planar.rollouts(frame.project(task.rest), frame.project(goal), one, n_steps=31,
                             dt=0.04).y
    assert torch.allclose(r2, frame.project(r3), atol=1e-12, rtol=0)


def test_facing_reward_multiplies_by_the_cup_angle(setup):
    """facing_sigma: the reward is the distance reward times exp(-theta^2 / (2 sigma^2)), theta
    the executed cup axis' angle to the ball's true incoming direction -v/|v| (here from the
    drag-free flight's own velocities, linear in time)."""
    world, arm, task, momp = setup
    facing = tm.SerialCatchingTask(arm, world, facing_sigma=0.1)
    balls = world.throw(6, generator=gen(8))
    r0, info = task.run(momp, 6, balls=balls)
    r1, info1 = facing.run(momp, 6, balls=balls)
    assert torch.equal(info.q, info1.q)
    k = int(round(1.0 / task.phase_step))
    t = info.true_time
    times = balls.times
    j = (times <= t[:, None]).sum(-1) - 1
    rows = torch.arange(6)
    frac = ((t - times[rows, j]) / (times[rows, j + 1] - times[rows, j]))[:, None]
    v = balls.vel[rows, j] * (1 - frac) + balls.vel[rows, j + 1] * frac
    cup = arm.pose(info.q[:, k])[:, :3, 2]
    theta = torch.acos((cup * -v / v.norm(dim=-1, keepdim=True)).sum(-1).clamp(-1, 1))
    torch.testing.assert_close(task.facing_error(balls, t, info.q[:, k]), theta, atol=2e-3,
                               rtol=0)
    want = r0 * torch.exp(-0.5 * (task.facing_error(balls, t, info.q[:, k]) / 0.1) ** 2)
    torch.testing.assert_close(r1, want, atol=1e-12, rtol=0)
    assert bool((r1 < r0)[r0 > 0].all())
    with pytest.raises(ValueError, match="facing_sigma"):
        tm.SerialCatchingTask(arm, world, facing_sigma=-1.0)


def test_cartesian_rollout_orientation_offset_also_turns_a_switched_goal():
    t = torch.linspace(0, 1, 101, dtype=F64)
    s = (10 * t**3 - 15 * t**4 + 6 * t**5)[:, None]
    q = Q.exp(0.5 * s * torch.tensor([0.3, 0.2, 0.1], dtype=F64))
    dmp = tm.CartesianDMP(10).double().imitate((s * torch.ones(3, dtype=F64), q), dt=0.01)
    g = _pose(torch.ones(3, dtype=F64), Q.exp(torch.tensor([0.1, 0.2, 0.3], dtype=F64)))
    g2 = _pose(torch.full((3,), 0.5, dtype=F64), Q.exp(torch.tensor([-0.2, 0.1, 0.4],
                                                                     dtype=F64)))
    d = torch.tensor([0.2, -0.1, 0.05], dtype=F64)
    for goal, kw in ((g, {}), (g2, {"new_goal": g2, "switch_time": 0.3})):
        end = dmp.rollout(goal=g, n_steps=601, orientation_offset=d, **kw).q[-1].detach()
        err = Q.rotation_error(Q.multiply(Q.exp(0.5 * d), goal[3:]), end)
        assert float(err.norm()) < 1e-9
    with pytest.raises(ValueError, match="orientation_offset"):
        dmp.rollout(goal=g, orientation_offset=torch.zeros(2, dtype=F64))
