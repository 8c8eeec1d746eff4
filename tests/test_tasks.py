"""The catching task: geometry, reward, determinism, pre-selection and learning."""

import pytest
import torch

import torchmi as tm
from torchmi.errors import NonFiniteError
from torchmi.robot import collides, path_length


@pytest.fixture(scope="module")
def momp():
    return tm.catching_momp().double()


@pytest.fixture(scope="module")
def arm():
    return tm.PlanarArm(torch.tensor([1.0, 0.8], dtype=torch.float64))


def _exact_world():
    """Drag-free, noise-free throws: the parabola fitted to the first samples is exact."""
    return tm.BallPhysics(drag=0.0, noise_std=0.0, dtype=torch.float64)


def test_prediction_matches_true_crossing_in_a_drag_free_world(momp, arm):
    task = tm.CatchingTask(arm, _exact_world())
    balls = task.world.throw(50, generator=torch.Generator().manual_seed(0))
    p_pred, t_pred, ok = task.predict_catch(balls)
    p_true, t_true, catchable = task.true_catch(balls)
    assert bool(catchable.float().mean() > 0.8)
    both = ok & catchable
    # only the interpolation of the sampled flight separates the two crossings
    torch.testing.assert_close(p_pred[both], p_true[both], atol=2e-4, rtol=0)
    torch.testing.assert_close(t_pred[both], t_true[both], atol=2e-4, rtol=0)
    # the true crossing lies on the plane y = 0 and in the arm's reachable annulus
    r = p_true[catchable].norm(dim=-1)
    assert bool((r >= 0.2).all() and (r <= 1.8).all())


def test_gated_goal_is_the_predicted_catch_point(momp, arm):
    task = tm.CatchingTask(arm, _exact_world())
    reward, info = task.run(momp, 40, generator=torch.Generator().manual_seed(1))
    c = info.catchable & ~info.unreachable
    torch.testing.assert_close(info.stimulus[c], info.predicted_point[c])
    # the movement converges on the goal (zero learned offsets: the predicted point itself)
    torch.testing.assert_close(info.movement[c, -1], info.predicted_point[c], atol=1e-3, rtol=0)
    # with an exact prediction the hand meets the ball: near-perfect catches
    assert float(reward[c].min()) > 0.9
    assert float(info.distance[c].max()) < 0.02


def test_reward_is_one_at_zero_distance_and_decreases(momp, arm):
    task = tm.CatchingTask(arm, _exact_world(), reward_sigma=0.05)
    balls = task.world.throw(30, generator=torch.Generator().manual_seed(2))
    r0, info0 = task.run(momp, 30, balls=balls)
    c = info0.catchable & ~info0.unreachable
    expected = torch.exp(-0.5 * (info0.distance[c] / 0.05) ** 2)
    torch.testing.assert_close(r0[c], expected)
    # shifting every goal further from the ball lowers every reward
    momp2 = tm.MoMP(**momp.config()).double()
    momp2.load_state_dict(momp.state_dict())
    rewards = []
    for shift in (0.0, 0.03, 0.06, 0.12):
        momp2.goal_offset.data[:] = torch.tensor([shift, 0.0], dtype=torch.float64)
        r, info = task.run(momp2, 30, balls=balls)
        rewards.append(r[c])
    for a, b in zip(rewards, rewards[1:], strict=False):
        assert bool((b < a).all())


def test_collision_gives_zero_reward(momp, arm):
    task = tm.CatchingTask(arm, _exact_world(), obstacles=tm.obstacle_scene())
    reward, info = task.run(momp, 60, generator=torch.Generator().manual_seed(3))
    hit, free = info.catchable & info.collided, info.catchable & ~info.collided
    assert bool(hit.any()) and bool(free.any())
    assert bool((reward[hit] == 0).all())
    assert bool((reward[free & ~info.unreachable] > 0.9).all())    # exact world: caught
    # the same throws without the obstacle are caught
    open_task = tm.CatchingTask(arm, _exact_world())
    r_open, _ = open_task.run(momp, 60, balls=info.balls)
    assert bool((r_open[hit & ~info.unreachable] > 0.9).all())


