"""The MuJoCo world of the iiwa: ballistic flights, the servo-driven arm against the torch body."""

from __future__ import annotations

import pytest
import torch

import torchmi as tm
from torchmi.errors import ShapeError

pytest.importorskip("mujoco")
F64 = torch.float64


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def world() -> tm.SerialMujocoWorld:
    return tm.SerialMujocoWorld(dtype=F64)


def test_throws_are_ballistic_without_air_and_shorter_with_it():
    still = tm.SerialMujocoWorld(air_density=0.0, air_viscosity=0.0, noise_std=0.0, dtype=F64)
    balls = still.throw(6, generator=gen(1))
    assert balls.pos.shape == (6, still.n_steps, 3) and balls.t.shape == (still.n_steps,)
    p0, v0 = balls.pos[:, 0], balls.vel[:, 0]
    t = balls.t[:, None]
    exact = p0[:, None] + v0[:, None] * t + 0.5 * still.gravity * t ** 2
    torch.testing.assert_close(balls.pos, exact, atol=1e-9, rtol=0)
    airy = tm.SerialMujocoWorld(noise_std=0.0, dtype=F64).throw(6, generator=gen(1))
    torch.testing.assert_close(airy.pos[:, 0], p0)                 # same releases
    travelled = (airy.pos[:, -1, :2] - p0[:, :2]).norm(dim=-1)
    assert bool((travelled < (balls.pos[:, -1, :2] - p0[:, :2]).norm(dim=-1)).all())
    # the throws pass through the arm's workspace: closest approach to the shoulder < 0.9 m
    shoulder = torch.tensor([0.0, 0.0, 0.36], dtype=F64)
    assert float((airy.pos - shoulder).norm(dim=-1).amin(-1).max()) < 0.9


def test_mujoco_arm_executes_like_the_torch_body(world):
    body = tm.SerialDynamics.iiwa()
    arm = body.arm
    dt, T = 0.01, 61
    t = torch.arange(T, dtype=F64) * dt
    s = ((1 - torch.cos(torch.pi * t / t[-1])) / 2)[:, None]
    q_ref = arm.home + (2 * torch.rand(4, 1, 7, generator=gen(2), dtype=F64) - 1) * 0.6 * s
    q_mj, qd_mj = world.body.simulate(q_ref, dt)
    q_t, qd_t = body.simulate(q_ref, dt)
    assert q_mj.shape == qd_mj.shape == (4, T, 7)
    # same inertials, servo law, armature and limits; MuJoCo's implicitfast vs torchmi's
    # semi-implicit Euler at the same 5 ms step
    assert float((q_mj - q_t).abs().max()) < 3e-3
    assert float((arm.fk(q_mj) - arm.fk(q_t)).norm(dim=-1).max()) < 3e-3
    tracking = (arm.fk(q_mj) - arm.fk(q_ref)).norm(dim=-1)
    assert 1e-3 < float(tracking.max()) < 0.04
    hold = arm.home.expand(2, T, 7)
    torch.testing.assert_close(world.body.simulate(hold, dt)[0], hold, atol=1e-9, rtol=0)
    with pytest.raises(ShapeError, match="q_ref"):
        world.body.simulate(torch.zeros(3, 2, dtype=F64), dt)
    with pytest.raises(ValueError, match="dt"):
        world.body.simulate(q_ref, -0.01)


def test_world_arguments(tmp_path):
    mjcf = tm.robot_path("kuka_iiwa.xml").read_text()
    path = tmp_path / "arm.xml"
    path.write_text(mjcf)
    assert tm.SerialMujocoWorld(mjcf=path).body.n_joints == 7
    with pytest.raises(FileNotFoundError, match="mjcf"):
        tm.SerialMujocoWorld(mjcf=tmp_path / "missing.xml")
    with pytest.raises(ValueError, match="armature"):
        tm.SerialMujocoWorld(armature=[0.1, 0.1])
    with pytest.raises(ValueError, match="ball_timestep"):
        tm.SerialMujocoWorld(dt=0.012, ball_timestep=0.005)
    xml = tm.servo_mjcf(mjcf, tm.JointServo(7, **{k: v for k, v in tm.iiwa_servo().items()}),
                        tm.IIWA_ARMATURE, 0.002, 9.81)
    assert xml.count("<general") == 7 and 'integrator="implicitfast"' in xml
