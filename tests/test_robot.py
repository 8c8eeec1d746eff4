"""torchmi.robot: kinematics, IK, obstacles, collision, path length, the Fig. 5.14 example."""

from __future__ import annotations

import json
import math

import pytest
import torch

import torchmi as tm
from torchmi.errors import NonFiniteError, ShapeError, UnreachableError
from torchmi.robot.collision import links_collide
from torchmi.robot.examples import example_paths, restricted_workspace

F64 = torch.float64


def arm64(lengths, **kwargs) -> tm.PlanarArm:
    """A float64 arm (lengths given as float64, so they are not rounded to float32 first)."""
    return tm.PlanarArm(torch.tensor(lengths, dtype=F64), **kwargs)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def uniform(shape, low, high, seed=0):
    return low + (high - low) * torch.rand(shape, generator=gen(seed), dtype=F64)


def annulus_targets(arm: tm.PlanarArm, n: int, seed: int = 0, shrink: float = 1e-3):
    r_min, r_max = arm.reach
    r = uniform((n,), r_min + shrink, r_max - shrink, seed)
    a = uniform((n,), -math.pi, math.pi, seed + 1)
    return arm.base + torch.stack((r * torch.cos(a), r * torch.sin(a)), dim=-1)


def central_jacobian(f, q, h=1e-6):
    cols = []
    for j in range(q.shape[-1]):
        e = torch.zeros_like(q)
        e[..., j] = h
        cols.append((f(q + e) - f(q - e)) / (2 * h))
    return torch.stack(cols, dim=-1)


# ------------------------------------------------------------------------------- forward kinematics
@pytest.mark.parametrize("lengths", [(1.0, 0.8), (0.3, 1.7), (2.0, 2.0)])
def test_fk_matches_seed_closed_form_and_pytorch_kinematics(lengths):
    arm = arm64(lengths)
    q = uniform((100_000, 2), -math.pi, math.pi)
    p = arm.fk(q)
    l1, l2 = lengths
    x = l1 * torch.cos(q[:, 0]) + l2 * torch.cos(q[:, 0] + q[:, 1])      # eq. 5.9
    z = l1 * torch.sin(q[:, 0]) + l2 * torch.sin(q[:, 0] + q[:, 1])      # eq. 5.10
    torch.testing.assert_close(p, torch.stack((x, z), -1), atol=1e-12, rtol=0)
    world = arm.chain.forward_kinematics(q).get_matrix()[:, :3, 3]
    torch.testing.assert_close(world[:, [0, 2]], p, atol=1e-6, rtol=0)
    assert float(world[:, 1].abs().max()) == 0.0      # the arm lives in the y = 0 plane


def test_n_link_fk_jacobian_and_joint_positions_match_chain_with_base():
    arm = arm64((0.7, 0.5, 0.4, 0.2), base=(0.3, -0.2))
    q = uniform((2_000, 4), -math.pi, math.pi, seed=3)
    pos = arm.joint_positions(q)
    assert pos.shape == (2_000, 5, 2)
    torch.testing.assert_close(pos[:, 0], arm.base.expand(2_000, 2))
    torch.testing.assert_close(pos[:, -1], arm.fk(q))
    seg = torch.linalg.vector_norm(torch.diff(pos, dim=-2), dim=-1)
    torch.testing.assert_close(seg, arm.link_lengths.expand(2_000, 4))
    frames = arm.chain.forward_kinematics(q, end_only=False)
    names = ["link_1", "link_2", "link_3", "link_4", "end_effector"]
    chain_pos = torch.stack([frames[n].get_matrix()[:, :3, 3] for n in names], dim=1)
    torch.testing.assert_close(chain_pos[..., [0, 2]], pos, atol=1e-6, rtol=0)
    jac_chain = arm.chain.jacobian(q)[:, [0, 2], :]
    torch.testing.assert_close(arm.jacobian(q), jac_chain, atol=1e-6, rtol=0)


