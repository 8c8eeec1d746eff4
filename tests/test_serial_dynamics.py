"""Dynamics of a URDF arm (recursive Newton-Euler, composite-body mass matrix) against MuJoCo on
the shipped iiwa and on a URDF with fixed joints; gradcheck; the servo-driven body."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import torchmi as tm
from torchmi.errors import NonFiniteError, ShapeError

F64 = torch.float64
mujoco = pytest.importorskip("mujoco")


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def states(n_joints: int, batch: int, seed: int):
    g = gen(seed)
    q = (2 * torch.rand(batch, n_joints, generator=g, dtype=F64) - 1) * 1.5
    qd = (2 * torch.rand(batch, n_joints, generator=g, dtype=F64) - 1) * 3.0
    qdd = (2 * torch.rand(batch, n_joints, generator=g, dtype=F64) - 1) * 10.0
    return q, qd, qdd


@pytest.fixture(scope="module")
def body() -> tm.SerialDynamics:
    return tm.SerialDynamics(tm.SerialArm.iiwa())          # URDF inertials, no armature


def mujoco_reference(model, q, qd, qdd, tau):
    """mj_inverse torques, mj_fullM inertia and mj_forward accelerations, one state at a time."""
    data = mujoco.MjData(model)
    nv = model.nv
    inv, mass, acc = [], [], []
    for i in range(q.shape[0]):
        data.qpos[:], data.qvel[:] = q[i].numpy(), qd[i].numpy()
        data.qfrc_applied[:] = tau[i].numpy()
        mujoco.mj_forward(model, data)
        acc.append(data.qacc.copy())
        full = np.zeros((nv, nv))
        mujoco.mj_fullM(model, data, full)
        mass.append(full)
        data.qacc[:] = qdd[i].numpy()
        mujoco.mj_inverse(model, data)
        inv.append(data.qfrc_inverse.copy())
    return (torch.from_numpy(np.stack(inv)), torch.from_numpy(np.stack(mass)),
            torch.from_numpy(np.stack(acc)))


def test_iiwa_dynamics_match_mujoco(body):
    """Same arm, two descriptions (the URDF for torchmi, the shipped MJCF for MuJoCo 4.0.1):
    inverse dynamics within 1e-8 N m, the inertia matrix within 1e-9 kg m^2, forward dynamics
    within 1e-8 relative. Damping 0.5 N m s/rad is in both."""
    model = mujoco.MjModel.from_xml_path(str(tm.robot_path("kuka_iiwa.xml")))
    q, qd, qdd = states(7, 40, seed=1)
    tau = (2 * torch.rand(40, 7, generator=gen(2), dtype=F64) - 1) * 30.0
    inv, mass, acc = mujoco_reference(model, q, qd, qdd, tau)
    torch.testing.assert_close(body.inverse_dynamics(q, qd, qdd), inv, atol=1e-8, rtol=0)
    torch.testing.assert_close(body.mass_matrix(q), mass, atol=1e-9, rtol=0)
    got = body.forward_dynamics(q, qd, tau)
    assert float(((got - acc).abs().amax(-1) / acc.abs().amax(-1)).max()) < 1e-8
    # gravity torque = inverse dynamics at rest without friction
    zero = torch.zeros_like(q)
    torch.testing.assert_close(body.gravity_torque(q), body.inverse_dynamics(q, zero, zero))


FIXED_URDF = """<robot name="two_with_tool">
  <link name="base"/>
  <link name="upper"><inertial><origin xyz="0.1 0 0.2" rpy="0.3 0 0"/><mass value="2.0"/>
    <inertia ixx="0.02" ixy="0.001" ixz="0" iyy="0.025" iyz="0" izz="0.01"/></inertial></link>
  <link name="mount"/>
  <link name="fore"><inertial><origin xyz="0 0 0.15"/><mass value="1.0"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.002"/></inertial></link>
  <link name="tool"><inertial><origin xyz="0.02 0 0.05"/><mass value="0.5"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="upper"/>
    <origin xyz="0 0 0.3"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="100" velocity="5"/><dynamics damping="0.2"/></joint>
  <joint name="offset" type="fixed"><parent link="upper"/><child link="mount"/>
    <origin xyz="0 0 0.4" rpy="0 0.5 0"/></joint>
  <joint name="j2" type="revolute"><parent link="mount"/><child link="fore"/>
    <origin xyz="0 0.05 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="100" velocity="5"/><dynamics damping="0.2"/></joint>
  <joint name="flange" type="fixed"><parent link="fore"/><child link="tool"/>
    <origin xyz="0 0 0.3" rpy="0 0 0.7"/></joint>
