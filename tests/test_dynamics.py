"""Arm dynamics and the joint servo against independent truths."""

import contextlib
import math

import pytest
import torch

import torchmi as tm
from torchmi.robot.control import track

D = torch.float64


def body64(**kw) -> tm.ArmDynamics:
    return tm.ArmDynamics(tm.PlanarArm((1.0, 0.8)).to(D), **kw)


def test_mass_matrix_closed_form_two_link():
    """Spong et al. eq. 7.87: the 2-link planar arm's inertia matrix."""
    m1, m2, l1, c1, c2, i1, i2 = 3.0, 1.5, 1.0, 0.4, 0.3, 0.2, 0.07
    body = body64(masses=(m1, m2), com=(c1, c2), inertias=(i1, i2))
    q = torch.randn(20, 2, dtype=D, generator=torch.Generator().manual_seed(0)) * 2
    c = torch.cos(q[:, 1])
    m11 = m1 * c1**2 + m2 * (l1**2 + c2**2 + 2 * l1 * c2 * c) + i1 + i2
    m12 = m2 * (c2**2 + l1 * c2 * c) + i2
    m22 = torch.full_like(c, m2 * c2**2 + i2)
    expected = torch.stack([torch.stack([m11, m12], -1), torch.stack([m12, m22], -1)], -2)
    torch.testing.assert_close(body.mass_matrix(q), expected, rtol=1e-10, atol=1e-10)


def test_gravity_torque_closed_form_two_link():
    body = body64(masses=(3.0, 1.5), com=(0.4, 0.3))
    q = torch.randn(10, 2, dtype=D, generator=torch.Generator().manual_seed(1))
    g2 = 9.81 * 1.5 * 0.3 * torch.cos(q.sum(-1))
    g1 = 9.81 * (3.0 * 0.4 + 1.5 * 1.0) * torch.cos(q[:, 0]) + g2
    torch.testing.assert_close(body.gravity_torque(q), torch.stack([g1, g2], -1))


def test_forward_inverts_inverse_dynamics_three_links():
    body = tm.ArmDynamics(tm.PlanarArm((0.5, 0.4, 0.3)), masses=(2.0, 1.0, 0.5),
                          servo=tm.JointServo(3, kp=100.0, kd=10.0, torque_limit=50.0)).to(D)
    g = torch.Generator().manual_seed(2)
    q, qd, qdd = (torch.randn(7, 3, dtype=D, generator=g) for _ in range(3))
    tau = body.inverse_dynamics(q, qd, qdd)
    torch.testing.assert_close(body.forward_dynamics(q, qd, tau), qdd)
    # M is the Hessian of the kinetic energy in qd
    m = body.mass_matrix(q)
    torch.testing.assert_close(m, m.mT)
    assert bool((torch.linalg.eigvalsh(m) > 0).all())


def test_energy_conserved_without_friction_and_torque():
    """RK4 on forward_dynamics with tau = 0 and no friction: total energy stays constant."""
    body = body64(viscous=0.0, coulomb=0.0)
    q = torch.tensor([[0.3, 1.2], [-1.0, 0.5]], dtype=D)
    qd = torch.tensor([[1.0, -2.0], [0.0, 3.0]], dtype=D)
    zero = torch.zeros_like(q)
    e0 = body.energy(q, qd)

    def f(state):
        return state[1], body.forward_dynamics(state[0], state[1], zero)

    h = 1e-3
    for _ in range(1000):  # 1 s of free swinging
        k1 = f((q, qd))
        k2 = f((q + h / 2 * k1[0], qd + h / 2 * k1[1]))
        k3 = f((q + h / 2 * k2[0], qd + h / 2 * k2[1]))
        k4 = f((q + h * k3[0], qd + h * k3[1]))
        q = q + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        qd = qd + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    assert float((body.energy(q, qd) - e0).abs().max()) < 1e-7 * float(e0.abs().max())