def test_jacobian_equals_finite_differences_and_gradients_reach_q():
    arm = arm64((1.0, 0.6, 0.3))
    q = uniform((50, 3), -3.0, 3.0, seed=4)
    torch.testing.assert_close(arm.jacobian(q), central_jacobian(arm.fk, q), atol=1e-8, rtol=0)
    q.requires_grad_(True)
    arm.joint_positions(q)[..., 1, 1].sum().backward()
    assert q.grad is not None and bool(q.grad[:, 0].abs().gt(0).any())
    torch.testing.assert_close(q.grad[:, 1:], torch.zeros_like(q.grad[:, 1:]))


def test_learned_link_lengths_gradient_matches_finite_differences():
    arm = arm64((1.0, 0.8, 0.5), learn_lengths=True)
    assert isinstance(arm.link_lengths, torch.nn.Parameter)
    q = uniform((20, 3), -math.pi, math.pi, seed=5)
    loss = (arm.fk(q) ** 2).sum() + arm.joint_positions(q)[..., 1, 0].sum()
    loss.backward()
    grad = arm.link_lengths.grad.clone()

    def f(l):
        a = tm.PlanarArm(l)
        return (a.fk(q) ** 2).sum() + a.joint_positions(q)[..., 1, 0].sum()

    fd = central_jacobian(f, arm.link_lengths.detach().clone())
    torch.testing.assert_close(grad, fd, atol=1e-6, rtol=0)
    assert tm.PlanarArm((1.0, 0.8)).link_lengths.requires_grad is False


class _FK(torch.nn.Module):
    """``arm.fk`` as a module forward, so functional_call can feed lengths/base as inputs."""

    def __init__(self, arm: tm.PlanarArm) -> None:
        super().__init__()
        self.arm = arm

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.arm.fk(q)


@pytest.mark.parametrize("n", [1, 2, 4])
def test_fk_gradcheck_and_double_backward_in_q_lengths_and_base(n):
    wrapper = _FK(arm64(tuple(0.3 + 0.2 * i for i in range(n)), base=(0.3, -0.2),
                        learn_lengths=True))
    # (3, 2, n) from a permuted tensor: batched and non-contiguous
    q = uniform((n, 3, 2), -math.pi, math.pi, seed=6).permute(1, 2, 0).requires_grad_(True)
    lengths = wrapper.arm.link_lengths.detach().clone().requires_grad_(True)
    base = wrapper.arm.base.clone().requires_grad_(True)

    def fk(q, lengths, base):
        return torch.func.functional_call(wrapper, {"arm.link_lengths": lengths,
                                                    "arm.base": base}, (q,))

    assert torch.autograd.gradcheck(fk, (q, lengths, base))
    assert torch.autograd.gradgradcheck(fk, (q, lengths, base))
    # the double-backward Hessian w.r.t. q matches the closed form's: d2 x / dq_j dq_k =
    # -sum_{i >= max(j, k)} l_i cos(phi_i)
    q1 = q.detach()[0, 0]
    hess = torch.autograd.functional.hessian(lambda x: wrapper.arm.fk(x)[0], q1)
    phi = torch.cumsum(q1, 0)
    tail = torch.flip(torch.cumsum(torch.flip(lengths.detach() * torch.cos(phi), [0]), 0), [0])
    idx = torch.arange(n)
    torch.testing.assert_close(hess, -tail[torch.maximum(idx[:, None], idx[None, :])])


# ------------------------------------------------------------------------------ inverse kinematics
@pytest.mark.parametrize("lengths", [(1.0, 0.8), (0.5, 1.2)])
@pytest.mark.parametrize("elbow", ["down", "up"])
def test_two_link_ik_round_trip_both_branches(lengths, elbow):
    arm = arm64(lengths, base=(0.2, 0.1))
    p = annulus_targets(arm, 20_000)
    q = arm.ik(p, elbow=elbow)
    torch.testing.assert_close(arm.fk(q), p, atol=1e-6, rtol=0)
    assert bool((q[:, 1] >= 0).all()) if elbow == "down" else bool((q[:, 1] <= 0).all())
    # theta1 follows eq. 5.15 with the corrected eq. 5.14
    d = p - arm.base
    l1, l2 = lengths
    c = ((d ** 2).sum(-1) - l1 ** 2 - l2 ** 2) / (2 * l1 * l2)
    sign = 1.0 if elbow == "down" else -1.0
    theta2 = torch.atan2(sign * torch.sqrt(1 - c ** 2), c)
    torch.testing.assert_close(q[:, 1], theta2, atol=1e-6, rtol=0)


