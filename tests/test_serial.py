"""torchmi.robot for 3-D URDF arms: the shipped iiwa's FK/Jacobians against MuJoCo and finite
differences, batched DLS IK with limits and null-space posture, capsule collision in 3-D."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import torchmi as tm
from torchmi.errors import NonFiniteError, ShapeError, UnreachableError

F64 = torch.float64


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def iiwa() -> tm.SerialArm:
    return tm.SerialArm.iiwa()


def random_q(arm: tm.SerialArm, shape, seed: int, spread: float = 0.9) -> torch.Tensor:
    """Uniform joint angles over ``spread`` of each joint's range, centred in the range."""
    lo, hi = arm.joint_limits.unbind(-1)
    u = torch.rand((*shape, arm.n_joints), generator=gen(seed), dtype=F64)
    mid, half = (lo + hi) / 2, spread * (hi - lo) / 2
    return mid + half * (2 * u - 1)


def near_home(arm: tm.SerialArm, n: int, seed: int, radius: float = 0.6) -> torch.Tensor:
    u = torch.rand((n, arm.n_joints), generator=gen(seed), dtype=F64)
    return arm.home + radius * (2 * u - 1)


def skew_log(rot: torch.Tensor) -> torch.Tensor:
    """Rotation vector of a small rotation matrix (first order): vee((R - R^T) / 2)."""
    w = (rot - rot.transpose(-1, -2)) / 2
    return torch.stack((w[..., 2, 1], w[..., 0, 2], w[..., 1, 0]), dim=-1)


# --------------------------------------------------------------------------- shipped robot files
def test_shipped_iiwa_files_and_limits(iiwa):
    urdf, mjcf = tm.robot_path("kuka_iiwa.urdf"), tm.robot_path("kuka_iiwa.xml")
    assert "Redistribution and use in source and binary forms" in urdf.read_text()
    assert mjcf.read_text().lstrip().startswith("<mujoco")
    assert "BSD 2-clause" in (urdf.parent / "README.md").read_text()
    with pytest.raises(FileNotFoundError, match="name"):
        tm.robot_path("nope.urdf")
    assert iiwa.n_joints == 7
    torch.testing.assert_close(iiwa.joint_limits[1], torch.tensor([-2.09439510239,
                                                                   2.09439510239], dtype=F64))
    assert iiwa.velocity_limits.tolist() == [10.0] * 7
    assert iiwa.effort_limits.tolist() == [300.0] * 7


# ---------------------------------------------------------------------- FK against MuJoCo and FD
def test_flange_pose_matches_mujoco(iiwa):
    mujoco = pytest.importorskip("mujoco")
    model = mujoco.MjModel.from_xml_path(str(tm.robot_path("kuka_iiwa.xml")))
    data = mujoco.MjData(model)
    body = model.body("lbr_iiwa_link_7").id
    q = random_q(iiwa, (50,), seed=1)
    pose = iiwa.pose(q)
    jac = iiwa.jacobian(q, angular=True)
    jp, jr = np.zeros((3, 7)), np.zeros((3, 7))
    for i in range(q.shape[0]):               # MuJoCo's reference, one configuration at a time
        data.qpos[:] = q[i].numpy()
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacBody(model, data, jp, jr, body)
        torch.testing.assert_close(pose[i, :3, 3], torch.from_numpy(data.xpos[body].copy()),
                                   atol=1e-6, rtol=0)
        torch.testing.assert_close(pose[i, :3, :3], torch.from_numpy(
            data.xmat[body].reshape(3, 3).copy()), atol=1e-6, rtol=0)
        torch.testing.assert_close(jac[i], torch.from_numpy(np.concatenate((jp, jr))),
                                   atol=1e-6, rtol=0)


