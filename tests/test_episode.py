"""The differentiable catching episode and gradient practice: gradients against central finite
differences, one reward for the hard and the smooth episode, learning, checkpoints."""

import copy
import math

import pytest
import torch
from torch import nn

import torchmi as tm
from torchmi.tasks.episode import reach_violation, smooth_episode

F64 = torch.float64


class FirstOrderLag(nn.Module):
    """A stand-in body: every joint follows its reference with time constant ``tc`` (exactly
    discretised, ``q_{k+1} = q_k + (1 - exp(-dt / tc)) (q_ref_k - q_k)``), differentiable."""

    def __init__(self, tc: float = 0.03):
        super().__init__()
        self.tc = tc

    def simulate(self, q_ref, dt, q0=None, qd0=None):
        dt = torch.as_tensor(dt, dtype=q_ref.dtype)
        a = (1 - torch.exp(-dt / self.tc))[..., None]                 # (..., 1)
        q = q_ref[..., 0, :] if q0 is None else q0
        out = [q]
        for k in range(q_ref.shape[-2] - 1):
            q = q + a * (q_ref[..., k, :] - q)
            out.append(q)
        q = torch.stack(out, dim=-2)
        return q, torch.gradient(q, dim=-2)[0] / dt[..., None, None]


def _setup(scene: str, seed: int = 0, n: int = 6, body=None):
    g = torch.Generator().manual_seed(seed)
    momp = tm.catching_momp(learn_timing=True).double()
    with torch.no_grad():  # away from zero, so that every block's gradient is generic
        momp.goal_offset.normal_(0.0, 0.02, generator=g)
        momp.log_duration.normal_(0.0, 0.1, generator=g)
        if scene == "outside":  # plans pushed beyond the reach: the reach penalty is active
            momp.goal_offset.add_(torch.tensor([0.0, 0.9], dtype=F64))
    arm = tm.PlanarArm(torch.tensor([1.0, 0.8], dtype=F64))
    obstacles = tm.obstacle_scene() if scene == "obstacle" else []
    task = tm.CatchingTask(arm, tm.BallPhysics(dtype=F64), obstacles=obstacles,
                           preselect=scene == "obstacle")
    if body == "dynamics":  # the two-link rigid body through its servo (fused, own adjoint)
        body = tm.ArmDynamics(arm)
    if body is not None:
        task.body = body
    balls = task.world.throw(n, generator=g)
    return task, momp, balls


def _objective(task, momp, balls, **kw) -> torch.Tensor:
    return smooth_episode(task, momp, balls, **kw).objective


@pytest.mark.parametrize("scene,body", [("open", None), ("obstacle", None), ("outside", None),
                                        ("open", FirstOrderLag()), ("open", "dynamics"),
                                        ("obstacle", "dynamics")])
def test_return_gradient_matches_central_differences(scene, body):
    task, momp, balls = _setup(scene, body=body)
    penalties = {"collision_weight": 1.0, "collision_margin": 0.3, "reach_weight": 10.0}
    ep = smooth_episode(task, momp, balls, **penalties)
    assert int(ep.valid.sum()) >= 3
    if scene == "obstacle":  # the collision penalty is part of what is checked
        pen = tm.collision_penalty(task.arm, ep.info.q, task.obstacles, margin=0.3)
        assert bool((pen[ep.valid] > 0).any())
    if scene == "outside":
        assert bool((reach_violation(task.arm, ep.info.planned)[ep.valid] > 0).any())
    ep.objective.backward()
    g = torch.Generator().manual_seed(1)
    for p, unit in ((momp.primitives.weights, 5.0), (momp.goal_offset, 0.03),
                    (momp.log_duration, 0.05)):
        grad = p.grad.clone()
        assert bool(grad.abs().sum() > 0)
        # a random direction and the coordinate with the largest gradient
        v_rand = torch.randn(p.shape, generator=g, dtype=F64)
        v_max = torch.zeros_like(p).flatten()
        v_max[grad.abs().argmax()] = 1.0
        for v in (v_rand / v_rand.norm(), v_max.view_as(p)):
            h = 1e-5 * unit
            with torch.no_grad():
                p.add_(h * v)
                up = _objective(task, momp, balls, **penalties)
                p.sub_(2 * h * v)
                down = _objective(task, momp, balls, **penalties)
                p.add_(h * v)
            fd = float((up - down).detach()) / (2 * h)
            analytic = float((grad * v).sum())
            assert abs(analytic - fd) <= 1e-4 * abs(fd), (scene, p.shape, analytic, fd)