def test_two_link_ik_boundary_targets_and_gradient_wrt_target():
    arm = arm64((1.0, 0.8))
    edge = torch.tensor([[1.8, 0.0], [0.0, 0.2], [-1.8 / math.sqrt(2), 1.8 / math.sqrt(2)]],
                        dtype=F64)
    torch.testing.assert_close(arm.fk(arm.ik(edge)), edge, atol=1e-6, rtol=0)
    p = torch.tensor([[1.1, 0.4], [-0.3, -0.9]], dtype=F64, requires_grad=True)
    q = arm.ik(p)
    # d q / d p = J^-1 for the analytic solution
    for i in range(2):
        for k in range(2):
            (g,) = torch.autograd.grad(q[i, k], p, retain_graph=True)
            inv = torch.linalg.inv(arm.jacobian(q[i].detach()))
            torch.testing.assert_close(g[i], inv[k], atol=1e-8, rtol=0)


def test_unreachable_targets_raise_with_distance_and_mask_agrees():
    arm = tm.PlanarArm((1.0, 0.8))
    with pytest.raises(UnreachableError, match=r"0\.5 m beyond the reach 1\.8"):
        arm.ik(torch.tensor([[0.0, 2.3], [1.0, 0.0]]))
    with pytest.raises(UnreachableError, match=r"0\.15 m inside the inner radius 0\.2"):
        arm.ik(torch.tensor([0.05, 0.0]))
    assert issubclass(UnreachableError, ValueError)
    p = uniform((5_000, 2), -2.2, 2.2, seed=6).float()
    r = torch.linalg.vector_norm(p, dim=-1)
    mask = arm.reachable(p)
    assert mask.shape == (5_000,)
    assert torch.equal(mask, (r >= 0.2) & (r <= 1.8))
    torch.testing.assert_close(arm.fk(arm.ik(p[mask])), p[mask], atol=1e-5, rtol=0)
    with pytest.raises(UnreachableError):
        tm.PlanarArm((1.0, 0.7, 0.5)).ik(torch.tensor([3.0, 0.0]))


@pytest.mark.parametrize("elbow", ["down", "up"])
def test_dls_ik_for_more_links(elbow):
    arm = arm64((0.8, 0.6, 0.4))
    p = annulus_targets(arm, 2_000, seed=7, shrink=0.02)
    q = arm.ik(p, elbow=elbow)
    assert q.shape == (2_000, 3) and not q.requires_grad
    torch.testing.assert_close(arm.fk(q), p, atol=1e-6, rtol=0)


def test_joint_limits_respected_or_reported():
    lim = [[-1.0, 1.0], [0.0, 2.5]]
    arm = arm64((1.0, 0.8), joint_limits=lim)
    p = annulus_targets(arm, 4_000, seed=8)
    ok = arm.reachable(p)
    assert 0 < int(ok.sum()) < 4_000
    q = arm.ik(p[ok], elbow="down")
    torch.testing.assert_close(arm.fk(q), p[ok], atol=1e-6, rtol=0)
    limits = torch.tensor(lim, dtype=F64)
    assert bool(((q >= limits[:, 0] - 1e-9) & (q <= limits[:, 1] + 1e-9)).all())
    with pytest.raises(UnreachableError, match="outside the joint limits"):
        arm.ik(p[~ok])
    # a target reachable only by the other branch: reported for "up", fine for "down"
    target = arm.fk(torch.tensor([0.2, 1.0], dtype=F64))
    assert bool(arm.reachable(target, elbow="down")) and not bool(arm.reachable(target, "up"))
    with pytest.raises(UnreachableError, match="joint 2"):
        arm.ik(target, elbow="up")
    arm3 = tm.PlanarArm((0.8, 0.6, 0.4), joint_limits=[[-2.0, 2.0], [0.0, 1.5], [0.0, 1.5]])
    arm3 = arm3.to(F64)
    q3 = arm3.ik(arm3.fk(torch.tensor([[0.3, 0.7, 0.4], [-1.0, 0.2, 1.2]], dtype=F64)))
    lim3 = arm3.joint_limits
    assert bool(((q3 >= lim3[:, 0]) & (q3 <= lim3[:, 1])).all())
    with pytest.raises(UnreachableError, match="within the joint limits"):
        arm3.ik(torch.tensor([-0.5, -0.5], dtype=F64))