</robot>"""


def test_fixed_joints_fold_like_mujoco():
    """A chain with a fixed joint between the moving ones and a massive tool on a fixed flange:
    torchmi merges them; MuJoCo builds the same URDF with its own compiler."""
    arm = tm.SerialArm(FIXED_URDF, "tool")
    dyn = tm.SerialDynamics(arm, servo={"kp": 100.0, "kd": 10.0})
    model = mujoco.MjModel.from_xml_string(FIXED_URDF)
    assert model.nv == 2
    q, qd, qdd = states(2, 20, seed=3)
    tau = torch.zeros_like(q)
    inv, mass, _ = mujoco_reference(model, q, qd, qdd, tau)
    torch.testing.assert_close(dyn.inverse_dynamics(q, qd, qdd), inv, atol=1e-8, rtol=0)
    torch.testing.assert_close(dyn.mass_matrix(q), mass, atol=1e-9, rtol=0)
    with pytest.raises(ValueError, match="servo"):
        tm.SerialDynamics(arm)


def test_gradcheck_dynamics(body):
    q, qd, qdd = (x[:2].clone().requires_grad_(True) for x in states(7, 2, seed=4))
    assert torch.autograd.gradcheck(body.inverse_dynamics, (q, qd, qdd))
    tau = torch.randn(2, 7, generator=gen(5), dtype=F64).requires_grad_(True)
    # with the drives' armature: without it the wrist's 1e-3 kg m^2 make accelerations of
    # ~1e3 rad/s^2 whose finite differences lose gradcheck's 1e-5 absolute tolerance to
    # round-off (the analytic Jacobian agrees with central differences to 5e-8 relative)
    assert torch.autograd.gradcheck(tm.SerialDynamics.iiwa().forward_dynamics, (q, qd, tau))
    learn = tm.SerialDynamics(tm.SerialArm.iiwa(), learn=("masses", "com", "inertias"))
    names = [n for n, p in learn.named_parameters() if p.requires_grad]
    assert sorted(names) == ["com", "inertia_factor", "log_masses"]
    params = [p for p in learn.parameters() if p.requires_grad]

    def tau_of(*ps):
        for p, v in zip(params, ps, strict=True):
            p.data = v.detach()
        return learn.inverse_dynamics(q.detach(), qd.detach(), qdd.detach())

    out = tau_of(*params).sum()
    grads = torch.autograd.grad(out, params)
    assert all(bool(g.abs().sum() > 0) for g in grads)
    # the learnable inertia is positive definite by construction and starts at the URDF's
    torch.testing.assert_close(learn.inertias, body.inertias, atol=1e-10, rtol=0)


def link_frame_newton_euler(urdf: dict, q, qd, qdd, gravity: float = 9.81):
    """Textbook recursive Newton-Euler in the link frames (Luh, Walker & Paul 1980), one link
    at a time, batch-first: independent of torchmi's world-frame, batch-last recursions."""
    n, batch = q.shape[-1], q.shape[0]
    axis, p0, r0 = urdf["axis"], urdf["origin_pos"], urdf["origin_rot"]
    eye = torch.eye(3, dtype=F64)
    rots, w, dw = [], torch.zeros(batch, 3, dtype=F64), torch.zeros(batch, 3, dtype=F64)
    acc = torch.tensor([0.0, 0.0, gravity], dtype=F64).expand(batch, 3)  # base "accelerates" up
    forces, moments = [], []
    for i in range(n):
        a = axis[i]
        k = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=F64)
        s, c = q[:, i, None, None].sin(), q[:, i, None, None].cos()
        rot = r0[i] @ (eye + s * k + (1 - c) * (k @ k))     # frame i in frame i - 1 (Rodrigues)
        rots.append(rot)
        rt = rot.transpose(-1, -2)
        if i > 0:
            p = p0[i].expand(batch, 3)
            acc = acc + torch.linalg.cross(dw, p) + torch.linalg.cross(w, torch.linalg.cross(w, p))
        acc = (rt @ acc[..., None])[..., 0]
        w_in = (rt @ w[..., None])[..., 0]
        w = w_in + a * qd[:, i, None]
        dw = (rt @ dw[..., None])[..., 0] + a * qdd[:, i, None] + torch.linalg.cross(
            w_in, a.expand(batch, 3)) * qd[:, i, None]
        com, inertia = urdf["com"][i].expand(batch, 3), urdf["inertia"][i]
        acc_c = (acc + torch.linalg.cross(dw, com)
                 + torch.linalg.cross(w, torch.linalg.cross(w, com)))
        forces.append(urdf["mass"][i] * acc_c)
        moments.append(dw @ inertia.T + torch.linalg.cross(w, w @ inertia.T))
    tau = torch.zeros(batch, n, dtype=F64)
    f, m = torch.zeros(batch, 3, dtype=F64), torch.zeros(batch, 3, dtype=F64)
    for i in reversed(range(n)):
        if i < n - 1:
            r = rots[i + 1]
            f_child, m_child = (r @ f[..., None])[..., 0], (r @ m[..., None])[..., 0]
        else:
            f_child = m_child = torch.zeros(batch, 3, dtype=F64)
        m = moments[i] + m_child + torch.linalg.cross(urdf["com"][i].expand(batch, 3), forces[i])
        if i < n - 1:
            m = m + torch.linalg.cross(p0[i + 1].expand(batch, 3), f_child)
        f = forces[i] + f_child
        tau[:, i] = m @ axis[i]
    return tau