def test_smooth_and_hard_episode_share_the_reward():
    task, momp, balls = _setup("obstacle", n=40)
    hard, info = task.run(momp, len(balls), balls=balls)
    ep = smooth_episode(task, momp, balls, collision_weight=0.0, reach_weight=0.0)
    assert torch.equal(ep.hard, hard)                      # the same episodes, bit for bit
    ok = ep.valid & ~info.collided & ~info.unreachable
    assert bool(ok.any())
    # where the hard episode does not zero the reward, the smooth one is the same reward
    torch.testing.assert_close(ep.smooth[ok].detach(), hard[ok], rtol=0, atol=0)
    expected = torch.exp(-0.5 * (info.distance[ok] / task.reward_sigma) ** 2)
    torch.testing.assert_close(hard[ok], expected, rtol=0, atol=0)


def test_body_changes_the_executed_hand():
    task, momp, balls = _setup("open")
    _, kin = task.run(momp, len(balls), balls=balls)
    task.body = FirstOrderLag(tc=0.05)
    _, lag = task.run(momp, len(balls), balls=balls)
    c = kin.catchable
    assert bool(((kin.hand - lag.hand)[c].norm(dim=-1) > 1e-4).all())   # a lagging arm
    # the executed joints start on the reference and the hand's path is their FK
    torch.testing.assert_close(lag.q[:, 0], kin.q[:, 0])
    assert bool(((lag.q - kin.q).abs().amax((-1, -2)) > 1e-3).all())


def test_reach_violation_is_zero_inside_and_squared_outside():
    arm = tm.PlanarArm((1.0, 0.8))
    y = torch.tensor([[[1.0, 0.0], [2.0, 0.0], [0.0, 0.1]]])
    expected = (2.0 - 1.8) ** 2 + (0.2 - 0.1) ** 2
    assert math.isclose(float(reach_violation(arm, y)), expected, rel_tol=1e-6)
    assert float(reach_violation(arm, y[:, :1])) == 0.0


@pytest.mark.parametrize("scene", ["open", "obstacle"])
def test_gradient_practice_raises_held_out_success(scene):
    arm = tm.default_arm()
    obstacles = tm.obstacle_scene() if scene == "obstacle" else []
    task = tm.CatchingTask(arm, tm.BallPhysics(), obstacles=obstacles,
                           preselect=scene == "obstacle")
    held_out = task.world.throw(300, generator=torch.Generator().manual_seed(99))
    momp = tm.catching_momp(learn_timing=True)
    before = task.run(momp, 300, balls=held_out)[1].success_rate()
    learner = tm.GradientLearner(momp, lr=0.05)
    task.practice(momp, 150, 10, torch.Generator().manual_seed(0), learner="gradient",
                  gradient=learner)
    after = task.run(momp, 300, balls=held_out)[1].success_rate()
    assert learner.n_steps == 15
    assert after > before + 0.05, (before, after)


def test_gradient_trained_checkpoint_reproduces_rewards(tmp_path):
    # default dtype: tm.load rebuilds modules in torch's default dtype
    task = tm.CatchingTask(tm.default_arm(), tm.BallPhysics(), obstacles=tm.obstacle_scene(),
                           preselect=True)
    momp = tm.catching_momp(learn_timing=True)
    g = torch.Generator().manual_seed(0)
    task.practice(momp, 30, 10, g, learner="hybrid")
    assert float(momp.log_duration.detach().abs().sum()) > 0          # timing was learned
    path = tm.save(momp, tmp_path / "momp.ckpt")
    loaded = tm.load(path)
    assert loaded.learn_timing
    balls = task.world.throw(50, generator=g)
    r1, _ = task.run(momp, len(balls), balls=balls)
    r2, _ = task.run(loaded, len(balls), balls=balls)
    assert torch.equal(r1, r2) and bool((r1 > 0).any())