# ----------------------------------------------------------------------------------------- follow
@pytest.mark.parametrize("lengths", [(1.0, 0.8), (0.8, 0.6, 0.4)])
def test_follow_is_continuous_across_the_branch_cut(lengths):
    arm = arm64(lengths)
    s = torch.linspace(0, 1, 400, dtype=F64)
    # two trajectories circling the base through angle pi (atan2's cut) and back
    angle = torch.stack((0.5 + 2.5 * s, -2.5 - 2.0 * s))
    radius = torch.stack((1.0 + 0.3 * torch.sin(6 * s), 1.3 - 0.4 * s))
    traj = torch.stack((radius * torch.cos(angle), radius * torch.sin(angle)), dim=-1)
    q = arm.follow(traj)
    assert q.shape == (2, 400, len(lengths))
    torch.testing.assert_close(arm.fk(q), traj, atol=1e-6, rtol=0)
    assert float(torch.diff(q, dim=-2).abs().max()) < 0.1          # no 2 pi jumps, no flips
    if len(lengths) == 2:
        assert bool((q[..., 1] >= 0).all())
        up = arm.follow(traj, elbow="up")
        assert bool((up[..., 1] <= 0).all())


def test_follow_starts_near_q0_and_fits_limits():
    arm = arm64((1.0, 0.8))
    traj = example_paths(50, dtype=F64)
    q0 = arm.ik(traj[:, 0]) + torch.tensor([2 * math.pi, -2 * math.pi], dtype=F64)
    q = arm.follow(traj, q0=q0)
    torch.testing.assert_close(q[:, 0], q0)
    limited = arm64((1.0, 0.8), joint_limits=[[2.0, 8.0], [-3.0, 3.0]])
    ql = limited.follow(traj)
    assert bool((ql[..., 0] >= 2.0).all())
    torch.testing.assert_close(limited.fk(ql), traj, atol=1e-6, rtol=0)
    tight = tm.PlanarArm((1.0, 0.8), joint_limits=[[-0.2, 0.2], [-3.0, 3.0]])
    with pytest.raises(UnreachableError, match="joint 1 leaves its limits"):
        tight.follow(traj.float())


# --------------------------------------------------------------------------------------- obstacles
def dense_min_sdf(obstacle, a, b, n=4_001):
    t = torch.linspace(0, 1, n, dtype=F64)[:, None, None]
    return obstacle.sdf(a + t * (b - a)).amin(0)


def test_segment_distance_matches_dense_sampling():
    a = uniform((300, 2), -2, 2, seed=9)
    b = uniform((300, 2), -2, 2, seed=10)
    circles = tm.Circle(uniform((4, 2), -1, 1, seed=11), uniform((4,), 0.2, 0.8, seed=12))
    boxes = tm.Box(torch.tensor([[-0.5, -0.3], [0.2, 0.4], [-1.5, -1.0]], dtype=F64),
                   torch.tensor([[0.5, 0.3], [1.2, 0.6], [-1.0, 1.0]], dtype=F64))
    for obs in (circles, boxes):
        exact = obs.segment_distance(a[:, None], b[:, None])[:, 0]
        torch.testing.assert_close(exact, dense_min_sdf(obs, a, b), atol=1.5e-3, rtol=0)
        assert bool((exact <= dense_min_sdf(obs, a, b) + 1e-12).all())
        assert bool((exact < 0).any() and (exact > 0).any())


def test_sdf_hand_values():
    box = tm.Box((0.0, 0.0), (2.0, 1.0))
    pts = torch.tensor([[1.0, 0.5], [1.0, 0.9], [3.0, 0.5], [3.0, 2.0], [2.0, 1.0]])
    torch.testing.assert_close(box.sdf(pts)[:, 0],
                               torch.tensor([-0.5, -0.1, 1.0, math.sqrt(2.0), 0.0]))
    circ = tm.Circle([[0.0, 0.0], [2.0, 0.0]], [1.0, 0.5])
    torch.testing.assert_close(circ.sdf(torch.tensor([1.0, 0.0])), torch.tensor([0.0, 0.5]))
    assert len(circ) == 2 and len(box) == 1