def test_forward_dynamics_and_simulate_equal_independent_references():
    """The fast paths against references computed independently: ``q'' = M^-1 (tau - h)``
    with ``h`` and the columns of ``M`` from a link-frame Newton-Euler, and ``simulate`` (the
    batch-last servo loop, tracked, and untracked in its preallocated buffers) against
    :func:`tm.track`, the generic closed loop on the public ``gravity_torque`` /
    ``forward_dynamics``."""
    from torchmi.robot.rnea import chain_inertials

    body = tm.SerialDynamics.iiwa(viscous=0.3, coulomb=0.5)     # armature, friction, gravity
    arm = body.arm
    urdf = chain_inertials(arm.urdf, arm.end_link)
    q, qd, _ = states(7, 40, seed=11)
    tau = (2 * torch.rand(40, 7, generator=gen(12), dtype=F64) - 1) * 50
    zero = torch.zeros_like(q)
    h = link_frame_newton_euler(urdf, q, qd, zero)
    # the rigid terms of the reference are the (MuJoCo-checked) inverse dynamics' own
    torch.testing.assert_close(h + body.friction(qd),
                               body.inverse_dynamics(q, qd, zero), atol=1e-10, rtol=0)
    g0 = link_frame_newton_euler(urdf, q, zero, zero)
    cols = [link_frame_newton_euler(urdf, q, zero, torch.eye(7, dtype=F64)[j].expand(40, 7),
                                    gravity=0.0) for j in range(7)]
    mass = torch.stack(cols, -1) + torch.diag(body.armature)
    rhs = tau - h - body.friction(qd)
    expected = torch.linalg.solve(mass, rhs)
    scale = float(expected.abs().max())
    torch.testing.assert_close(body.forward_dynamics(q, qd, tau), expected, atol=1e-10 * scale,
                               rtol=0)
    torch.testing.assert_close(body.mass_matrix(q), mass, atol=1e-10, rtol=0)
    torch.testing.assert_close(body.gravity_torque(q), g0, atol=1e-10, rtol=0)
    # the servo loop, per-trajectory dt, a start off the reference and moving
    t = torch.linspace(0.0, 1.0, 6, dtype=F64)[:, None]
    amp = (2 * torch.rand(4, 1, 7, generator=gen(13), dtype=F64) - 1) * 0.8
    q_ref = (arm.home + amp * t).requires_grad_(True)
    dt = torch.linspace(0.01, 0.02, 4, dtype=F64)
    q0, qd0 = arm.home + 0.05, torch.full((4, 7), 0.2, dtype=F64)
    fast = body.simulate(q_ref, dt, q0=q0, qd0=qd0)
    slow = tm.track(body, body.servo, q_ref, dt, q0=q0, qd0=qd0)
    for a, b in zip(fast, slow, strict=True):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=0)
    untracked = body.simulate(q_ref.detach(), dt, q0=q0, qd0=qd0)
    assert not untracked[0].requires_grad
    for a, b in zip(untracked, slow, strict=True):
        torch.testing.assert_close(a, b.detach(), atol=1e-10, rtol=0)
    # without Coulomb friction the untracked loop leaves its tanh out: the same executions
    smooth = tm.SerialDynamics.iiwa(viscous=0.3)
    assert not bool(smooth.coulomb.any())
    for a, b in zip(smooth.simulate(q_ref.detach(), dt, q0=q0, qd0=qd0),
                    tm.track(smooth, smooth.servo, q_ref.detach(), dt, q0=q0, qd0=qd0),
                    strict=True):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=0)
    w = torch.rand(fast[0].shape, generator=gen(14), dtype=F64)
    (g_fast,) = torch.autograd.grad((fast[0] * w).sum(), q_ref)
    (g_slow,) = torch.autograd.grad((slow[0] * w).sum(), q_ref)
    torch.testing.assert_close(g_fast, g_slow, atol=1e-10, rtol=0)


