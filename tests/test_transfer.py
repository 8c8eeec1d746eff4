"""Skill records, the skill database and transfer between the planar arm and the iiwa (#20)."""

from __future__ import annotations

import copy

import pytest
import torch

import torchmi as tm
from torchmi.world.physics import AimedRelease

F64 = torch.float64


@pytest.fixture(scope="module")
def planar_task():
    return tm.CatchingTask(tm.default_arm(), tm.BallPhysics(dtype=F64))


@pytest.fixture(scope="module")
def iiwa():
    return tm.SerialArm.iiwa()


@pytest.fixture(scope="module")
def serial_task(iiwa):
    return tm.SerialCatchingTask(iiwa, tm.BallPhysics(release=tm.iiwa_release(), dtype=F64))


@pytest.fixture(scope="module")
def learned(planar_task):
    """A planar skill after two PoWER batches, with a world model (a ballistic one: no fit,
    but its own gravity and drag, so that perceiving through it is not the default)."""
    g = torch.Generator().manual_seed(0)
    momp = tm.catching_momp().to(F64)
    planar_task.practice(momp, 20, batch_size=10, generator=g)
    wm = tm.WorldModel(kind="ballistic", gravity=9.7, drag=0.03).to(F64)
    return momp, wm


def _perturbed(momp: tm.MoMP, seed: int = 0) -> tm.MoMP:
    """Random weights and goal offsets (a skill nobody would get from imitation alone)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        w = momp.primitives.weights
        w.add_(torch.randn(w.shape, generator=g, dtype=w.dtype) * w.abs().mean())
        momp.goal_offset.add_(0.03 * torch.randn(momp.goal_offset.shape, generator=g,
                                                 dtype=w.dtype))
    return momp


# ----------------------------------------------------------------------- record, database
def test_skill_round_trip_reproduces_rewards_exactly(tmp_path, planar_task, learned):
    momp, wm = learned
    body = tm.nominal_body(planar_task.arm).to(F64)
    skill = tm.Skill.from_task(planar_task, momp, wm, body, name="catch", info={"throws": 20})
    path = tm.save(skill, tmp_path / "catch.ckpt")
    back = tm.load(path)
    assert isinstance(back, tm.Skill) and back.robot == skill.robot and back.info == {"throws": 20}
    balls = planar_task.world.throw(30, generator=torch.Generator().manual_seed(5))
    task = tm.CatchingTask(planar_task.arm, planar_task.world, predictor=wm)
    task_back = tm.CatchingTask(planar_task.arm, planar_task.world, predictor=back.world_model)
    r0, _ = task.run(momp, 30, balls=balls)
    r1, _ = task_back.run(back.policy(planar_task), 30, balls=balls)
    assert r0.sum() > 0 and torch.equal(r0, r1)
    # continued learning is identical too: the PoWER memory and exploration state came along
    g0, g1 = (torch.Generator().manual_seed(9) for _ in range(2))
    a, b = copy.deepcopy(momp), back.policy()
    planar_task.practice(a, 10, generator=g0)
    planar_task.practice(b, 10, generator=g1)
    assert torch.equal(a.theta(), b.theta())
    q = torch.rand(5, 10, 2, dtype=F64, generator=torch.Generator().manual_seed(1))
    assert torch.equal(body.simulate(q, 0.02)[0], back.body.simulate(q, 0.02)[0])


def test_database_lists_by_robot_and_task_from_any_directory(tmp_path, monkeypatch,
                                                             planar_task, serial_task, learned):
    db = tm.SkillDatabase(tmp_path / "db")
    monkeypatch.chdir(tmp_path)
    db.add(tm.Skill.from_task(planar_task, learned[0], name="planar"))
    g = torch.Generator().manual_seed(0)
    own = tm.serial_catching_momp(serial_task, serial_task.world.throw(10, generator=g))
    db.add(tm.Skill.from_task(serial_task, own, name="iiwa"))
    (tmp_path / "db" / "junk.ckpt").write_bytes(b"not a checkpoint")
    other = tmp_path / "elsewhere"
    other.mkdir()
    monkeypatch.chdir(other)                                 # a relative root was resolved
    assert db.names() == ["iiwa", "junk", "planar"]
    assert [s["name"] for s in db.list()] == ["iiwa", "planar"]          # junk skipped
    assert [s["name"] for s in db.list(kind="serial")] == ["iiwa"]
    assert [s["name"] for s in db.list(robot="lbr_iiwa", dim=3)] == ["iiwa"]
    assert db.list(task="juggling") == []
    assert [s["name"] for s in db.find(planar_task)] == ["planar"]
    s = db.list(kind="planar")[0]
    assert s["dof"] == 2 and s["n_primitives"] == 9 and s["dim"] == 2
    assert torch.equal(db.load("planar").momp.theta(), learned[0].theta())
    with pytest.raises(FileExistsError, match="name"):
        db.add(tm.Skill.from_task(planar_task, learned[0], name="planar"))
    with pytest.raises(KeyError, match="name"):
        db.load("missing")
    with pytest.raises(ValueError, match="name"):
        db.load("../escape")


def test_incompatible_skill_is_refused(planar_task, serial_task, learned):
    skill = tm.Skill.from_task(planar_task, learned[0])
    with pytest.raises(ValueError, match="task: .*planar-2link.*lbr_iiwa.*transfer_skill"):
        skill.policy(serial_task)
    with pytest.raises(ValueError, match="task: the skill already is for a planar robot"):
        tm.transfer_skill(skill, planar_task)
    with pytest.raises(TypeError, match="task"):
        skill.check_task("catching")
    with pytest.raises(ValueError, match="robot"):         # a 2-D MoMP described as 3-D
        tm.Skill(learned[0], tm.describe_robot(serial_task), tm.describe_task(serial_task))
    with pytest.raises(TypeError, match="skill"):
        tm.SkillDatabase("x").add(learned[0])


# ------------------------------------------------------------------------------ mapping
def test_frame_between_the_robots(planar_task, serial_task):
    frame = tm.TaskFrame.between(planar_task, serial_task)
    base = planar_task.arm.base.to(F64)
    assert torch.allclose(frame.embed(base), serial_task.shoulder, atol=1e-12)
    p = torch.rand(7, 2, dtype=F64)
    assert torch.allclose(frame.project(frame.embed(p)), p, atol=1e-12)
    # distances scale by the ratio of the outer reaches, and the plane stays vertical (y = 0)
    d2 = (p[:, None] - p).norm(dim=-1)
    d3 = (frame.embed(p)[:, None] - frame.embed(p)).norm(dim=-1)
    assert torch.allclose(d3, d2 * serial_task.r_max / planar_task.arm.reach[1], atol=1e-6)
    assert torch.all(frame.embed(p)[:, 1].abs() < 1e-12)
    with pytest.raises(ValueError, match="axes"):
        tm.TaskFrame(torch.zeros(3), torch.ones(3, 2), 1.0)
    with pytest.raises(ValueError, match="planar"):
        tm.TaskFrame.between(serial_task, planar_task)


@pytest.mark.parametrize("rotate", [False, True])
def test_embedded_plan_is_the_embedded_planar_plan(planar_task, serial_task, rotate):
    """Independent truth: the embedding applied to the planar MoMP's own plan."""
    axes = None
    if rotate:  # a plane tilted about world z and x: feature-scaled shapes map exactly anyway
        a = torch.tensor(0.4, dtype=F64)
        b = torch.tensor(0.3, dtype=F64)
        rz = torch.tensor([[a.cos(), -a.sin(), 0], [a.sin(), a.cos(), 0], [0, 0, 1]], dtype=F64)
        rx = torch.tensor([[1, 0, 0], [0, b.cos(), -b.sin()], [0, b.sin(), b.cos()]], dtype=F64)
        axes = rz @ rx @ torch.tensor([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]], dtype=F64)
    frame = tm.TaskFrame.between(planar_task, serial_task, axes=axes)
    planar = _perturbed(tm.catching_momp().to(F64))
    mapped = tm.map_momp(planar, frame, "embed")
    x = torch.tensor([[0.5, 0.9], [-0.7, 0.6], [0.1, 1.4], [1.0, 0.2]], dtype=F64)
    rest = planar_task.rest.to(F64)
    one = torch.ones((), dtype=F64)
    p2 = planar.plan(x, rest, x, one, n_steps=61, dt=0.02)
    p3 = mapped.plan(frame.embed(x), frame.embed(rest), frame.embed(x), one, n_steps=61, dt=0.02)
    assert torch.allclose(p3.movement.y, frame.embed(p2.movement.y), atol=1e-12, rtol=0)
    assert torch.allclose(p3.gate, p2.gate, atol=1e-12)
    back = tm.map_momp(mapped, frame, "project")          # and back onto the plane
    pb = back.plan(x, rest, x, one, n_steps=61, dt=0.02)
    assert torch.allclose(pb.movement.y, p2.movement.y, atol=1e-12, rtol=0)