def one_link_arm():
    return arm64((2.0,))             # q = 0: the segment (0, 0)-(2, 0)


def test_collision_segment_crossing_tangent_and_clear_circle():
    arm = one_link_arm()
    q = torch.zeros(1, 1, dtype=F64)
    assert bool(tm.collides(arm, q, tm.Circle((1.0, 0.5), 0.6)))        # crosses
    assert bool(tm.collides(arm, q, tm.Circle((1.0, 0.5), 0.5)))        # tangent: touching
    assert not bool(tm.collides(arm, q, tm.Circle((1.0, 0.5), 0.49)))   # 1 cm gap
    assert bool(tm.collides(arm, q, tm.Circle((1.0, 0.5), 0.49), link_radius=0.02))
    assert not bool(tm.collides(arm, q, tm.Circle((2.5, 0.0), 0.49)))   # beyond the tip
    torch.testing.assert_close(tm.clearance(arm, q, tm.Circle((2.5, 0.3), 0.1))[0, 0, 0],
                               torch.tensor(math.hypot(0.5, 0.3) - 0.1, dtype=F64))


def test_collision_inside_and_beside_a_box():
    arm = arm64((0.5, 0.3))
    q = torch.tensor([[0.3, 0.2]], dtype=F64)
    assert bool(tm.collides(arm, q, tm.Box((-1.0, -1.0), (1.0, 1.0))))      # arm inside
    gap = tm.clearance(arm, q, tm.Box((-1.0, -1.0), (1.0, 1.0)))
    assert bool((gap < 0).all())
    beside = tm.Box((1.0, -1.0), (2.0, 1.0))
    assert not bool(tm.collides(arm, q, beside))
    assert bool(tm.collides(arm, torch.tensor([[0.0, 0.0]], dtype=F64), tm.Box((0.79, -1), (2, 1))))
    # a corner 1 cm from the link: only the capsule reaches it
    corner = tm.Box((0.6, 0.01), (1.0, 0.5))
    flat = torch.zeros(1, 2, dtype=F64)
    assert not bool(tm.collides(arm, flat, corner))
    assert bool(tm.collides(arm, flat, corner, link_radius=0.011))


def test_trajectory_threading_between_two_obstacles():
    arm = arm64((1.0, 0.8))
    s = torch.linspace(0, 1, 100, dtype=F64)[:, None]
    traj = torch.cat((1.5 + 0 * s, -0.5 + s), dim=-1)        # x = 1.5, z from -0.5 to 0.5
    scene = [tm.Circle((1.75, 0.0), 0.2), tm.Box((0.55, 0.6), (1.0, 0.9))]
    q = arm.follow(traj, elbow="down")
    assert not bool(tm.collides(arm, q, scene))
    gap = float(tm.clearance(arm, q, scene).min())
    assert 0 < gap < 0.06
    assert bool(tm.collides(arm, q, scene, link_radius=gap + 1e-3))
    assert bool(tm.collides(arm, arm.follow(traj, elbow="up"), scene))   # elbow up hits the box


def test_obstacle_hit_only_by_the_first_link_and_batching():
    arm = arm64((1.0, 0.8))
    q = torch.tensor([[[0.0, math.pi / 2]]], dtype=F64)     # link 1 along x, link 2 straight up
    obstacle = tm.Circle((0.5, 0.05), 0.1)
    gap = tm.clearance(arm, q, obstacle)
    assert gap.shape == (1, 1, 2, 1)
    assert float(gap[0, 0, 0, 0]) < 0 < float(gap[0, 0, 1, 0])
    assert bool(tm.collides(arm, q, obstacle))
    # batched: (3 trajectories, 4 steps), only trajectory 1 meets the obstacle, at its last step
    qs = torch.zeros(3, 4, 2, dtype=F64)
    qs[:, :, 0] = torch.tensor([[1.0], [0.5], [2.0]], dtype=F64)
    qs[1, -1] = q[0, 0]
    hit = tm.collides(arm, qs, [obstacle, tm.Box((5.0, 5.0), (6.0, 6.0))])
    assert hit.shape == (3,) and hit.tolist() == [False, True, False]
    assert tm.collides(arm, qs, []).tolist() == [False, False, False]