def test_uncatchable_throws_are_reported_not_scored():
    arm = tm.PlanarArm((1.0, 0.8))
    far = tm.world.AimedRelease(radius_range=(2.5, 3.0))      # aimed beyond the reach
    task = tm.CatchingTask(arm, tm.BallPhysics(release=far))
    reward, info = task.run(tm.catching_momp(), 20, generator=torch.Generator().manual_seed(4))
    assert not bool(info.catchable.any())
    assert bool((reward == 0).all())
    assert info.success_rate() != info.success_rate()      # NaN: nothing to score


def test_same_seed_same_episodes(momp, arm):
    task = tm.CatchingTask(arm, tm.BallPhysics(dtype=torch.float64))
    r1, i1 = task.run(momp, 25, generator=torch.Generator().manual_seed(7), explore=True)
    r2, i2 = task.run(momp, 25, generator=torch.Generator().manual_seed(7), explore=True)
    assert torch.equal(r1, r2) and torch.equal(i1.eps, i2.eps)
    r3, _ = task.run(momp, 25, generator=torch.Generator().manual_seed(8), explore=True)
    assert not torch.equal(r1, r3)


def test_preselection_never_chooses_a_colliding_primitive(momp, arm):
    task = tm.CatchingTask(arm, tm.BallPhysics(dtype=torch.float64),
                           obstacles=tm.obstacle_scene(), preselect=True)
    balls = task.world.throw(200, generator=torch.Generator().manual_seed(5))
    reward, info = task.run(momp, 200, balls=balls)
    # the same candidates, rolled out independently through the public API
    plan = momp.plan(info.stimulus, task.rest.double(), info.stimulus,
                     torch.tensor(1.0, dtype=torch.float64), n_steps=info.movement.shape[1],
                     dt=task.phase_step)
    cand = plan.primitives.y                                           # (n, K, T, 2)
    reach = arm.reachable(cand).all(-1)
    hit = collides(arm, arm.follow(task._into_reach(cand)), task.obstacles)
    free = reach & ~hit
    has_free = free.any(-1)
    assert bool(has_free.any()) and bool((~has_free).any())           # the scene matters
    rows = torch.arange(len(balls))[has_free]
    chosen = info.chosen[has_free]
    assert bool(free[rows, chosen].all())
    length = torch.where(free, path_length(cand), torch.full_like(free, float("inf"),
                                                                  dtype=torch.float64))
    torch.testing.assert_close(length[rows, chosen], length[has_free].min(-1).values)
    assert not bool(info.collided[has_free].any())
    assert bool((info.chosen[~has_free] == -1).all())


def test_physical_practice_improves_success():
    arm = tm.default_arm()
    world = tm.BallPhysics()
    task = tm.CatchingTask(arm, world)
    momp = tm.catching_momp()
    held_out = world.throw(300, generator=torch.Generator().manual_seed(100))
    before = task.run(momp, 300, balls=held_out)[1].success_rate()
    stats = task.practice(momp, 100, batch_size=10, generator=torch.Generator().manual_seed(1))
    after = task.run(momp, 300, balls=held_out)[1].success_rate()
    assert sum(s["trials"] for s in stats) == 100
    assert after > before + 0.05, (before, after)


def test_goal_variations_are_used_only_when_the_exact_goal_is_blocked(momp, arm):
    world = tm.BallPhysics(dtype=torch.float64)
    balls = world.throw(150, generator=torch.Generator().manual_seed(6))
    exact = tm.CatchingTask(arm, world, obstacles=tm.obstacle_scene(), preselect=True)
    varied = tm.CatchingTask(arm, world, obstacles=tm.obstacle_scene(), preselect=True,
                             goal_variations=8, variation_radius=0.03)
    _, i0 = exact.run(momp, 150, balls=balls)
    r1, i1 = varied.run(momp, 150, balls=balls)
    had_free = i0.chosen >= 0
    # wherever a primitive reached the exact goal freely, the same choice is made
    assert torch.equal(i1.chosen[had_free], i0.chosen[had_free])
    assert bool((i1.variation[had_free] == 0).all())
    # some blocked throws are rescued by a goal 3 cm off, and never by a colliding movement
    rescued = ~had_free & (i1.chosen >= 0)
    assert bool(rescued.any())
    assert bool((i1.variation[rescued] > 0).all())
    assert not bool(i1.collided[i1.chosen >= 0].any())
    off = (i1.movement[rescued, -1] - i1.predicted_point[rescued]).norm(dim=-1)
    torch.testing.assert_close(off, torch.full_like(off, 0.03), atol=2e-3, rtol=0)