def test_iiwa_task_plans_the_embedded_planar_path(iiwa, planar_task):
    """On the iiwa task itself: balls thrown in the plane y = 0 are intercepted in it, and the
    hand path the task plans with the transferred skill is the embedded planar plan."""
    release = AimedRelease(x_range=(2.5, 3.0), y_range=(0.0, 0.0), radius_range=(0.45, 0.7),
                           angle_range_deg=(40.0, 80.0))
    world = tm.BallPhysics(release=release, noise_std=0.0, dtype=F64)
    task = tm.SerialCatchingTask(iiwa, world)
    skill = tm.Skill.from_task(planar_task, _perturbed(tm.catching_momp().to(F64)))
    moved = tm.transfer_skill(skill, task)
    assert moved.robot["name"] == "lbr_iiwa" and moved.info["direction"] == "embed"
    frame = tm.TaskFrame(**moved.info["frame"])
    _, info = task.run(moved.policy(task), 6, generator=torch.Generator().manual_seed(2))
    aimed = (info.stimulus - task.rest).norm(dim=-1) > 0.05        # an interception predicted
    assert aimed.sum() >= 3 and torch.all(info.stimulus[:, 1].abs() < 1e-6)
    goal = frame.project(info.stimulus)
    T = info.movement.shape[1]
    one = torch.ones((), dtype=F64)
    with torch.no_grad():
        truth = skill.momp.plan(goal, frame.project(task.rest), goal, one, n_steps=T,
                                dt=task.phase_step).movement.y
    # the iiwa's rest flange is 6e-8 m off the plane: that is all that separates the two
    assert float((info.movement - frame.embed(truth)).abs().max()) < 1e-6