def test_each_trajectory_of_a_batch_is_its_own_run(assert_each_alone):
    """Per-trajectory servo substeps (m = 1, 2, 3, 4, 2): each trajectory of a batch with
    different sample intervals executes as it does alone, bit for bit within
    rowwise.batch_invariant() (a distributed practice splits batches), to rounding outside."""
    body = tm.SerialDynamics.iiwa()
    arm = body.arm
    s = torch.linspace(0.0, 1.0, 10, dtype=F64)[:, None] ** 2
    q_ref = arm.home + (2 * torch.rand(5, 1, 7, generator=gen(21), dtype=F64) - 1) * 0.5 * s
    dt = torch.tensor([0.004, 0.009, 0.013, 0.017, 0.006], dtype=F64)
    assert body.servo.substeps(dt).tolist() == [1, 2, 3, 4, 2]
    assert_each_alone(body.simulate, q_ref, dt)


def test_servo_body_holds_tracks_and_limits():
    body = tm.SerialDynamics.iiwa()
    arm = body.arm
    dt, T = 0.01, 61
    hold = arm.home.expand(3, T, 7)
    q, qd = body.simulate(hold, dt)
    assert q.shape == qd.shape == (3, T, 7)
    torch.testing.assert_close(q, hold, atol=1e-9, rtol=0)      # gravity-compensated: still
    t = torch.arange(T, dtype=F64) * dt
    s = ((1 - torch.cos(torch.pi * t / t[-1])) / 2)[:, None]
    amp = (2 * torch.rand(4, 1, 7, generator=gen(6), dtype=F64) - 1) * 0.6
    q_ref = arm.home + amp * s
    q, qd = body.simulate(q_ref, dt)
    hand = (arm.fk(q) - arm.fk(q_ref)).norm(dim=-1)
    assert float(hand.max()) < 0.03                              # tracks within 3 cm
    assert float(hand.max()) > 1e-4                              # ... but not perfectly (delay)
    assert bool((qd.abs() <= arm.velocity_limits * 1.2).all())
    # a fast step is speed-limited by the servo's set-point slew (10 rad/s)
    step = arm.home.repeat(T, 1)
    step[5:, 0] += 1.0
    q, qd = body.simulate(step, dt)
    assert float(qd[..., 0].abs().max()) < 10.0 * 1.3
    assert float((q[-1, 0] - step[-1, 0]).abs()) < 0.02
    with pytest.raises(ShapeError, match="q_ref"):
        body.simulate(torch.zeros(5, 3, dtype=F64), dt)


def test_simulate_gradient_matches_finite_differences():
    body = tm.SerialDynamics.iiwa()
    dt, T = 0.02, 6
    q_ref = (body.arm.home + 0.1 * torch.rand(T, 7, generator=gen(7), dtype=F64))
    q_ref = q_ref[None].clone().requires_grad_(True)
    weight = torch.randn(1, T, 7, generator=gen(8), dtype=F64)

    def loss(x):
        return (body.simulate(x, dt)[0] * weight).sum()

    (grad,) = torch.autograd.grad(loss(q_ref), q_ref)
    for idx in [(0, 2, 1), (0, 3, 4), (0, 1, 6)]:
        e = torch.zeros_like(q_ref)
        e[idx] = 1e-6
        fd = (loss(q_ref.detach() + e) - loss(q_ref.detach() - e)) / 2e-6
        assert abs(float(grad[idx]) - float(fd)) < 1e-5 * max(1.0, abs(float(fd)))