def test_closed_form_kinematics_match_pytorch_kinematics():
    """The closed-form chain (URDF numbers in float64) against pytorch-kinematics' own FK,
    Jacobian and frames (its joint origins rounded to float32: ~1e-7 m), on the iiwa and on a
    URDF with fixed joints between and after the moving ones."""
    from test_serial_dynamics import FIXED_URDF

    for arm, seed in ((tm.SerialArm.iiwa(), 11), (tm.SerialArm(FIXED_URDF, "tool"), 12)):
        q = random_q(arm, (30,), seed=seed)
        chain = arm.chain.to(dtype=F64)
        torch.testing.assert_close(arm.pose(q), chain.forward_kinematics(q).get_matrix(),
                                   atol=1e-6, rtol=0)
        torch.testing.assert_close(arm.jacobian(q, angular=True), chain.jacobian(q), atol=1e-6,
                                   rtol=0)
        frames = chain.forward_kinematics(q, end_only=False)
        ref = torch.stack([frames[n].get_matrix()[:, :3, 3] for n in arm.frame_names], -2)
        torch.testing.assert_close(arm.joint_positions(q), ref, atol=1e-6, rtol=0)


def test_jacobian_is_the_derivative_of_the_pose(iiwa):
    q = random_q(iiwa, (4, 6), seed=2)
    h = 1e-6
    jac = iiwa.jacobian(q, angular=True)
    assert jac.shape == (4, 6, 6, 7)
    torch.testing.assert_close(iiwa.jacobian(q), jac[..., :3, :])
    pose = iiwa.pose(q)
    for j in range(7):
        e = torch.zeros(7, dtype=F64)
        e[j] = h
        plus, minus = iiwa.pose(q + e), iiwa.pose(q - e)
        dp = (plus[..., :3, 3] - minus[..., :3, 3]) / (2 * h)
        torch.testing.assert_close(jac[..., :3, j], dp, atol=1e-7, rtol=0)
        # omega: R_dot R^T = [omega]x
        rdot = (plus[..., :3, :3] - minus[..., :3, :3]) / (2 * h)
        omega = skew_log(rdot @ pose[..., :3, :3].transpose(-1, -2))
        torch.testing.assert_close(jac[..., 3:, j], omega, atol=1e-7, rtol=0)
    assert iiwa.fk(q).shape == (4, 6, 3)
    torch.testing.assert_close(iiwa.fk(q), pose[..., :3, 3])
    assert iiwa.joint_positions(q).shape == (4, 6, 8, 3)


def test_gradcheck_fk_and_jacobian(iiwa):
    q = random_q(iiwa, (3,), seed=3).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: iiwa.pose(x), (q,))
    assert torch.autograd.gradcheck(lambda x: iiwa.jacobian(x, angular=True), (q,))


# --------------------------------------------------------------------------------------------- IK
def test_ik_reaches_position_and_axis_targets(iiwa):
    q_true = near_home(iiwa, 200, seed=4)
    pose = iiwa.pose(q_true)
    p, axis = pose[..., :3, 3], pose[..., :3, 2]
    q = iiwa.ik(p, tol=1e-9)
    torch.testing.assert_close(iiwa.fk(q), p, atol=1e-9, rtol=0)
    q5 = iiwa.ik(p.reshape(10, 20, 3), axis=axis.reshape(10, 20, 3), tol=1e-9)
    assert q5.shape == (10, 20, 7)
    got = iiwa.pose(q5).reshape(200, 4, 4)
    torch.testing.assert_close(got[:, :3, 3], p, atol=1e-9, rtol=0)
    torch.testing.assert_close(got[:, :3, 2], axis, atol=1e-8, rtol=0)
    lo, hi = iiwa.joint_limits.unbind(-1)
    assert bool(((q5 >= lo) & (q5 <= hi)).all())


def test_ik_resolves_redundancy_towards_the_posture(iiwa):
    """At the solution the posture error has no null-space component (the KKT condition of
    min |q - q_rest|^2 s.t. fk(q) = p), and another posture gives another arm shape for the same
    flange position."""
    p = iiwa.fk(near_home(iiwa, 20, seed=5, radius=0.3))
    q = iiwa.ik(p, tol=1e-9)
    jac = iiwa.jacobian(q)
    null = torch.eye(7, dtype=F64) - torch.linalg.pinv(jac) @ jac
    resid = (null @ (iiwa.home - q)[..., None])[..., 0]
    assert float(resid.abs().max()) < 1e-6
    other = iiwa.home + torch.tensor([0.8, 0.0, -0.8, 0.0, 0.5, 0.0, 0.0], dtype=F64)
    q2 = iiwa.ik(p, posture=other, tol=1e-9)
    torch.testing.assert_close(iiwa.fk(q2), p, atol=1e-9, rtol=0)
    assert float((q2 - q).abs().amax(-1).min()) > 0.1
    # ... and is closer to its own posture than the first solution is
    assert bool(((q2 - other).norm(dim=-1) < (q - other).norm(dim=-1)).all())