def test_power_balance_with_torque_and_friction():
    """dE/dt = q'^T (tau - f(q')) along forward_dynamics (work-energy theorem)."""
    body = body64(viscous=(0.7, 0.3), coulomb=(0.4, 0.2))
    g = torch.Generator().manual_seed(3)
    q = torch.randn(6, 2, dtype=D, generator=g).requires_grad_(True)
    qd = torch.randn(6, 2, dtype=D, generator=g).requires_grad_(True)
    tau = torch.randn(6, 2, dtype=D, generator=g) * 10
    de_dq, de_dqd = torch.autograd.grad(body.energy(q, qd).sum(), (q, qd))
    qdd = body.forward_dynamics(q, qd, tau)
    power = (de_dq * qd + de_dqd * qdd).sum(-1)
    torch.testing.assert_close(power, (qd * (tau - body.friction(qd))).sum(-1))


def test_slow_reference_tracked_closely():
    """A 4 s minimum-jerk reach (peak hand speed 1.2 m/s): the hand stays within 2 cm of the
    plan and ends within 1 mm of its goal."""
    arm = tm.PlanarArm((1.0, 0.8))
    body = tm.ArmDynamics(arm)
    s = torch.linspace(0, 1, 201)
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5
    q_ref = torch.tensor([0.2, 0.6]) + blend[:, None] * torch.tensor([1.2, 0.8])
    q, qd = body.simulate(q_ref, 0.02)
    err = (arm.fk(q) - arm.fk(q_ref)).norm(dim=-1)
    assert float(err.max()) < 0.02 and float(err[-1]) < 0.001
    assert q.shape == qd.shape == q_ref.shape


def test_fast_reference_lags_and_saturates():
    arm = tm.PlanarArm((1.0, 0.8))
    body = tm.ArmDynamics(arm)
    s = torch.linspace(0, 1, 51)
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5
    q_ref = torch.tensor([0.2, 0.6]) + blend[:, None] * torch.tensor([1.5, 1.0])
    q, qd = body.simulate(q_ref, 0.006)  # 0.3 s
    assert float((arm.fk(q[-1]) - arm.fk(q_ref[-1])).norm()) > 0.03
    assert float(qd.abs().max()) <= 12.0 * 1.2  # the set-point speed limit bounds the motion


@pytest.mark.parametrize("path", ["fused", "generic"])
def test_each_trajectory_of_a_batch_is_its_own_run(path, assert_each_alone):
    """Per-trajectory substeps (m = 1, 3, 4, 1, 3, 4, 2 here): every trajectory of a batch with
    different sample intervals is executed as it is alone (its own discretisation, not the
    batch's finest), bit for bit within rowwise.batch_invariant() (a distributed practice
    splits batches), to rounding outside it (BLAS rounds by batch size)."""
    body = body64()
    refs, dt = _references(25)
    q_ref = torch.cat([refs, refs.flip(-2), refs[:1] * 0.5])                 # (7, 25, 2)
    dt = torch.cat([dt, dt, torch.tensor([0.008], dtype=D)])
    m = body.servo.substeps(dt)
    assert m.tolist() == [math.ceil(t / body.servo.control_dt - 1e-9) for t in dt.tolist()]
    run = body.simulate if path == "fused" else (lambda r, t: track(body, body.servo, r, t))
    q = assert_each_alone(run, q_ref, dt)
    # its own substeps, not the batch's most (4): run on those, the first trajectory differs
    body.servo.control_dt = float(dt[0]) / 4 * (1 + 1e-12)
    assert not torch.allclose(run(q_ref[0], float(dt[0]))[0], q[0], rtol=0, atol=1e-6)


def test_gradcheck_simulate_wrt_reference_and_parameters():
    arm = tm.PlanarArm((1.0, 0.8))
    body = tm.ArmDynamics(arm, learn=("masses", "friction", "gains", "delay"),
                          servo={"delay": 0.013}).to(D)
    s = torch.linspace(0, 1, 6, dtype=D)
    q_ref = torch.stack([0.1 * s, 0.5 + 0.1 * s], -1).requires_grad_(True)
    names = ["log_masses", "log_viscous", "servo.log_kp", "servo.log_delay"]
    values = [body.get_parameter(n).detach().clone().requires_grad_(True) for n in names]

    def g(q_ref, *p):
        return torch.func.functional_call(body, dict(zip(names, p, strict=True)),
                                          (q_ref, 0.01))

    assert torch.autograd.gradcheck(g, (q_ref, *values), eps=1e-6, atol=1e-5)