# ------------------------------------------------------------------------- the self-model
def smooth_references(arm, n: int, T: int, dt: float, seed: int, amp: float = 0.8):
    t = torch.arange(T, dtype=F64) * dt
    s = ((1 - torch.cos(torch.pi * t / t[-1])) / 2)[:, None]
    return arm.home + (2 * torch.rand(n, 1, 7, generator=gen(seed), dtype=F64) - 1) * amp * s


def test_self_model_fit_recovers_a_perturbed_body():
    """The nominal guess (masses 20 % light, light friction, half armature, 20 ms latency) fitted
    to executions of a different body (URDF masses +10 %, damping 0.8, 10 ms latency) executes
    held-out references closer to that body than before, the latency moving towards the truth
    (at these stiff gains the latency dominates the joint error; masses and friction are
    weakly identifiable, the model compensating its own gravity)."""
    arm = tm.SerialArm.iiwa()
    urdf_mass = tm.SerialDynamics(arm).masses
    truth = tm.SerialDynamics.iiwa(arm, masses=urdf_mass * 1.1, viscous=0.8)
    dt = 0.02
    q_ref = smooth_references(arm, 8, 12, dt, seed=9)
    with torch.no_grad():
        q = truth.simulate(q_ref, dt)[0]
    model = tm.nominal_body(arm)
    assert isinstance(model, tm.SerialDynamics)
    assert sorted(n for n, p in model.named_parameters() if p.requires_grad) == [
        "log_armature", "log_coulomb", "log_masses", "log_viscous", "servo.log_delay"]

    def held_out_rmse():
        with torch.no_grad():
            return float((model.simulate(q_ref[4:], dt)[0] - q[4:]).square().mean().sqrt())

    before, delay_before = held_out_rmse(), float(model.servo.delay.detach())
    hist = model.fit(q_ref[:4], q[:4], dt, n_iter=4)
    assert hist.final("rmse") < hist.loss[0] ** 0.5
    assert held_out_rmse() < 0.6 * before
    assert abs(float(model.servo.delay.detach()) - 0.01) < 0.7 * abs(delay_before - 0.01)
    with pytest.raises(ValueError, match="q"):
        model.fit(q_ref[:2], q[:3], dt)
    with pytest.raises(TypeError, match="arm"):
        tm.robot.serial_dynamics.nominal_serial_body(tm.PlanarArm())


def test_gradcheck_simulate_wrt_physical_parameters():
    """d(executed joints)/d(log masses, friction, armature, delay) against finite differences
    (the parameters swapped in by ``torch.func.functional_call``)."""
    arm = tm.SerialArm.iiwa()
    model = tm.nominal_body(arm)
    names = [n for n, p in model.named_parameters() if p.requires_grad]
    q_ref = smooth_references(arm, 1, 3, 0.01, seed=10, amp=0.3)

    def executed(*values):
        return torch.func.functional_call(model, dict(zip(names, values, strict=True)),
                                          (q_ref, 0.01))[0]

    inputs = tuple(p.detach().clone().requires_grad_(True) for p in model.parameters()
                   if p.requires_grad)
    assert torch.autograd.gradcheck(executed, inputs)


def test_simulate_takes_a_list_start_and_substeps_reject_bad_intervals():
    body = tm.SerialDynamics.iiwa()
    q_ref = body.arm.home.expand(2, 5, 7)
    start = body.arm.home.tolist()                       # a plain list, grad mode on
    q, _ = body.simulate(q_ref, 0.02, q0=start)
    torch.testing.assert_close(q, body.simulate(q_ref, 0.02, q0=body.arm.home)[0], rtol=0, atol=0)
    with pytest.raises(NonFiniteError, match="dt"):
        body.servo.substeps(torch.tensor([0.01, float("nan")]))
    with pytest.raises(ValueError, match="dt: expected sample intervals > 0"):
        body.servo.substeps(torch.tensor([0.01, 0.0]))
