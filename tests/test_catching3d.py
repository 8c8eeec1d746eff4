"""The 3-D catching task with the iiwa: interception, cup orientation, episode bookkeeping."""

from __future__ import annotations

import pytest
import torch

import torchmi as tm
from torchmi.tasks.catching3d import first_inside

F64 = torch.float64


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_first_inside_on_a_straight_flight():
    """A ball along x at 2 m/s, 0.5 m above the centre: it enters the shell r <= 0.8 where
    x^2 + 0.25 = 0.64, i.e. at x = -sqrt(0.39), t = (1.5 - sqrt(0.39)) / 2."""
    t = torch.linspace(0.0, 1.5, 15001, dtype=F64)
    pos = torch.stack([-1.5 + 2.0 * t, torch.zeros_like(t), 0.5 + torch.zeros_like(t)], -1)
    pos = torch.stack([pos, pos + torch.tensor([0.0, 5.0, 0.0], dtype=F64)])   # 2nd: misses
    valid = torch.ones(2, t.numel(), dtype=torch.bool)
    point, time, vel, ok = first_inside(t, pos, valid, torch.zeros(3, dtype=F64), 0.3, 0.8, 0.0)
    assert ok.tolist() == [True, False]
    assert abs(float(time[0]) - (1.5 - 0.39 ** 0.5) / 2) < 1e-4
    torch.testing.assert_close(vel[0], torch.tensor([2.0, 0.0, 0.0], dtype=F64))
    assert abs(float(point[0].norm()) - 0.8) < 1e-3


@pytest.fixture(scope="module")
def setup():
    world = tm.BallPhysics(drag=0.0, noise_std=0.0, release=tm.iiwa_release(), dtype=F64)
    arm = tm.SerialArm.iiwa()
    task = tm.SerialCatchingTask(arm, world)
    momp = tm.serial_catching_momp(task, world.throw(8, generator=gen(1)))
    return world, arm, task, momp


def test_episode_bookkeeping_and_cup_orientation(setup):
    world, arm, task, momp = setup
    balls = world.throw(12, generator=gen(2))
    point, t_pred, axis, ok = task.predict_catch(balls)
    true_point, t_true, catchable = task.true_catch(balls)
    assert bool(ok.all()) and bool(catchable.all())
    # drag-free, noise-free: the regression's prediction is the flight, on a 10 ms grid
    assert float((point - true_point).norm(dim=-1).max()) < 0.05
    assert float((t_pred - t_true).abs().max()) <= 0.0100001
    reward, info = task.run(momp, 12, balls=balls)
    assert reward.shape == (12,) and info.q.shape[-1] == 7 and info.movement.shape[-1] == 3
    k = int(round(1.0 / task.phase_step))
    torch.testing.assert_close(info.hand, arm.fk(info.q[:, k]))
    torch.testing.assert_close(info.true_time, t_pred.clamp_min(task.observe_time +
                                                                task.min_duration))
    # the reward is the Gaussian of the hand-to-ball distance at the interception time, 0 for a
    # plan the IK cannot follow within 1 mm
    gauss = torch.exp(-0.5 * (info.distance / 0.05) ** 2)
    torch.testing.assert_close(reward, torch.where(info.unreachable, 0.0, gauss))
    assert int(info.unreachable.sum()) <= 2
    # the cup faces the incoming ball at the interception (kinematic execution: the IK path)
    cup = arm.pose(info.q[:, k])[:, :3, 2]
    assert float((cup - axis).norm(dim=-1)[~info.unreachable].max()) < 1e-3
    idx = (t_pred / 0.01).round().long()
    v_true = balls.vel[torch.arange(12), idx]
    torch.testing.assert_close(axis, -v_true / v_true.norm(dim=-1, keepdim=True), atol=1e-6,
                               rtol=0)
    # the hand starts at rest and the movement ends at the planned interception point
    torch.testing.assert_close(info.movement[:, 0], task.rest.expand(12, 3))
    lo, hi = arm.joint_limits.unbind(-1)
    assert bool(((info.q >= lo) & (info.q <= hi)).all())


def test_practice_updates_and_bodies(setup):
    world, arm, task, momp = setup
    before = momp.theta().clone()
    stats = task.practice(momp, 10, batch_size=5, generator=gen(3))
    assert len(stats) == 2 and all(s["trials"] == 5 for s in stats)
    assert not torch.equal(before, momp.theta())              # PoWER moved the primitives
    # executing through the torch body: the hand lags the kinematic plan by the servo's delay
    embodied = tm.SerialCatchingTask(arm, world, body=tm.SerialDynamics.iiwa(arm))
    balls = world.throw(4, generator=gen(4))
    _, kin = task.run(momp, 4, balls=balls)
    _, dyn = embodied.run(momp, 4, balls=balls)
    gap = (kin.hand - dyn.hand).norm(dim=-1)
    assert 1e-4 < float(gap.max()) < 0.1
    with pytest.raises(TypeError, match="arm"):
        tm.SerialCatchingTask(tm.PlanarArm(), world)
    with pytest.raises(ValueError, match="r_max"):
        tm.SerialCatchingTask(arm, world, r_min=0.5, r_max=0.4)