def test_parameters_positive_by_construction():
    body = tm.ArmDynamics(tm.PlanarArm((1.0, 0.8)), learn=("masses", "friction", "delay"),
                          coulomb=0.0)
    names = {n for n, _ in body.named_parameters()}
    assert {"log_masses", "log_viscous", "log_coulomb", "servo.log_delay"} <= names
    with torch.no_grad():
        for p in body.parameters():
            p.fill_(-50.0)
    assert bool((body.masses > 0).all()) and float(body.servo.delay.detach()) > 0


def test_clear_errors():
    arm = tm.PlanarArm((1.0, 0.8))
    with pytest.raises(ValueError, match="masses"):
        tm.ArmDynamics(arm, masses=(-1.0, 2.0))
    with pytest.raises(ValueError, match="kp.*NaN"):
        tm.ArmDynamics(arm, servo={"kp": (math.nan, 1.0)})
    with pytest.raises(ValueError, match="q_ref.*2"):
        tm.ArmDynamics(arm).simulate(torch.zeros(10, 3), 0.01)
    with pytest.raises(ValueError, match="dt"):
        tm.ArmDynamics(arm).simulate(torch.zeros(10, 2), -0.01)
    with pytest.raises(ValueError, match="dt"):
        tm.ArmDynamics(arm).simulate(torch.zeros(4, 10, 2), torch.full((3,), 0.01))
    with pytest.raises(ValueError, match="learn"):
        tm.ArmDynamics(arm, learn=("mass",))
    with pytest.raises(ValueError, match="q_ref.*NaN"):
        tm.ArmDynamics(arm).simulate(torch.full((10, 2), math.nan), 0.01)
    with pytest.raises(ValueError, match="servo"):
        tm.ArmDynamics(arm, servo=tm.JointServo(3, kp=1.0, kd=1.0, torque_limit=1.0))


# ----------------------------------------------------------------------- the task with a body
def _episodes(body, n=300):
    task = tm.CatchingTask(tm.default_arm(), tm.BallPhysics(), body=body)
    balls = task.world.throw(n, generator=torch.Generator().manual_seed(7))
    return task, task.run(tm.catching_momp(), n, balls=balls)


def test_task_without_body_is_kinematic():
    task, (reward, info) = _episodes(None)
    assert info.q is info.q_ref
    expected, _ = tm.catch_reward(info.hand, info.true_point, info.catchable & ~info.unreachable,
                                  task.reward_sigma, info.catchable)
    torch.testing.assert_close(reward, expected, rtol=0, atol=0)


def test_task_executes_through_the_body():
    arm = tm.default_arm()
    body = tm.ArmDynamics(arm)
    task, (reward, info) = _episodes(body)
    _, (_, kin) = _episodes(None)
    torch.testing.assert_close(info.q_ref, kin.q_ref)          # the same plan and reference
    q, _ = body.simulate(info.q_ref, task.phase_step * info.tau)
    torch.testing.assert_close(info.q, q)
    torch.testing.assert_close(info.movement, arm.fk(q))
    # the skill is real: the executed hand misses the planned one by >= 3 cm at the catch time
    # on at least a third of the catchable throws (issue #13)
    c = info.catchable
    miss = (info.hand - kin.hand).norm(dim=-1)[c]
    assert float((miss >= 0.03).float().mean()) >= 1 / 3
    assert info.success_rate() < kin.success_rate()


def test_task_rejects_a_body_without_simulate():
    with pytest.raises(TypeError, match="body"):
        tm.CatchingTask(tm.default_arm(), tm.BallPhysics(), body=object())