def test_collision_penalty_is_differentiable_and_pushes_out():
    arm = arm64((1.0, 0.8))
    scene = [tm.Circle((1.2, 0.1), 0.15), tm.Box((0.3, -0.3), (0.6, -0.05))]
    q = torch.tensor([[0.0, 0.0], [-0.2, 0.1]], dtype=F64, requires_grad=True)
    pen = tm.collision_penalty(arm, q[None], scene, margin=0.05)
    assert pen.shape == (1,) and float(pen.detach()) > 0
    pen.sum().backward()
    with torch.no_grad():
        q2 = q - 0.05 * q.grad
    assert float(tm.collision_penalty(arm, q2[None], scene, margin=0.05)) < float(pen.detach())
    free = torch.tensor([[[1.5, 0.3]]], dtype=F64)
    assert float(tm.collision_penalty(arm, free, scene)) == 0.0
    torch.autograd.gradcheck(lambda x: tm.collision_penalty(arm, x, scene), (q.detach()[None]
                                                                            .requires_grad_(),))


def test_path_length():
    s = torch.linspace(0, 1, 1001, dtype=F64)[:, None]
    line = torch.tensor([1.0, 2.0], dtype=F64) + s * torch.tensor([3.0, 4.0], dtype=F64)
    torch.testing.assert_close(tm.path_length(line), torch.tensor(5.0, dtype=F64))
    a = 2 * math.pi * s
    circle = torch.cat((torch.cos(a), torch.sin(a)), -1) * 0.5
    torch.testing.assert_close(tm.path_length(circle), torch.tensor(math.pi, dtype=F64),
                               atol=1e-5, rtol=0)
    assert tm.path_length(torch.stack((line, circle))).shape == (2,)


# ----------------------------------------------------------------------------- the seed's example
def test_restricted_workspace_example_chooses_shortest_collision_free(capsys):
    res = restricted_workspace()
    out = capsys.readouterr().out
    assert res.names == ("linear", "parabolic", "sine-like")
    assert res.collides.tolist() == [True, False, False]
    assert res.chosen == 1 and "chosen: parabolic" in out
    assert bool((res.lengths[0] < res.lengths[1]) & (res.lengths[1] < res.lengths[2]))
    torch.testing.assert_close(res.lengths[0], torch.tensor(1.2), atol=1e-6, rtol=0)
    # without the obstacle the linear path is chosen; with every path blocked, none
    far = tm.Circle((-1.0, -1.0), 0.1)
    assert restricted_workspace(obstacles=far, verbose=False).chosen == 0
    wall = tm.Box((1.0, -0.05), (1.7, 0.05))
    assert restricted_workspace(obstacles=wall, verbose=False).chosen is None
    # user paths (e.g. DMP rollouts), any number of them
    paths = example_paths(80, dtype=F64).flip(0)
    res2 = restricted_workspace(paths, names=["s", "p", "l"], verbose=False)
    assert res2.chosen == 1 and res2.q.shape == (3, 80, 2)


# -------------------------------------------------------------------------- serial arms from URDF
URDF3 = """<robot name="three">
  <link name="base"/><link name="a"/><link name="b"/><link name="c"/><link name="tool"/>
  <joint name="yaw" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.5"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <joint name="shoulder" type="revolute"><parent link="a"/><child link="b"/>
    <origin xyz="0 0 0"/><axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <joint name="elbow" type="revolute"><parent link="b"/><child link="c"/>
    <origin xyz="0.4 0 0"/><axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <joint name="tip" type="fixed"><parent link="c"/><child link="tool"/><origin xyz="0.3 0 0"/>
  </joint>
</robot>"""


def hand_fk(q):
    q1, q2, q3 = q.unbind(-1)
    r = 0.4 * torch.cos(q2) + 0.3 * torch.cos(q2 + q3)
    h = -(0.4 * torch.sin(q2) + 0.3 * torch.sin(q2 + q3))     # rotation about +y lowers +x
    return torch.stack((r * torch.cos(q1), r * torch.sin(q1), 0.5 + h), dim=-1)