def test_learner_and_episode_arguments_are_checked():
    task, momp, _ = _setup("open")
    with pytest.raises(ValueError, match="learner"):
        task.practice(momp, 10, learner="adam")
    with pytest.raises(ValueError, match="gradient"):
        task.practice(momp, 10, learner="gradient",
                      gradient=tm.GradientLearner(tm.catching_momp().double()))
    with pytest.raises(ValueError, match="lr"):
        tm.GradientLearner(momp, lr=0.0)
    with pytest.raises(TypeError, match="momp"):
        tm.GradientLearner("momp")
    learner = tm.GradientLearner(momp)
    with pytest.raises(ValueError, match="scalar"):
        learner.step(lambda: momp.goal_offset.sum(-1))
    with pytest.raises(FloatingPointError):
        learner.step(lambda: momp.goal_offset.sum() * float("nan"))


def test_mental_training_with_each_learner():
    task = tm.CatchingTask(tm.default_arm(), tm.BallPhysics())
    for learner in ("gradient", "hybrid"):
        mt = tm.MentalTraining(task, tm.catching_momp(), eta=10, chi=20, cycles=1, n_eval=50,
                               fit_iter=3, learner=learner, gradient={"lr": 0.05})
        hist = mt.run(seed=0)
        assert hist.column("imagined_throws") == [20]
        assert mt.gradient.n_steps == 2                      # two imagined batches of ten
    assert tm.MentalTraining(task, tm.catching_momp(), n_eval=10).gradient is None   # PoWER
    with pytest.raises(ValueError, match="physical_learner"):
        tm.MentalTraining(task, tm.catching_momp(), physical_learner="sgd")
    with pytest.raises(ValueError, match="gradient"):
        tm.MentalTraining(task, tm.catching_momp(), learner="gradient",
                          gradient=tm.GradientLearner(tm.catching_momp()))


def test_no_gradient_reaches_a_world_model_predictor():
    physics = tm.BallPhysics()
    flights = physics.throw(10, generator=torch.Generator().manual_seed(0))
    wm = tm.WorldModel("graybox", seed=0).fit(flights, n_iter=3)
    wm.zero_grad(set_to_none=True)                     # the fit leaves its last gradients
    task = tm.CatchingTask(tm.default_arm(), physics, predictor=wm)
    momp = tm.catching_momp()
    ep = smooth_episode(task, momp, physics.throw(10, generator=torch.Generator().manual_seed(1)))
    ep.objective.backward()
    assert momp.goal_offset.grad is not None
    assert all(p.grad is None for p in wm.parameters())


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_each_optimizer_raises_the_smooth_return(optimizer):
    task, momp, balls = _setup("obstacle", n=30)
    before = float(smooth_episode(task, momp, balls).objective.detach())
    learner = tm.GradientLearner(momp, optimizer=optimizer, steps=5,
                                 lr=0.05 if optimizer == "adam" else 1.0)
    out = learner.step(lambda: smooth_episode(task, momp, balls).objective)
    after = float(smooth_episode(task, momp, balls).objective.detach())
    assert out["objective"] == pytest.approx(before)
    assert 1 <= learner.n_steps <= 5
    assert after > before, (optimizer, before, after)
    with pytest.raises(ValueError, match="optimizer"):
        tm.GradientLearner(momp, optimizer="sgd")


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_power_update_keeps_a_gradient_step(optimizer):
    # PoWER's update is the reward-weighted mean of its stored absolute parameters; a gradient
    # step between two updates (hybrid practice; imagined gradient trials before physical PoWER
    # ones) must survive the next update: update(after the step) = update(without it) + step.
    g = torch.Generator().manual_seed(0)
    momp = tm.catching_momp(learn_timing=True).double()
    x = momp.stimuli[torch.randint(momp.n_primitives, (30,), generator=g)]
    momp.update(x, momp.explore(x, generator=g), torch.rand(30, generator=g, dtype=F64))
    untouched = copy.deepcopy(momp)
    target = momp.theta().detach() + torch.randn(momp.theta().shape, generator=g, dtype=F64)
    learner = tm.GradientLearner(momp, lr=0.1, steps=3, optimizer=optimizer)
    learner.step(lambda: -(momp.theta() - target).square().sum())
    step = (momp.theta() - untouched.theta()).detach()
    assert bool((step.abs() > 0).any())
    new, _, ok = momp.power.update(momp.theta().detach())
    ref, _, _ = untouched.power.update(untouched.theta().detach())
    assert bool(ok.all())
    torch.testing.assert_close(new, ref + step)
    with pytest.raises(ValueError, match="delta"):
        momp.power.shift(torch.zeros(2, 3))