# ------------------------------------------------------------------------ the learned self-model
def test_self_model_fitted_on_20_executions_predicts_held_out_hand_within_a_centimetre():
    arm = tm.default_arm()
    task = tm.CatchingTask(arm, tm.BallPhysics(), body=tm.ArmDynamics(arm))
    momp, g = tm.catching_momp(), torch.Generator().manual_seed(0)
    _, seen = task.run(momp, 20, generator=g, explore=True)
    _, held = task.run(momp, 100, generator=g, explore=True)
    model = tm.nominal_body(arm)

    def hand_error():
        with torch.no_grad():
            q, _ = model.simulate(held.q_ref, task.phase_step * held.tau)
        return (arm.fk(q) - arm.fk(held.q)).norm(dim=-1)[:, :61].median()

    before = float(hand_error())
    hist = model.fit(seen.q_ref[:, :61], seen.q[:, :61], task.phase_step * seen.tau, n_iter=10)
    after = float(hand_error())
    assert after < 0.01 and after < before / 2
    assert hist.loss[-1] == min(hist.loss) < hist.loss[0]
    assert abs(float(model.servo.delay) - 0.01) < 0.006  # latency: truth 10 ms, guess 20 ms



# ---------------------------------------------------------------------- the self-model's residual
class SpringArm(tm.ArmDynamics):
    """A body outside the parametric family: an unmodelled joint spring ``k sin 2q`` (a cable
    or gas spring) that neither the rigid body nor the friction model can express."""

    def forward_dynamics(self, q, qd, tau):
        return super().forward_dynamics(q, qd, tau - 30.0 * torch.sin(2 * q))


