"""tm.MujocoWorld: MuJoCo as an independent physical world for the catching task."""

import sys

import pytest
import torch

import torchmi as tm

pytest.importorskip("mujoco")


def _reach(n=101):
    s = torch.linspace(0, 1, n, dtype=torch.float64)
    blend = 10 * s**3 - 15 * s**4 + 6 * s**5
    return torch.tensor([0.2, 0.6], dtype=torch.float64) + blend[:, None] * torch.tensor(
        [1.2, 0.8], dtype=torch.float64)


@pytest.mark.parametrize("duration", [0.5, 1.0, 2.0])
def test_torch_dynamics_agree_with_mujoco(duration):
    """The same arm and reference in both engines: the executed hand agrees within 2 mm (and
    the joints within 1 mrad), from a slow reach to a fast, torque- and speed-saturated one."""
    arm = tm.PlanarArm((1.0, 0.8)).to(torch.float64)
    body = tm.ArmDynamics(arm)
    world = tm.MujocoWorld(arm, dynamics=body, dtype=torch.float64)
    q_ref = _reach()
    dt = duration / 100   # torch's servo step dt / m equals MuJoCo's 5 ms tick
    q_mj, qd_mj = world.body.simulate(q_ref, dt)
    q_t, qd_t = body.simulate(q_ref, dt)
    assert float((q_mj - q_t).abs().max()) < 1e-3
    assert float((arm.fk(q_mj) - arm.fk(q_t)).norm(dim=-1).max()) < 2e-3
    assert float((qd_mj - qd_t).abs().max()) < 0.05


def test_drag_free_mujoco_flight_matches_torchmi_ballistics():
    world = tm.MujocoWorld(air_density=0.0, air_viscosity=0.0, noise_std=0.0,
                           dtype=torch.float64)
    balls = world.throw(4, generator=torch.Generator().manual_seed(0))
    physics = tm.BallPhysics(drag=0.0, noise_std=0.0, dtype=torch.float64)
    state0 = world.release.sample(4, physics.gravity, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(balls.pos, physics.fly(state0)[..., :3], atol=1e-6, rtol=0)
    assert balls.pos.shape == (4, 151, 3) and balls.t.shape == (151,)


def test_mujoco_drag_slows_the_ball():
    g = torch.Generator().manual_seed(1)
    air = tm.MujocoWorld(noise_std=0.0).throw(8, generator=g)
    vac = tm.MujocoWorld(noise_std=0.0, air_density=0.0, air_viscosity=0.0).throw(
        8, generator=torch.Generator().manual_seed(1))
    assert bool((air.vel[:, -1].norm(dim=-1) < vac.vel[:, -1].norm(dim=-1)).all())


def test_catching_and_mental_training_run_against_mujoco():
    world = tm.MujocoWorld()
    task = tm.CatchingTask(world.arm, world)
    assert task.body is world.body
    reward, info = task.run(tm.catching_momp(), 30, generator=torch.Generator().manual_seed(0))
    assert info.q.shape == info.q_ref.shape and not torch.equal(info.q, info.q_ref)
    assert bool(info.catchable.float().mean() > 0.5)
    mt = tm.MentalTraining(task, tm.catching_momp(), eta=10, chi=10, cycles=1, n_eval=20,
                           body_fit_iter=2)
    rec = mt.run(seed=0).cycles[0]
    assert isinstance(mt.body_model, tm.ArmDynamics) and rec.imagined_throws == 10


def test_clear_error_without_mujoco(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)
    with pytest.raises(ImportError, match=r"torchmi\[mujoco\]"):
        tm.MujocoWorld()