def test_iiwa_skill_projects_onto_the_plane(serial_task, planar_task):
    g = torch.Generator().manual_seed(0)
    own = _perturbed(tm.serial_catching_momp(serial_task, serial_task.world.throw(10,
                                                                                 generator=g)))
    skill = tm.Skill.from_task(serial_task, own)
    moved = tm.transfer_skill(skill, planar_task)
    frame = tm.TaskFrame(**moved.info["frame"])
    planar = moved.policy(planar_task)
    # every primitive is the projection of the iiwa's, for any 3-D start and goal
    goal = serial_task.rest + torch.rand(5, 3, dtype=F64, generator=g) * 0.4
    one = torch.ones((), dtype=F64)
    r3 = own.rollouts(serial_task.rest, goal, one, n_steps=31, dt=0.04).y
    r2 = planar.rollouts(frame.project(serial_task.rest), frame.project(goal), one, n_steps=31,
                         dt=0.04).y
    assert torch.allclose(r2, frame.project(r3), atol=1e-12, rtol=0)
    assert torch.allclose(planar.goal_offset, own.goal_offset @ frame.linear("project")[0].T)
    reward, _ = planar_task.run(planar, 20, generator=g)             # the planar task runs it
    assert reward.shape == (20,)


def test_transfer_refuses_maps_that_are_not_exact(serial_task, planar_task):
    g = torch.Generator().manual_seed(0)
    own = tm.serial_catching_momp(serial_task, serial_task.world.throw(10, generator=g))
    a = torch.tensor(0.3, dtype=F64)
    tilted = torch.tensor([[a.cos(), 0.0], [a.sin(), 0.0], [0.0, 1.0]], dtype=F64)
    frame = tm.TaskFrame.between(planar_task, serial_task, axes=tilted)
    with pytest.raises(ValueError, match="L: primitives without feature scaling"):
        tm.map_momp(own, frame, "project")
    with pytest.raises(ValueError, match="momp: expected 2-D primitives"):
        tm.map_momp(own, frame, "embed")
    planar = tm.catching_momp().to(F64)
    planar.fit_gate(planar.stimuli, torch.zeros(9, 1, dtype=F64), n_iter=1)
    with pytest.raises(ValueError, match="momp: a fitted MoE gate"):
        tm.map_momp(planar, frame, "embed")
    with pytest.raises(ValueError, match="direction"):
        frame.linear("sideways")
    # a feature-scaled 3-D skill whose demonstrations leave the plane cannot be projected
    dmp = tm.DMP(3, 5, feature_scaling=True, batch_shape=(2,)).to(F64)
    s = torch.linspace(0, 1, 50, dtype=F64)[:, None]
    dmp.imitate(torch.stack([s * torch.tensor([0.3, 0.2, 0.1], dtype=F64)] * 2), dt=0.02)
    fs = tm.MoMP(dmp, torch.zeros(2, 3, dtype=F64), 0.2)
    with pytest.raises(ValueError, match="L: a feature-scaled primitive"):
        tm.map_momp(fs, frame, "project")


def test_experiment_rows_count_throws_to_level():
    from torchmi.training.transfer import summarise_transfer, throws_to_level

    assert throws_to_level([0.1, 0.4, 0.8], 10, 0.5) == 20
    assert throws_to_level([0.1, 0.4], 10, 0.5) is None
    assert throws_to_level([0.6], 10, 0.5) == 0
    rows = [{"direction": "d", "start": "s", "imagery": True, "seed": i, "curve": c,
             "throws": throws_to_level(c, 10, 0.5), "level": 0.5}
            for i, c in enumerate(([0.1, 0.6], [0.3, 0.4]))]
    (s,) = summarise_transfer(rows)
    assert s["throws"] == [10, None] and s["reached"] == "1/2" and s["throws_mean"] == 10
    assert s["mean"] == pytest.approx([0.2, 0.5]) and s["sd"] == pytest.approx([0.1, 0.1])


def test_experiment_checks_its_arguments():
    from torchmi.training.transfer import transfer_experiment

    for kwargs, name in (({"directions": ("sideways",)}, "directions"),
                         ({"directions": "forward"}, "directions"),
                         ({"starts": ("nowhere",)}, "starts"), ({"world": "moon"}, "world")):
        with pytest.raises(ValueError, match=name):
            transfer_experiment(seeds=(), **kwargs)