def test_serial_arm_from_urdf_matches_hand_fk(tmp_path):
    arm = tm.SerialArm.from_urdf(URDF3, "tool")
    q = uniform((4, 25, 3), -3.0, 3.0, seed=13)
    p = arm.fk(q)
    assert p.shape == (4, 25, 3) and p.dtype == F64
    torch.testing.assert_close(p, hand_fk(q), atol=1e-6, rtol=0)
    torch.testing.assert_close(arm.jacobian(q), central_jacobian(hand_fk, q), atol=1e-6, rtol=0)
    pos = arm.joint_positions(q)
    assert pos.shape == (4, 25, 5, 3)
    torch.testing.assert_close(pos[..., -1, :], p)
    torch.testing.assert_close(pos[..., 1, :], torch.tensor([0.0, 0.0, 0.5], dtype=F64)
                               .expand(4, 25, 3))
    path = tmp_path / "three.urdf"
    path.write_text(URDF3)
    arm2 = tm.SerialArm.from_urdf(path, "tool")
    torch.testing.assert_close(arm2.fk(q.float()), hand_fk(q).float(), atol=1e-5, rtol=0)
    qg = q.clone().requires_grad_(True)
    arm.fk(qg).sum().backward()
    assert qg.grad is not None and bool(qg.grad.abs().gt(0).any())
    with pytest.raises(ValueError, match="end_link"):
        tm.SerialArm.from_urdf(URDF3, "nope")
    with pytest.raises(FileNotFoundError, match="urdf_or_path"):
        tm.SerialArm.from_urdf(tmp_path / "missing.urdf", "tool")
    with pytest.raises(ShapeError, match="arm plane"):
        tm.collides(arm, q[0], tm.Circle((0.0, 0.0), 0.1))


def test_planar_arm_chain_as_serial_arm():
    planar = arm64((1.0, 0.8), base=(0.1, 0.2))
    serial = tm.SerialArm.from_urdf(planar.urdf(), "end_effector")
    q = uniform((100, 2), -3.0, 3.0, seed=14)
    torch.testing.assert_close(serial.fk(q)[..., [0, 2]], planar.fk(q), atol=1e-6, rtol=0)
    torch.testing.assert_close(serial.jacobian(q)[..., [0, 2], :], planar.jacobian(q),
                               atol=1e-6, rtol=0)


# ---------------------------------------------------------------------------- save / dtype / input
def test_config_state_dict_round_trip():
    arm = tm.PlanarArm((1.0, 0.8, 0.3), joint_limits=[[-1, 1], [-2, 2], [-2, 2]],
                       base=(0.1, -0.2), learn_lengths=True)
    with torch.no_grad():
        arm.link_lengths.add_(torch.tensor([0.013, -0.021, 0.007]))
    modules = [arm, tm.PlanarArm((0.5,)), tm.Circle([[0.0, 1.0], [1.0, 0.0]], [0.2, 0.3]),
               tm.Box([[0.0, 0.0]], [[1.0, 2.0]]), tm.SerialArm(URDF3, "tool")]
    q3 = uniform((7, 3), -1.0, 1.0, seed=15).float()
    pts = uniform((7, 2), -1.0, 1.0, seed=16).float()
    for m in modules:
        cfg = json.loads(json.dumps(m.config()))
        m2 = type(m)(**cfg)
        m2.load_state_dict(m.state_dict())
        if isinstance(m, tm.Obstacle):
            assert torch.equal(m.sdf(pts), m2.sdf(pts))
        else:
            q = q3[..., : m.n_joints]
            assert torch.equal(m.fk(q), m2.fk(q))
            assert torch.equal(m.jacobian(q), m2.jacobian(q))


def test_dtype_follows_input_and_module():
    arm = tm.PlanarArm((1.0, 0.8))
    assert arm.fk(torch.zeros(2)).dtype == torch.get_default_dtype()
    assert arm.fk(torch.zeros(2, dtype=F64)).dtype == F64
    assert arm.to(F64).chain.dtype == F64
    assert arm.ik(torch.tensor([1.0, 0.5], dtype=F64)).dtype == F64
    assert tm.Circle((0.0, 0.0), 1.0).sdf(torch.zeros(3, 2, dtype=F64)).dtype == F64