@pytest.fixture(scope="module")
def fitted_world_model():
    """A graybox world model briefly fitted to 8 throws (float64; a float32 copy by dtype)."""
    world = tm.BallPhysics(dtype=torch.float64)
    return tm.WorldModel(seed=0).double().fit(world.throw(8, generator=torch.Generator()
                                                          .manual_seed(0)), n_iter=3,
                                              n_physics=3)


@pytest.mark.parametrize("body", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_an_episode_does_not_depend_on_the_batch_around_it(fitted_world_model, dtype, body):
    # A distributed practice runs each rank's block of a batch's episodes (ShardedCatchingTask)
    # and must equal the one-process run bit for bit: every block of a batch, of any size and
    # anywhere, gives the batch's rows exactly, through world-model perception, exploration,
    # the gated plan, IK, the arm body's execution (each episode on its own substeps) and
    # reward (CPU BLAS and atan2 kernels round by batch size otherwise)
    from torchmi._rowwise import batch_invariant
    from torchmi.training.experiments import catching_setting
    from torchmi.training.lightning import _PresetExploration

    wm = tm.WorldModel(**fitted_world_model.config()).to(dtype)
    wm.load_state_dict(fitted_world_model.state_dict())
    task = catching_setting(body=body, physics={"dtype": dtype}, predictor=wm)
    momp = tm.catching_momp().to(dtype)
    g = torch.Generator().manual_seed(1)
    n = 9
    balls = task.world.throw(n, generator=g)
    noise = torch.randn(n, momp.n_params, generator=g, dtype=dtype)

    def episodes(rows: slice) -> dict:
        with batch_invariant():  # as CatchingTask.practice runs them
            reward, info = task.run(_PresetExploration(momp, noise[rows]),
                                    rows.stop - rows.start, balls=balls[rows], explore=True)
        return {"reward": reward, **{k: v for k, v in vars(info).items()
                                     if isinstance(v, torch.Tensor) and v.ndim}}

    whole = episodes(slice(0, n))
    assert bool(whole["catchable"].any())
    for rows in (slice(0, 1), slice(4, 5), slice(8, 9), slice(1, 3), slice(6, 8), slice(3, 7)):
        for key, value in episodes(rows).items():
            assert torch.equal(value.nan_to_num(), whole[key][rows].nan_to_num()), (key, rows)


def test_a_diverging_body_execution_raises_instead_of_missing():
    # an explicit servo loop far past its stability limit (stiff gains, 20 ms steps) gives
    # NaN joints: the episode must say so, not score a silent miss
    arm = tm.default_arm()
    stiff = {"kp": (1e6, 1e6), "kd": (1e3, 1e3), "control_dt": 0.02, "torque_limit": 1e9}
    task = tm.CatchingTask(arm, tm.BallPhysics(dtype=torch.float64),
                           body=tm.ArmDynamics(arm, servo=stiff))
    momp = tm.catching_momp().double()
    with pytest.raises(NonFiniteError, match="body: the execution of 3 of 3 episode"):
        task.run(momp, 3, generator=torch.Generator().manual_seed(0))
    stable = tm.CatchingTask(arm, tm.BallPhysics(dtype=torch.float64), body=tm.ArmDynamics(arm))
    _, info = stable.run(momp, 3, generator=torch.Generator().manual_seed(0))
    assert bool(torch.isfinite(info.q).all())