def test_zero_residual_is_the_rigid_body_and_a_residual_is_a_joint_torque():
    rigid = body64()
    res = body64(residual=8, learn=("residual",))
    q_ref = torch.linspace(0, 1, 30, dtype=D)[:, None] * torch.tensor([1.2, -0.8], dtype=D)
    # bit for bit against the same generic loop (the rigid body's simulate is the fused one,
    # equal to it to rounding: test_fused_two_link_loop_equals_the_generic_loop...)
    assert torch.equal(res.simulate(q_ref, 0.01)[0], track(rigid, rigid.servo, q_ref, 0.01)[0])
    assert rigid.residual is None and not any("residual" in k for k in rigid.state_dict())
    # a non-zero residual r enters as a torque: forward dynamics = the rigid body's under tau - r
    with torch.no_grad():
        res.residual.w2.normal_(generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    q, qd, tau = (torch.randn(5, 2, generator=g, dtype=D) * s for s in (1.0, 3.0, 50.0))
    torch.testing.assert_close(res.forward_dynamics(q, qd, tau),
                               rigid.forward_dynamics(q, qd, tau - res.residual(q, qd, tau)))
    fixed = body64(residual=8)                # not in learn: buffers, a fixed body model
    assert not list(fixed.parameters()) and fixed.config()["residual"] == 8
    with pytest.raises(ValueError, match="learn"):
        body64(learn=("residual",))
    with pytest.raises(ValueError, match="residual"):
        body64(residual=0)
    with pytest.raises(ValueError, match="inverse_dynamics"):
        res.inverse_dynamics(q, qd, tau)


def test_residual_self_model_fits_an_unmodelled_effect_better_than_the_parameters_alone():
    arm = tm.default_arm()
    task = tm.CatchingTask(arm, tm.BallPhysics(), body=SpringArm(arm))
    momp, g = tm.catching_momp(), torch.Generator().manual_seed(0)
    _, seen = task.run(momp, 10, generator=g, explore=True)
    _, held = task.run(momp, 60, generator=g, explore=True)
    T = 31

    def held_out_error(model):  # median executed hand error on held-out explored executions
        with torch.no_grad():
            q, _ = model.simulate(held.q_ref[:, :T], task.phase_step * held.tau)
        return float((arm.fk(q) - arm.fk(held.q[:, :T])).norm(dim=-1).median())

    errors = {}
    for residual in (None, 8):
        model = tm.nominal_body(arm, residual=residual)
        model.fit(seen.q_ref[:, :T], seen.q[:, :T], task.phase_step * seen.tau, n_iter=8)
        errors[residual] = held_out_error(model)
    assert errors[8] < 0.5 * errors[None]   # measured 0.44-0.73 cm vs 1.7-1.8 cm, seeds 0-2
    assert errors[None] < held_out_error(tm.nominal_body(arm))   # the parameters do help

def test_mental_training_imagines_through_the_frozen_body_model():
    arm = tm.default_arm()
    task = tm.CatchingTask(arm, tm.BallPhysics(), body=tm.ArmDynamics(arm))
    mt = tm.MentalTraining(task, tm.catching_momp(), eta=10, chi=10, cycles=1, n_eval=20,
                           body_fit_iter=2)
    seen = []
    original = tm.CatchingTask.practice

    def spy(self, *args, **kwargs):
        seen.append(self.body)
        return original(self, *args, **kwargs)

    tm.CatchingTask.practice = spy
    try:
        rec = mt.run(seed=0).cycles[0]
    finally:
        tm.CatchingTask.practice = original
    assert seen == [task.body, mt.body_model] and mt.body_model is not task.body
    assert len(mt.executions) == 1 and mt.executions[0][0].shape == (10, 101, 2)
    assert math.isfinite(rec.body_model_error)
    assert not any(p.requires_grad for p in mt.body_model.parameters())


def test_mental_training_body_model_options():
    arm = tm.default_arm()
    task = tm.CatchingTask(arm, tm.BallPhysics(), body=tm.ArmDynamics(arm))
    wrong = tm.ArmDynamics(arm, masses=(6.0, 3.75), servo={"delay": 0.0})
    mt = tm.MentalTraining(task, tm.catching_momp(), body_model=wrong, n_eval=5)
    assert mt.body_model is wrong and math.isnan(mt.capture_body())
    assert tm.MentalTraining(task, tm.catching_momp(), body_model="truth",
                             n_eval=5).body_model is task.body
    kin = tm.CatchingTask(arm, tm.BallPhysics())
    assert tm.MentalTraining(kin, tm.catching_momp(), n_eval=5).body_model is None
    with pytest.raises(ValueError, match="body_model"):
        tm.MentalTraining(task, tm.catching_momp(), body_model="perfect", n_eval=5)


# ----------------------------------------------------------------------------- experiment settings
def test_catching_settings_and_the_wrong_body():
    from torchmi.training.experiments import catching_setting, wrong_body

    assert isinstance(catching_setting("torch", True).body, tm.ArmDynamics)
    assert catching_setting("torch", False).body is None
    with pytest.raises(ValueError, match="world"):
        catching_setting("bullet", True)
    arm = tm.default_arm()
    wrong, truth = wrong_body(arm), tm.ArmDynamics(arm)
    torch.testing.assert_close(wrong.masses, 1.5 * truth.masses)
    assert float(wrong.servo.delay) == 0.0 and not list(wrong.parameters())


def test_experiment_command_checks_the_setting():
    from torchmi.commands_experiment import experiment
    from torchmi.training.experiments import misspecified_experiment

    with pytest.raises(SystemExit, match="kinematic"):
        experiment(["ratio", "--world", "mujoco", "--kinematic"])
    with pytest.raises(ValueError, match="models"):
        misspecified_experiment(models=("wrong-arm",), seeds=())


def test_empty_reference_gets_a_clear_error():
    with pytest.raises(ValueError, match="q_ref"):
        tm.ArmDynamics(tm.default_arm()).simulate(torch.zeros(0, 10, 2), 0.01)


def _references(n_samples: int = 40):
    """Three two-link references: a smooth fast swing, the same shifted, and a 0.5 rad jump
    (K_p e = 600 N m > the 300 N m limit, and far above the slew limit v h: both clips
    active)."""
    s = torch.linspace(0, 1, n_samples, dtype=D)
    swing = torch.stack([0.1 + 2.5 * s**2, 0.5 - 3.0 * s**3], -1)
    jump = torch.stack([0.2 + 0.5 * (s > 0.3), 0.6 - 0.5 * (s > 0.5)], -1).to(D)
    return torch.stack([swing, swing + 0.4, jump]), torch.tensor([0.004, 0.011, 0.017], dtype=D)


@pytest.mark.parametrize("invariant", [False, True])
def test_fused_two_link_loop_equals_the_generic_loop_and_its_autograd(invariant):
    """ArmDynamics.simulate with fixed parameters runs the two-link loop fused, with a
    hand-written adjoint; it must equal the generic track() loop (autograd through every op)
    in value and in the gradient w.r.t. the reference, the initial state and the delay (also
    with the batch-invariant products, whose adjoint runs after the mode is left)."""
    from torchmi._rowwise import batch_invariant

    body = body64(servo={"delay": 0.013, "learn": ["delay"]})
    q_ref, dt = _references(20)
    q_ref.requires_grad_(True)
    q0 = torch.tensor([[0.1, 0.5], [0.5, 0.9], [0.3, 0.5]], dtype=D, requires_grad=True)
    qd0 = torch.tensor([[0.0, 0.0], [1.0, -2.0], [0.5, 0.0]], dtype=D, requires_grad=True)
    wq, wv = torch.randn(2, *q_ref.shape, generator=torch.Generator().manual_seed(0), dtype=D)
    for kw, late in (({}, True), ({"q0": q0, "qd0": qd0}, True), ({}, False)):
        if not late:  # a loss on the first samples only: the adjoint starts at its last one
            wq, wv = wq.clone(), torch.zeros_like(wv)
            wq[:, 12:] = 0
        inputs = (q_ref, body.servo.log_delay, *kw.values())
        with batch_invariant() if invariant else contextlib.nullcontext():
            fused = body.simulate(q_ref, dt, **kw)
        generic = track(body, body.servo, q_ref, dt, **kw)
        for a, b in zip(fused, generic, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
        grads = [torch.autograd.grad((x * wq).sum() + (v * wv).sum(), inputs)
                 for x, v in (fused, generic)]
        for a, b in zip(*grads, strict=True):
            assert bool(a.abs().sum() > 0)
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_fused_two_link_gradcheck():
    body = body64()
    q_ref, dt = _references(12)
    q_ref = q_ref[:2].requires_grad_(True)
    qd0 = torch.tensor([[0.3, -0.2], [0.0, 1.0]], dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(lambda r, v: body.simulate(r, dt[:2], qd0=v), (q_ref, qd0),
                                    eps=1e-6, atol=1e-6, fast_mode=True)


def test_fused_two_link_loop_only_where_its_adjoint_is_complete():
    from torchmi.robot.two_link import constants

    q_ref, dt = _references(5)
    assert constants(body64(), q_ref, dt) is not None
    assert constants(body64(learn=("masses",)), q_ref, dt) is None      # parameter gradients
    with torch.no_grad():  # ... are not asked for without autograd
        assert constants(body64(learn=("masses",)), q_ref, dt) is not None
    assert constants(body64(residual=4), q_ref, dt) is None
    three = tm.ArmDynamics(tm.PlanarArm((1.0, 0.8, 0.5)).to(D), masses=(4.0, 2.5, 1.0),
                          servo={"kp": 500.0, "kd": 50.0, "torque_limit": 200.0})
    assert constants(three, q_ref, dt) is None
    assert constants(body64(), q_ref, dt.clone().requires_grad_(True)) is None
    # a subclass that changes the dynamics keeps the generic loop, which calls its methods
    spring = SpringArm(tm.PlanarArm((1.0, 0.8)).to(D))
    torch.testing.assert_close(spring.simulate(q_ref, dt)[0],
                               track(spring, spring.servo, q_ref, dt)[0], rtol=0, atol=0)
    # ... and so does a servo whose law is not JointServo's (here a softer drive)

    class SoftServo(tm.JointServo):
        def torque(self, q, qd, r, rd, gravity):
            return 0.5 * super().torque(q, qd, r, rd, gravity)

    soft = body64(servo=SoftServo(2))
    torch.testing.assert_close(soft.simulate(q_ref, dt)[0], track(soft, soft.servo, q_ref, dt)[0],
                               rtol=0, atol=0)
    assert not torch.allclose(soft.simulate(q_ref, dt)[0], body64().simulate(q_ref, dt)[0])


def test_a_list_start_state_keeps_the_reference_precision():
    # q0 / qd0 given as plain lists: taken in q_ref's dtype (float64), not via float32
    body = body64()
    refs, _ = _references(7)
    start = [0.1234567890123, -0.9876543210987]
    for run in (body.simulate, lambda r, t, **kw: track(body, body.servo, r, t, **kw)):
        q, qd = run(refs[:2], 0.01, q0=start, qd0=[0.3, -0.2])
        exact = run(refs[:2], 0.01, q0=torch.tensor(start, dtype=D),
                    qd0=torch.tensor([0.3, -0.2], dtype=D))
        assert torch.equal(q, exact[0]) and torch.equal(qd, exact[1])