def test_bad_input_is_named():
    arm = tm.PlanarArm((1.0, 0.8))
    with pytest.raises(ShapeError, match="q: expected last dimension 2"):
        arm.fk(torch.zeros(3))
    with pytest.raises(NonFiniteError, match="q"):
        arm.fk(torch.tensor([0.0, float("nan")]))
    with pytest.raises(NonFiniteError, match="p"):
        arm.ik(torch.tensor([float("inf"), 0.0]))
    with pytest.raises(ValueError, match="elbow"):
        arm.ik(torch.tensor([1.0, 0.0]), elbow="left")
    with pytest.raises(ValueError, match="link_lengths"):
        tm.PlanarArm((1.0, -0.5))
    with pytest.raises(ShapeError, match="joint_limits"):
        tm.PlanarArm((1.0, 0.5), joint_limits=[[0.0, 1.0]])
    with pytest.raises(ValueError, match="radius"):
        tm.Circle((0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="high"):
        tm.Box((0.0, 0.0), (1.0, 0.0))
    with pytest.raises(ShapeError, match="q_traj"):
        tm.collides(arm, torch.zeros(2), tm.Circle((0.0, 0.0), 1.0))
    with pytest.raises(TypeError, match=r"obstacles\[0\]"):
        tm.collides(arm, torch.zeros(1, 2), ["circle"])
    with pytest.raises(ValueError, match="link_radius"):
        tm.collides(arm, torch.zeros(1, 2), tm.Circle((0.0, 0.0), 1.0), link_radius=-1.0)
    with pytest.raises(ShapeError, match="traj"):
        arm.follow(torch.zeros(5, 3))


@pytest.mark.parametrize("link_radius", [0.0, 0.05])
def test_boolean_collides_agrees_with_signed_clearance(link_radius):
    arm = arm64((1.0, 0.8, 0.4))
    q = uniform((400, 6, 3), -math.pi, math.pi, seed=17)
    centres = uniform((3, 2), -1.5, 1.5, seed=18)
    low = uniform((3, 2), -1.5, 1.5, seed=19)
    scenes = [tm.Circle(centres, uniform((3,), 0.02, 0.1, seed=20)),
              tm.Box(low, low + uniform((3, 2), 0.02, 0.2, seed=21))]
    for scene in scenes:
        want = (tm.clearance(arm, q, scene, link_radius) <= 0).flatten(-3).any(-1)
        got = tm.collides(arm, q, scene, link_radius)
        assert torch.equal(got, want) and 0 < int(got.sum()) < 400


@pytest.mark.parametrize("elbow", ["down", "up"])
def test_elbow_points_are_the_joint_positions_of_the_ik(elbow):
    arm = tm.PlanarArm(torch.tensor([1.0, 0.8], dtype=torch.float64), base=(0.1, -0.2))
    g = torch.Generator().manual_seed(0)
    r = 0.2 + 1.6 * torch.rand(500, generator=g, dtype=torch.float64)
    a = 2 * math.pi * torch.rand(500, generator=g, dtype=torch.float64)
    p = arm.base + r[:, None] * torch.stack([a.cos(), a.sin()], -1)
    expected = arm.joint_positions(arm.ik(p, elbow))
    torch.testing.assert_close(arm.elbow_points(p, elbow), expected, rtol=0, atol=1e-12)
    # and the collision test from the points is the one from the angles
    path = p.reshape(50, 10, 2)
    obstacles = [tm.Circle(torch.tensor([[0.6, 0.9], [-0.5, 0.3]]), torch.tensor([0.3, 0.2]))]
    hits = links_collide(arm.elbow_points(path, elbow), obstacles)
    assert torch.equal(hits, tm.collides(arm, arm.ik(path, elbow), obstacles))
    assert bool(hits.any()) and bool((~hits).any())
    with pytest.raises(ValueError, match="elbow_points"):
        tm.PlanarArm((1.0, 0.5, 0.3)).elbow_points(torch.ones(2))