def test_follow_is_ik_warm_started_sample_after_sample(iiwa):
    """``follow`` (which reuses each sample's final kinematics for the next sample's first
    iteration) equals its definition: :meth:`ik` sample after sample, each from the last."""
    t = torch.linspace(0.0, 1.0, 6, dtype=F64)[:, None]
    q_path = iiwa.home + near_home(iiwa, 12, seed=15, radius=0.4)[:, None] * t - iiwa.home * t
    pose = iiwa.pose(q_path)
    path, axis = pose[..., :3, 3], pose[..., :3, 2]
    q, err = iiwa.follow(path, axis=axis, n_iter=4)
    prev, qs, errs = None, [], []
    for k in range(6):
        qk, ek = iiwa.ik(path[:, k], axis=axis[:, k], q0=prev, n_iter=200 if k == 0 else 4,
                         return_error=True)
        qs.append(qk)
        errs.append(ek)
        prev = qk
    torch.testing.assert_close(q, torch.stack(qs, 1), atol=1e-12, rtol=0)
    torch.testing.assert_close(err, torch.stack(errs, 1), atol=1e-12, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_untracked_ik_equals_the_differentiable_iterations(iiwa, dtype):
    """A solve no gradient tracks runs in preallocated buffers (in-place elimination of both
    damped systems, the axis error from dot products); it equals the plain differentiable
    iterations (batched LU) that a tracked solve runs, to rounding, with and without an axis,
    in ``ik`` and along a ``follow`` path, including the final errors."""
    q_true = near_home(iiwa, 40, seed=21, radius=0.5)
    pose = iiwa.pose(q_true)
    p, axis = pose[..., :3, 3].to(dtype), pose[..., :3, 2].to(dtype)
    tol = 1e-12 if dtype == F64 else 1e-5
    for a in (None, axis):
        # 30 iterations: the posture term is still moving, so neither solve stops early
        fast, e_fast = iiwa.ik(p, axis=a, n_iter=30, return_error=True)
        slow, e_slow = iiwa.ik(p.clone().requires_grad_(True), axis=a, n_iter=30,
                               return_error=True)
        assert slow.requires_grad and not fast.requires_grad
        torch.testing.assert_close(fast, slow.detach(), atol=tol, rtol=0)
        torch.testing.assert_close(e_fast, e_slow, atol=tol, rtol=0)
    t = torch.linspace(0.0, 1.0, 5, dtype=F64)[:, None]
    q_path = iiwa.home + (q_true[:8, None] - iiwa.home) * t                # (8, 5, 7)
    path_pose = iiwa.pose(q_path)
    path, path_axis = path_pose[..., :3, 3].to(dtype), path_pose[..., :3, 2].to(dtype)
    fast, e_fast = iiwa.follow(path, axis=path_axis, n_iter=6)
    slow, e_slow = iiwa.follow(path.clone().requires_grad_(True), axis=path_axis, n_iter=6)
    torch.testing.assert_close(fast, slow.detach(), atol=tol, rtol=0)
    torch.testing.assert_close(e_fast, e_slow, atol=tol, rtol=0)


def test_frame_buffers_equal_chain_frames_call_after_call(iiwa):
    """``FrameBuffers`` (the in-place kinematics of the untracked loops) gives
    ``chain_frames``' frames to rounding, with and without link COMs, and a second call with
    other angles leaves nothing of the first (the base stays, every other buffer is rewritten)."""
    from torchmi.robot.rnea import FrameBuffers, chain_constants, chain_frames, chain_inertials

    c = chain_inertials(iiwa.urdf, iiwa.end_link)
    args = [c[k] for k in ("origin_rot", "origin_pos", "axis", "end_rot", "end_pos")]
    for com in (None, c["com"]):
        chain = chain_constants(*args, com)
        buffers = FrameBuffers(chain, 30)
        for seed in (22, 23):
            q = random_q(iiwa, (30,), seed=seed).t().contiguous()
            want, got = chain_frames(q, chain), buffers(q)
            for name in want._fields:
                a, b = getattr(want, name), getattr(got, name)
                if a is None:
                    assert b is None
                else:
                    torch.testing.assert_close(b, a, atol=1e-14, rtol=0)


@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_dynamics_buffers_equal_the_plain_terms_call_after_call(iiwa, dtype):
    """``DynamicsBuffers`` (the untracked simulation's per-step terms, in place) against the
    plain functions (MuJoCo-checked in test_serial_dynamics.py): ``g(q)``, the shared terms,
    the Newton-Euler bias and the composite-body mass matrix agree to a few roundings of each
    quantity's scale, on a second call with other states as on the first (nothing stale), and
    in float32 as in float64 (float64: well within 1e-12)."""
    from torchmi.robot import rnea

    c = rnea.chain_inertials(iiwa.urdf, iiwa.end_link)
    chain = rnea.chain_constants(*(c[k].to(dtype) for k in (
        "origin_rot", "origin_pos", "axis", "end_rot", "end_pos", "com")))
    inertia = c["inertia"].to(dtype).permute(1, 2, 0)[..., None]
    mass = c["mass"].to(dtype)[:, None]
    gravity = torch.tensor([0.0, 0.0, -9.81], dtype=dtype).reshape(3, 1, 1)
    batch = 40
    buffers = rnea.DynamicsBuffers(chain, inertia, mass, gravity, batch)
    mass_out = torch.empty(7, 7, batch, dtype=dtype)
    eps = torch.finfo(dtype).eps
    for seed in (25, 26):
        q = random_q(iiwa, (batch,), seed=seed).t().to(dtype).contiguous()
        qd = (3 * (2 * torch.rand(7, batch, generator=gen(seed + 10), dtype=F64) - 1)).to(dtype)
        frames = rnea.chain_frames(q, chain)
        mr, moment = rnea.composite(frames, mass)
        inertia_w = rnea.world_inertia(frames.rot, inertia)
        u = rnea.axis_moments(frames)
        got = buffers(q)
        pairs = [(got.gravity, rnea.gravity_torque(frames, moment, gravity)),
                 (got.inertia_w, inertia_w), (got.mr, mr), (got.moment, moment), (got.u, u),
                 (got.bias(qd), rnea.rnea_terms(frames, inertia_w, mass, qd, u=u)),
                 (got.mass_matrix(mass_out),
                  rnea.mass_matrix_terms(frames, inertia_w, mass, mr, moment, u=u))]
        for a, b in pairs:
            tol = 8 * eps * float(b.abs().max())
            assert tol < 1e-12 or dtype != F64
            torch.testing.assert_close(a, b, atol=tol, rtol=0)
    with pytest.raises(ValueError, match="chain"):
        rnea.DynamicsBuffers(rnea.chain_constants(*(c[k] for k in (
            "origin_rot", "origin_pos", "axis", "end_rot", "end_pos"))), inertia, mass,
            gravity, batch)


@pytest.mark.parametrize("m", [5, 7])
def test_elimination_solves_spd_systems_like_lapack(m):
    """``Elimination`` (batch-last, in place, no pivoting) against ``linalg.solve`` on random
    symmetric positive definite systems: equal on well-conditioned ones, and on ill-conditioned
    ones (``J J^T`` of a nearly rank-deficient ``J`` plus a tiny ridge, as the IK's null-space
    projector has) backward stable like LAPACK: ``|A x - b| / (|A| |x|)`` at rounding level."""
    from torchmi.robot.rnea import Elimination

    g = gen(24)
    jac = torch.randn(60, m, m + 2, generator=g, dtype=F64)
    jac[30:, -1] = jac[30:, 0] + 1e-6 * jac[30:, -1]               # rows nearly dependent
    a = jac @ jac.transpose(-1, -2) + 1e-10 * torch.eye(m, dtype=F64)
    b = torch.randn(60, m, generator=g, dtype=F64)

    def backward_error(x):
        resid = (a @ x.double()[..., None])[..., 0] - b
        return resid.norm(dim=-1) / (a.norm(dim=(-2, -1)) * x.double().norm(dim=-1))

    want = torch.linalg.solve(a, b)
    for dtype in (F64, torch.float32):
        system = torch.cat((a, b[..., None]), -1).permute(1, 2, 0).to(dtype).contiguous()
        got = Elimination(system).solve().t()
        eps = torch.finfo(dtype).eps
        assert float(backward_error(got).max()) < 10 * eps
        if dtype == F64:
            assert float(backward_error(want).max()) < 10 * eps
            torch.testing.assert_close(got[:30], want[:30], atol=1e-12, rtol=1e-12)


def test_ik_over_the_workspace_with_restarts(iiwa):
    q_true = random_q(iiwa, (300,), seed=6, spread=0.8)
    p = iiwa.fk(q_true)
    q, err = iiwa.ik(p, restarts=3, generator=gen(7), return_error=True)
    lo, hi = iiwa.joint_limits.unbind(-1)
    assert bool(((q >= lo) & (q <= hi)).all())
    torch.testing.assert_close(torch.linalg.vector_norm(iiwa.fk(q) - p, dim=-1), err)
    assert float((err < 1e-6).double().mean()) >= 0.98
    _, err0 = iiwa.ik(p, return_error=True)
    assert float((err < 1e-6).double().mean()) >= float((err0 < 1e-6).double().mean())


def test_ik_unreachable_and_bad_input(iiwa):
    far = torch.tensor([[2.0, 0.0, 0.5], [0.5, 0.0, 0.6]], dtype=F64)
    with pytest.raises(UnreachableError, match="1 of 2"):
        iiwa.ik(far)
    q, err = iiwa.ik(far, return_error=True)
    assert float(err[0]) > 0.7 and float(err[1]) < 1e-6        # reach ~1.26 m from the shoulder
    with pytest.raises(ShapeError, match="p"):
        iiwa.ik(torch.zeros(4, 2, dtype=F64))
    with pytest.raises(NonFiniteError, match="p"):
        iiwa.ik(torch.tensor([float("nan"), 0.0, 0.5]))
    with pytest.raises(ValueError, match="axis"):
        iiwa.ik(far[1], axis=torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="posture_gain"):
        iiwa.ik(far[1], posture_gain=2.0)
    with pytest.raises(ShapeError, match="posture"):
        iiwa.ik(far[1], posture=torch.zeros(3, dtype=F64))
    # an empty batch of targets solves nothing (as an empty batch of FK)
    q, err = iiwa.ik(far[:0], return_error=True)
    assert q.shape == (0, iiwa.n_joints) and err.shape == (0,)
    assert iiwa.fk(q).shape[0] == 0


def test_gradcheck_through_ik(iiwa):
    q_true = near_home(iiwa, 1, seed=8, radius=0.3)
    pose = iiwa.pose(q_true)
    p = pose[..., :3, 3].clone().requires_grad_(True)
    a = pose[..., :3, 2].clone().requires_grad_(True)

    def solve(p, a):
        return iiwa.ik(p, axis=a, n_iter=25, tol=1.0)

    assert torch.autograd.gradcheck(solve, (p, a), atol=1e-6)
    # a converged solve's gradient is the inverse kinematics' derivative: J dq/dp = I
    q = iiwa.ik(p, n_iter=100, tol=1e-6)
    dq = torch.stack([torch.autograd.grad(q[0, i], p, retain_graph=True)[0][0]
                      for i in range(7)])                               # (7, 3) = dq/dp
    jac = iiwa.jacobian(q[0].detach())
    torch.testing.assert_close(jac @ dq, torch.eye(3, dtype=F64), atol=1e-6, rtol=0)


def test_ik_float32_and_config_round_trip():
    arm = tm.SerialArm.iiwa()
    p = arm.fk(arm.home.float() + 0.2)
    q = arm.ik(p, tol=1e-4)
    assert q.dtype == torch.float32
    torch.testing.assert_close(arm.fk(q), p, atol=1e-4, rtol=0)
    cfg = json.loads(json.dumps(arm.config()))
    twin = tm.SerialArm(**cfg)
    torch.testing.assert_close(twin.home, arm.home)
    with pytest.raises(ValueError, match="home"):
        tm.SerialArm(cfg["urdf"], cfg["end_link"], home=[3.0] * 7)


# -------------------------------------------------------------------------------- 3-D collision
def dense_min(sdf, a, b, n=20001):
    t = torch.linspace(0, 1, n, dtype=F64)[:, None]
    return sdf(a + t * (b - a)).amin(0)


def test_sphere_and_cuboid_segment_distance_against_dense_sampling():
    g = gen(9)
    sphere = tm.Sphere(torch.rand(3, 3, generator=g, dtype=F64), [0.1, 0.2, 0.3])
    low = torch.rand(2, 3, generator=g, dtype=F64)
    box = tm.Cuboid(low, low + 0.1 + 0.4 * torch.rand(2, 3, generator=g, dtype=F64))
    for k in range(60):
        a = 2 * torch.rand(3, generator=g, dtype=F64) - 0.5
        b = 2 * torch.rand(3, generator=g, dtype=F64) - 0.5
        for obs in (sphere, box):
            exact = obs.segment_distance(a, b)
            sampled = dense_min(obs.sdf, a, b)
            # the sampled minimum can only be above the true one, by at most slope * dt / 2
            assert bool((exact <= sampled + 1e-12).all()), k
            torch.testing.assert_close(exact, sampled, atol=1e-4, rtol=0)
    inside = box.low[0] + 0.05
    assert float(box.sdf(inside)[0]) < 0 and float(box.sdf(box.high[0] + 1.0)[0]) > 0
    with pytest.raises(ShapeError, match="center"):
        tm.Sphere([0.0, 0.0], 0.1)
    with pytest.raises(ValueError, match="high"):
        tm.Cuboid([0.0, 0.0, 0.0], [1.0, -1.0, 1.0])


def test_whole_arm_capsule_collision_and_penalty(iiwa):
    q = random_q(iiwa, (8, 30), seed=10, spread=0.5)
    obstacles = [tm.Sphere([[0.5, 0.0, 0.6], [0.0, 0.5, 0.3]], [0.15, 0.1]),
                 tm.Cuboid([0.3, -0.6, 0.0], [0.9, -0.3, 0.4])]
    radii = torch.full((7,), 0.06, dtype=F64)
    gap = tm.clearance(iiwa, q, obstacles, radii)
    assert gap.shape == (8, 30, 7, 3)
    hit = tm.collides(iiwa, q, obstacles, radii)
    assert hit.shape == (8,) and hit.tolist() == (gap <= 0).flatten(-3).any(-1).tolist()
    assert 0 < int(hit.sum()) < 8                      # the scene separates the trajectories
    assert tm.collides(iiwa, q, obstacles, 0.06).tolist() == hit.tolist()
    # the links are the segments between consecutive joint positions
    pos = iiwa.joint_positions(q)
    by_hand = obstacles[0].segment_distance(pos[..., :-1, :], pos[..., 1:, :]) - 0.06
    torch.testing.assert_close(gap[..., :2], by_hand)
    qg = q[:2, :3].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda x: tm.collision_penalty(iiwa, x, obstacles, radii, margin=0.3), (qg,))
    pen = tm.collision_penalty(iiwa, q, obstacles, radii, margin=0.0)
    assert ((pen > 0) == hit).all()
    with pytest.raises(ShapeError, match="arm plane"):
        tm.collides(iiwa, q, tm.Circle((0.0, 0.0), 0.1))
    with pytest.raises(ShapeError, match="link_radius"):
        tm.clearance(iiwa, q, obstacles, torch.ones(3, dtype=F64))
