"""Coupling terms: the RK4 integrator against the exact rollout, obstacle repulsion."""

from __future__ import annotations

import math

import pytest
import torch

import torchmi as tm
from torchmi.dmp.coupling import distance_gradient

F64 = torch.float64


@pytest.fixture(scope="module")
def reach():
    t = torch.linspace(0, 1, 201, dtype=F64)
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    demo = torch.stack([s, 0.2 * torch.sin(math.pi * s)], -1)
    return tm.DMP(2, 20, formulation="hoffmann").double().imitate(demo, dt=0.005)


def test_zero_coupling_equals_the_exact_rollout(reach):
    goals = torch.tensor([[1.0, 0.0], [0.5, 1.0], [-1.0, 0.3]], dtype=F64)
    exact = reach.rollout(goal=goals, tau=torch.tensor([1.0, 0.7, 1.3], dtype=F64),
                          n_steps=300)
    stepped = reach.rollout(goal=goals, tau=torch.tensor([1.0, 0.7, 1.3], dtype=F64),
                            n_steps=300, coupling=lambda t, y, yd: torch.zeros_like(y))
    assert (stepped.y - exact.y).abs().max() < 1e-6
    assert (stepped.yd - exact.yd).abs().max() < 1e-5
    assert (stepped.ydd - exact.ydd).abs().max() < 1e-3 * exact.ydd.abs().max()


def test_constant_coupling_adds_its_analytic_response(reach):
    """A constant acceleration c shifts the attractor by c tau^2 / (alpha beta)."""
    c = torch.tensor([0.5, -0.25], dtype=F64)
    free = reach.rollout(n_steps=600)
    pushed = reach.rollout(n_steps=600, coupling=lambda t, y, yd: c.expand_as(y))
    shift = c / (reach.alpha_z * reach.beta_z)
    assert torch.allclose(pushed.y[-1] - free.y[-1], shift, atol=1e-6)


@pytest.mark.parametrize("kind", ["potential", "steering"])
def test_obstacle_avoidance_keeps_the_path_off_the_obstacle(reach, kind):
    circle = tm.Circle(torch.tensor([0.5, 0.15], dtype=F64), 0.08)  # the demo peaks at z = 0.2
    free = reach.rollout(n_steps=300)
    assert float(circle.sdf(free.y.detach()).min()) < 0  # the plain movement runs through it
    avoid = tm.ObstacleAvoidance([circle], kind=kind)
    traj = reach.rollout(n_steps=300, coupling=avoid)
    assert float(circle.sdf(traj.y.detach()).min()) > 0
    assert (traj.y[-1] - reach.demo_goal).abs().max() < 2e-2  # still reaches the goal


def test_box_distance_gradient_matches_autograd():
    box = tm.Box(torch.tensor([0.0, 0.0], dtype=F64), torch.tensor([1.0, 0.5], dtype=F64))
    p = torch.tensor([[1.3, 0.9], [0.5, -0.2], [0.9, 0.3], [0.2, 0.25]], dtype=F64,
                     requires_grad=True)
    d, grad = distance_gradient(box, p)
    auto = torch.autograd.grad(d.sum(), p)[0]
    assert torch.allclose(grad[:, 0], auto, atol=1e-12)


def test_repulsion_is_differentiable_in_the_obstacle(reach):
    centre = torch.tensor([0.5, 0.12], dtype=F64, requires_grad=True)
    circle = tm.Circle(centre, 0.08)
    circle.center = centre[None]  # keep the graph to the parameter
    traj = reach.rollout(n_steps=100, coupling=tm.ObstacleAvoidance([circle]))
    traj.y[:, 1].max().backward()
    assert torch.isfinite(centre.grad).all() and centre.grad.abs().sum() > 0


def test_bad_coupling_arguments(reach):
    with pytest.raises(TypeError, match="coupling"):
        reach.rollout(coupling=3.0)
    with pytest.raises(ValueError, match="kind"):
        tm.ObstacleAvoidance([], kind="magnetic")
    with pytest.raises(TypeError, match="obstacles"):
        tm.ObstacleAvoidance(["not an obstacle"])


def test_arm_obstacle_avoidance_is_minus_the_gradient_of_the_link_potential():
    """C(y) = -grad U(y), U = sum over links of gain/2 (1/d - 1/d0)^2, by central differences
    of U written out here (IK, joint positions, segment distances)."""
    arm = tm.default_arm().double()
    circle = tm.Circle(torch.tensor([0.6, 0.9], dtype=F64), 0.1)
    gain, d0 = 0.01, 0.3
    avoid = tm.ArmObstacleAvoidance(arm, [circle], gain=gain, distance=d0, max_accel=1e9)

    def potential(y):
        joints = arm.joint_positions(arm.ik(y))
        d = circle.segment_distance(joints[..., :-1, :], joints[..., 1:, :])
        return torch.where(d < d0, 0.5 * gain * (1 / d - 1 / d0) ** 2, 0.0).sum((-1, -2))

    y = torch.tensor([[-0.5, 0.94], [-0.25, 1.31], [-0.25, 0.39]], dtype=F64)
    d = arm.joint_positions(arm.ik(y))
    dist = circle.segment_distance(d[..., :-1, :], d[..., 1:, :])
    assert bool((dist > 0).all()) and bool((dist.amin((-1, -2)) < d0).all())  # near, not touching
    h = 1e-6
    fd = torch.stack([(potential(y + h * e) - potential(y - h * e)) / (2 * h)
                      for e in torch.eye(2, dtype=F64)], -1)
    got = avoid(torch.zeros(()), y, torch.zeros_like(y))
    assert torch.allclose(got, -fd, rtol=1e-5, atol=1e-8)
    assert got.abs().max() > 0
    capped = tm.ArmObstacleAvoidance(arm, [circle], gain=gain, distance=d0, max_accel=0.01)
    norm = capped(torch.zeros(()), y, torch.zeros_like(y)).norm(dim=-1)
    assert norm.max() <= 0.01 * (1 + 1e-12)  # the cap, to float64 rounding