def test_float32_body_simulation_executes_like_float64(setup):
    """body_dtype=torch.float32 runs the self-model's servo simulation in single precision: the
    executed joints (returned in float64) match the float64 simulation's to single-precision
    accuracy, not bit for bit, and the catches come out alike; the plan and IK are untouched."""
    world, arm, _, momp = setup
    body = tm.SerialDynamics.iiwa(arm)
    double = tm.SerialCatchingTask(arm, world, body=body)
    single = tm.SerialCatchingTask(arm, world, body=body, body_dtype="float32")
    assert single.body_dtype is torch.float32 and double.body_dtype is None
    balls = world.throw(6, generator=gen(7))
    r64, i64 = double.run(momp, 6, balls=balls)
    r32, i32 = single.run(momp, 6, balls=balls)
    assert i32.q.dtype == F64 and r32.dtype == F64
    torch.testing.assert_close(i32.q_ref, i64.q_ref, rtol=0, atol=0)      # same plan and IK
    gap = float((i32.q - i64.q).abs().max())
    assert 0 < gap < 1e-4                                # float32 ran: rounding, not a drift
    assert torch.equal(i32.success, i64.success)
    torch.testing.assert_close(r32, r64, rtol=0, atol=1e-4)
    with pytest.raises(TypeError, match="body_dtype"):
        tm.SerialCatchingTask(arm, world, body=body, body_dtype=torch.int32)
    with pytest.raises(TypeError, match="body_dtype"):
        tm.SerialCatchingTask(arm, world, body=body, body_dtype="half precision")


def test_mental_training_drives_the_3d_task(setup):
    """MentalTraining's loop (physical trials, capture, imagined trials) runs on the 3-D task
    unchanged: the imagined task flies balls through the learned world model."""
    world, arm, task, _ = setup
    momp = tm.serial_catching_momp(task, world.throw(8, generator=gen(5)))
    hist = tm.MentalTraining(task, momp, eta=10, chi=10, cycles=1, n_eval=10,
                             body_model="truth").run()
    rec = hist.cycles[0]
    assert rec.physical_throws == 10 and rec.imagined_throws == 10
    assert 0.0 <= rec.eval_success <= 1.0 and rec.world_model_error < 0.05


def test_catch_iiwa_config_runs_and_loads(tmp_path, capsys):
    """`torchmi catch --config catch_iiwa` (MuJoCo world) on a tiny budget; tm.load gives the
    trained 3-D MoMP back."""
    pytest.importorskip("mujoco")
    from torchmi import cli

    assert cli.main(["catch", "--config", "catch_iiwa", "--trainer.default_root_dir",
                     str(tmp_path), "--trainer.enable_progress_bar", "false",
                     "--model.init_args.cycles", "1", "--model.init_args.eta", "10",
                     "--model.init_args.chi", "10", "--model.init_args.n_eval", "10",
                     "--model.init_args.fit_iter", "3",
                     "--model.init_args.body_fit_iter", "1"]) == 0
    out = capsys.readouterr().out
    last = tmp_path / "checkpoints" / "catch_iiwa" / "last.ckpt"
    assert last.is_file() and "held-out success" in out
    row = out[out.index("cycle |"):].splitlines()[1].split("|")
    assert int(row[1]) == 10 and int(row[2]) == 10
    momp = tm.load(last)
    assert isinstance(momp, tm.MoMP) and momp.stimuli.shape[-1] == 3


def test_mental_training_fits_the_serial_self_model(setup):
    """body_model='learned' on a SerialArm: the nominal SerialDynamics guess is fitted to the
    physical executions at capture (its latency moving towards the body's 10 ms) and imagined
    trials execute through it (balls imagined in the true world: no world-model fit here)."""
    world, arm, _, _ = setup
    task = tm.SerialCatchingTask(arm, world, body=tm.SerialDynamics.iiwa(arm))
    momp = tm.serial_catching_momp(task, world.throw(8, generator=gen(6)))
    mental = tm.MentalTraining(task, momp, eta=5, chi=5, cycles=1, n_eval=5, batch_size=5,
                               imagined_world=world, body_fit_iter=2, body_fit_samples=16)
    model = mental.body_model
    assert isinstance(model, tm.SerialDynamics) and model is not task.body
    delay = float(model.servo.delay.detach())
    rec = mental.run().cycles[0]
    assert rec.imagined_throws == 5 and 0 < rec.body_model_error < 0.05
    assert abs(float(model.servo.delay.detach()) - 0.01) < abs(delay - 0.01)
