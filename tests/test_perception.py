"""Per-throw spin, the spin-aware gray box, known-gravity regression, perception through the model.

Independent truths: the simulator's own spin and catch point, an analytic circular orbit under a
pure Magnus force, the exact parabola, gradcheck of the gray box's dynamics, and the gray box with
the simulator's true parameters (the "true model").
"""

import math

import pytest
import torch

import torchmi as tm
from torchmi.training.experiments import summarise_perception, true_world_model


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ---------------------------------------------------------------- per-throw spin in the world
def test_spin_std_zero_draws_nothing_and_spin_draws_around_the_mean():
    base = tm.BallPhysics(dtype=torch.float64)
    g1, g2 = gen(3), gen(3)
    a = base.throw(6, generator=g1)
    # spin_std=0: the generator stream is release, then capture noise, nothing else
    state0 = base.release.sample(6, base.gravity, generator=g2)
    clean = base.fly(state0)
    noise = torch.randn(clean[..., :3].shape, generator=g2, dtype=torch.float64)
    assert torch.equal(a.pos, clean[..., :3] + base.noise_std * noise)
    assert torch.equal(a.spin, torch.zeros(6, 3, dtype=torch.float64))
    spun = tm.BallPhysics(spin=(0.1, 0.0, -0.2), spin_std=0.3, dtype=torch.float64)
    b = spun.throw(4000, generator=gen(1))
    assert torch.allclose(b.spin.mean(0), torch.tensor([0.1, 0.0, -0.2], dtype=torch.float64),
                          atol=0.02)
    assert torch.allclose(b.spin.std(0), torch.full((3,), 0.3, dtype=torch.float64), atol=0.02)
    # head / indexing keep each throw's spin
    assert torch.equal(b[5:7].spin, b.spin[5:7]) and torch.equal(b.head(0.3).spin, b.spin)


def test_per_throw_spin_flies_like_a_fixed_spin_and_a_pure_magnus_force_circles():
    spun = tm.BallPhysics(spin_std=0.4, noise_std=0.0, dtype=torch.float64)
    b = spun.throw(3, generator=gen(2))
    state0 = torch.cat([b.pos[:, 0], b.vel[:, 0]], -1)
    for i in range(3):
        fixed = tm.BallPhysics(spin=b.spin[i].tolist(), noise_std=0.0, dtype=torch.float64)
        assert torch.allclose(fixed.fly(state0[i])[..., :3], b.pos[i], atol=1e-12)
    # gravity and drag off, spin s perpendicular to v: a circle of radius |v| / |s| at rate |s|
    orbit = tm.BallPhysics(gravity=0.0, drag=0.0, noise_std=0.0, dt=0.01, duration=3.0,
                           dtype=torch.float64)
    s = torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64)
    x0 = torch.tensor([[1.0, 0.0, 0.0, 0.0, 3.0, 0.0]], dtype=torch.float64)
    states = orbit.fly(x0, spin=s)[0]
    r = 3.0 / 2.0
    center = torch.tensor([1.0 - r, 0.0, 0.0], dtype=torch.float64)
    assert torch.allclose((states[:, :3] - center).norm(dim=-1), torch.full((301,), r,
                          dtype=torch.float64), atol=1e-8)
    t = torch.arange(301, dtype=torch.float64) * 0.01
    angle = 2.0 * t
    expect = center + r * torch.stack([angle.cos(), angle.sin(), torch.zeros_like(t)], -1)
    assert torch.allclose(states[:, :3], expect, atol=1e-8)


# ---------------------------------------------------------------- the spin-aware gray box
def _true_model(drag, spin_std, noise, spin=(0.0, 0.0, 0.0)):
    """The gray box with the simulator's parameters: the best any spin estimate can do."""
    return true_world_model(tm.BallPhysics(drag=drag, spin=spin, spin_std=spin_std,
                                           noise_std=noise, dtype=torch.float64))


def test_graybox_dynamics_are_the_simulators_and_pass_gradcheck():
    wm = _true_model(0.05, 0.3, 0.001, spin=(0.1, -0.2, 0.05))
    with torch.no_grad():  # a non-zero residual, so that its gradient is checked too
        wm.residual[2].weight.normal_(0, 0.1, generator=gen(0))
    p = torch.randn(4, 3, dtype=torch.float64, generator=gen(1))
    v = torch.randn(4, 3, dtype=torch.float64, generator=gen(2)) * 3
    w = torch.randn(4, 3, dtype=torch.float64, generator=gen(3))
    # residual-free part against the simulator's acceleration with the same Magnus vectors
    s = wm.magnus_vector(torch.cat([p, v, w], -1))
    assert torch.allclose(s, torch.tensor([0.1, -0.2, 0.05], dtype=torch.float64) + 0.3 * w)
    phys = tm.BallPhysics(drag=0.05, dtype=torch.float64)
    r = wm.residual_scale * wm.residual(torch.cat([p, v], -1))
    assert torch.allclose(wm.acceleration(p, v, w=w) - r, phys.acceleration(p, v, spin=s),
                          atol=1e-12)
    # gradcheck: acceleration in the state, a whole RK4 flight in the state and the physics
    fn = lambda p, v, w: wm.acceleration(p, v, w=w)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (p.requires_grad_(), v.requires_grad_(),
                                         w.requires_grad_()))
    x0 = torch.cat([p, v, w], -1).detach()[:2].requires_grad_()
    assert torch.autograd.gradcheck(lambda x: wm.rollout(x, 6), (x0,))

    g0 = wm.gravity.detach().clone()
    out = wm.rollout(x0.detach(), 6).sum()
    grads = torch.autograd.grad(out, [wm.gravity, wm.raw_drag])
    eps = 1e-6  # central differences of the physics parameters
    for i, (param, grad) in enumerate(zip([wm.gravity, wm.raw_drag], grads, strict=True)):
        for j in range(param.numel()):
            with torch.no_grad():
                param.view(-1)[j] += eps
                up = float(wm.rollout(x0.detach(), 6).sum())
                param.view(-1)[j] -= 2 * eps
                down = float(wm.rollout(x0.detach(), 6).sum())
                param.view(-1)[j] += eps
            assert abs((up - down) / (2 * eps) - float(grad.view(-1)[j])) < 1e-5, (i, j)
    assert torch.allclose(wm.gravity.detach(), g0, atol=1e-12)


@pytest.fixture(scope="module")
def spinning():
    physics = tm.BallPhysics(drag=0.05, spin_std=0.2, noise_std=0.002, dtype=torch.float64)
    train, test = physics.throw(25, generator=gen(0)), physics.throw(150, generator=gen(1))
    wm = tm.WorldModel(seed=0).double().fit(train, n_iter=10, n_physics=10)
    return physics, train, test, wm


def _perpendicular(x, v):
    """Components of ``x`` perpendicular to ``v`` (a spin along v does nothing to the ball)."""
    u = v / v.norm(dim=-1, keepdim=True)
    return x - (x * u).sum(-1, keepdim=True) * u


def test_graybox_recovers_each_throws_spin_and_the_spin_distribution(spinning):
    physics, train, test, wm = spinning
    assert abs(float(wm.magnus) - 0.2) < 0.05           # c_M: the std of the Magnus vectors
    # capture noise from the residual (an upper bound while model error remains)
    assert 0.0016 < math.sqrt(float(wm.noise_var)) < 0.0032
    obs = test.head(0.3)
    state, _ = wm.estimate_state(obs.times, obs.pos, obs.mask)
    assert state.shape == (150, 9)
    v0 = test.vel[:, 0]
    est, true = _perpendicular(wm.magnus_vector(state), v0), _perpendicular(test.spin, v0)
    corr = torch.corrcoef(torch.stack([est.flatten(), true.flatten()]))[0, 1]
    assert corr > 0.9
    # end-point error from 30 % of the flight within 1.5x of the true model's (and far
    # better than the spin-free gray box)
    truth = _true_model(0.05, 0.2, 0.002)

    def end_error(model):
        pred = model.predict(obs.times, obs.pos, test.end_times[:, None], mask=obs.mask)[:, 0]
        return float((pred - test.end_points).norm(dim=-1).median())
    assert end_error(wm) < 1.5 * end_error(truth)
    # the captured throw distribution includes the spin; imagined flights sit on the
    # physical world's 0.01-s grid by default
    mind = tm.Imagination(wm, train)
    assert mind.dt == pytest.approx(physics.dt) and mind.means.shape[-1] == 9
    imagined = mind.throw(2000, generator=gen(5))
    assert torch.allclose(imagined.t[1] - imagined.t[0], torch.tensor(0.01, dtype=torch.float64))
    captured = wm.magnus_vector(mind.release_states(train))
    assert torch.allclose(imagined.spin.std(0), captured.std(0), rtol=0.15)


def test_spin_free_flights_estimate_no_spin():
    physics = tm.BallPhysics(drag=0.03, noise_std=0.001, dtype=torch.float64)
    train = physics.throw(15, generator=gen(7))
    wm = tm.WorldModel(seed=0).double().fit(train, n_iter=10, n_physics=10)
    state, _ = wm.estimate_state(train.times, train.pos, train.mask)
    magnus = wm.magnus_vector(state) - wm.spin_mean
    # |c_M w| ~ 0: the spin part adds under 2 cm/s^2 of acceleration at 5 m/s
    assert float(magnus.norm(dim=-1).max()) * 5 < 0.02 and float(wm.magnus) < 0.01


# ---------------------------------------------------------------- regression under known gravity
def test_known_gravity_regression_is_exact_and_bounded_on_short_noisy_observations():
    physics = tm.BallPhysics(drag=0.0, noise_std=0.0, dtype=torch.float64)
    b = physics.throw(5, generator=gen(0))
    reg = tm.BallRegression(gravity=9.81).double().fit(b.t[:2], b.pos[:, :2])  # two samples
    assert torch.allclose(reg.predict(b.t), b.pos, atol=1e-9)
    assert torch.allclose(reg.velocity(b.t), b.vel, atol=1e-9)
    assert tm.BallRegression(**reg.config()).gravity == [0.0, 0.0, -9.81]
    # three noisy samples 10 ms apart: the free quadratic extrapolates metres off, the
    # known-gravity fit stays bounded by the velocity error
    noisy = tm.BallPhysics(drag=0.02, noise_std=0.003, dtype=torch.float64)
    c = noisy.throw(200, generator=gen(1))
    free = tm.BallRegression().double().fit(c.t[:3], c.pos[:, :3]).predict(c.t[100:101])
    known = tm.BallRegression(gravity=9.81).double().fit(c.t[:3], c.pos[:, :3])
    err_free = (free[:, 0] - c.pos[:, 100]).norm(dim=-1)
    err_known = (known.predict(c.t[100:101])[:, 0] - c.pos[:, 100]).norm(dim=-1)
    assert float(err_free.max()) > 20.0 and float(err_known.max()) < 1.5
    assert float(err_known.median()) < 0.2 * float(err_free.median())
    with pytest.raises(ValueError, match="gravity"):
        tm.BallRegression(gravity=(0.0, float("nan"), 1.0))


def test_a_short_noisy_observation_never_plans_a_far_catch():
    """Three samples with 3 mm noise: whatever the free quadratic extrapolates, the task plans
    a catch only inside the arm's reach (else "no crossing predicted"); the known-gravity fit
    stays within a bounded distance of the true crossing."""
    physics = tm.BallPhysics(drag=0.02, noise_std=0.003)
    balls = physics.throw(300, generator=gen(21))
    arm = tm.default_arm()
    r_min, r_max = arm.reach
    far = {}
    for name, predictor in (("free", "regression"), ("known", tm.BallRegression(gravity=9.81))):
        task = tm.CatchingTask(arm, physics, predictor=predictor, observe_time=0.02)
        point, _, ok = task.predict_catch(balls)
        r = (point - arm.base).norm(dim=-1)
        assert bool(((r >= r_min - 1e-6) & (r <= r_max + 1e-6))[ok].all())
        p_true, _, catchable = task.true_catch(balls)
        err = (point - p_true).norm(dim=-1)[ok & catchable]
        far[name] = (float(err.max()), float((~ok & catchable).float().mean()))
    assert far["known"][0] < 1.5                       # bounded (as the regression's own test)
    # most of the quadratic's guesses fly far off and are refused; the known-gravity fit's not
    assert far["free"][1] > 0.5 and far["known"][1] < 0.1


# ---------------------------------------------------------------- perception in the task
def test_task_perceives_through_a_world_model_and_a_known_gravity_regression():
    physics = tm.BallPhysics(drag=0.0, noise_std=0.0, dtype=torch.float64)
    balls = physics.throw(50, generator=gen(2))
    arm = tm.default_arm().double()
    reg_task = tm.CatchingTask(arm, physics, predictor=tm.BallRegression(gravity=9.81))
    p_true, t_true, catchable = reg_task.true_catch(balls)
    p, t, ok = reg_task.predict_catch(balls)
    assert bool(catchable.any())
    assert torch.allclose(p[catchable], p_true[catchable], atol=1e-3)
    assert torch.allclose(t[catchable], t_true[catchable], atol=1e-3)
    spun = tm.BallPhysics(drag=0.05, spin_std=0.1, noise_std=0.0, dtype=torch.float64)
    balls = spun.throw(50, generator=gen(3))
    wm_task = tm.CatchingTask(arm, spun, predictor=_true_model(0.05, 0.1, 1e-4))
    free_task = tm.CatchingTask(arm, spun)
    p_true, _, catchable = wm_task.true_catch(balls)
    err_wm = (wm_task.predict_catch(balls)[0] - p_true).norm(dim=-1)[catchable]
    err_free = (free_task.predict_catch(balls)[0] - p_true).norm(dim=-1)[catchable]
    assert float(err_wm.median()) < 0.01 < float(err_free.median())
    with pytest.raises(ValueError, match="predictor"):
        tm.CatchingTask(arm, spun, predictor="graybox")


def test_mental_training_perceives_through_its_world_model_after_the_first_capture():
    physics = tm.BallPhysics(drag=0.1)
    task = tm.CatchingTask(tm.default_arm(), physics)

    def run(perception, chi):
        mt = tm.MentalTraining(task, tm.catching_momp(), world_model=tm.WorldModel(seed=0),
                               eta=10, chi=chi, cycles=1, n_eval=100, fit_iter=5,
                               perception=perception)
        assert mt.perceiving(task) is task              # before any capture: the task's own
        rec = mt.run(seed=0).cycles[0]
        return mt, rec
    mt, rec = run("world_model", 0)                     # physical-only practice captures too
    assert mt.model_perceives and mt.perceiving(task).predictor is mt.world_model
    assert task.predictor == "regression"                # the user's task is left alone
    seed, seed_rec = run("regression", 0)
    assert not seed.model_perceives and seed.perceiving(task) is task
    # with drag 0.1 the seed's quadratic misses (issue 12: 33 cm); the model perceives
    assert rec.eval_success > seed_rec.eval_success + 0.3
    with pytest.raises(ValueError, match="perception"):
        tm.MentalTraining(task, tm.catching_momp(), perception="oracle")


def test_perception_summary_reports_mean_and_range_over_seeds():
    rows = [{"drag": 0.1, "spin_std": 0.0, "noise_std": 0.001, "magnus_p90": 0.0, "flights": 10,
             "seed": seed, "predictor": "graybox", "median_error": err, "success": suc,
             "end_error_30": 0.01, "spin_corr": math.nan}
            for seed, err, suc in ((0, 0.01, 0.9), (1, 0.03, 0.7))]
    (s,) = summarise_perception(rows)
    assert s["median_error"] == pytest.approx((0.01, 0.03, 0.02))
    assert s["success"] == pytest.approx((0.7, 0.9, 0.8)) and s["flights"] == 10
    wm = true_world_model(tm.BallPhysics(drag=0.07, spin=(0.0, 0.1, 0.0), spin_std=0.2))
    assert float(wm.magnus) == pytest.approx(0.2) and float(wm.spin_mean[1]) == pytest.approx(0.1)
    drag = float(torch.nn.functional.softplus(wm.raw_drag.detach()))
    assert drag == pytest.approx(0.07, rel=1e-4)


# ---------------------------------------------------------------- perception fast paths
def _spun_model():
    """A gray box with spin, a non-zero mean spin and a non-zero residual (every term acts)."""
    wm = _true_model(0.05, 0.3, 0.002, spin=(0.1, -0.2, 0.05))
    with torch.no_grad():
        wm.residual[2].weight.normal_(0, 0.1, generator=gen(0))
    return wm


def test_chord_sensitivities_are_the_discrete_flights_jacobian():
    wm = _spun_model()
    s = torch.cat([torch.randn(5, 3, dtype=torch.float64, generator=gen(1)),
                   torch.randn(5, 3, dtype=torch.float64, generator=gen(2)) * 3,
                   torch.randn(5, 3, dtype=torch.float64, generator=gen(3))], -1)
    with torch.no_grad():
        out = wm._flights_tangent(s, 9, 8)                         # (B, 10, T, 6)
        held = wm._flights_tangent(s, 6, 8)                        # spin held: 6 columns
    # reference: forward-mode autograd through the RK4 flight of each state alone
    ref = torch.func.jacfwd(lambda x: wm._flights(x, 8, wm.dt))(s)  # (B, T, 6, B, 9)
    ref = torch.stack([ref[i, :, :, i] for i in range(len(s))]).permute(0, 3, 1, 2).detach()
    assert torch.allclose(out[:, 0], wm._flights(s, 8, wm.dt).detach(), rtol=1e-12)
    assert torch.allclose(out[:, 1:], ref, rtol=1e-10, atol=1e-12)
    assert torch.allclose(held[:, 1:], ref[:, :6], rtol=1e-10, atol=1e-12)
    assert float(ref[:, 7:].abs().max()) > 1e-3  # the spin columns act


def test_no_grad_graybox_flight_is_the_autograd_rk4_flight():
    """The no-grad flight (balls along the last axis, tanh as a folded sigmoid, RK4 in
    preallocated buffers: :func:`rk4_into`) against the generic RK4 of the model's derivative
    that training differentiates, with drag, residual, mean and per-throw spin acting."""
    wm = _spun_model()
    s = torch.cat([torch.randn(2, 3, 3, dtype=torch.float64, generator=gen(1)),
                   torch.randn(2, 3, 3, dtype=torch.float64, generator=gen(2)) * 5,
                   torch.randn(2, 3, 3, dtype=torch.float64, generator=gen(3))], -1)
    ref = wm._flights(s, 12, wm.dt).detach()                   # autograd path: generic rk4
    with torch.no_grad():
        fast = wm._flights(s, 12, wm.dt)
        spinless = wm._flights(torch.cat([s[..., :6], torch.zeros_like(s[..., 6:])], -1), 12,
                               wm.dt)
    assert fast.shape == ref.shape == (2, 3, 12, 6)
    assert torch.allclose(fast, ref, rtol=1e-12, atol=1e-12)
    assert float((fast - spinless).abs().max()) > 1e-3        # the per-throw spin acts
    wm32 = tm.WorldModel(**wm.config())
    wm32.load_state_dict(wm.state_dict())
    with torch.no_grad():  # float32 (as perception runs it): within 8 ulps of the largest sample
        fast32 = wm32.float()._flights(s.float(), 12, wm.dt)
    ulp = torch.finfo(torch.float32).eps * float(ref.abs().max())
    assert float((fast32.double() - ref).abs().max()) < 8 * ulp


def test_chord_state_estimate_nearly_minimises_the_map_objective():
    """The chord steps with the exact Jacobian land next to the MAP that Gauss-Newton with
    central differences reaches when iterated to convergence (an independent computation)."""
    wm = _true_model(0.05, 0.1, 0.002)
    balls = tm.BallPhysics(drag=0.05, spin_std=0.1, noise_std=0.002,
                           dtype=torch.float64).throw(60, generator=gen(4)).head(26)
    state, t0 = wm.estimate_state(balls.times, balls.pos, balls.mask)
    tr, w = balls.times - t0[:, None], balls.mask.to(torch.float64)
    best = wm._gauss_newton(state, tr, balls.pos, w, 20)           # chord=False: differences
    steps = wm._steps_for(tr.amax(-1))

    def objective(s):  # the MAP least squares of _gauss_newton, per throw
        fit = tm.world._integrate.hermite(wm._flights(s, steps, wm.dt), wm.dt, tr)
        return (((fit - balls.pos) ** 2).sum(-1) * w).sum(-1) + wm.noise_var * (
            s[:, 6:] ** 2).sum(-1)

    chord, converged = objective(state).detach(), objective(best).detach()
    assert bool((converged <= chord * (1 + 1e-9)).all())  # the reference is the optimum
    assert float(((chord - converged) / converged).max()) < 1e-3


def test_world_model_catch_point_is_the_catch_point_of_its_prediction():
    wm = _spun_model()
    balls = tm.BallPhysics(drag=0.05, spin_std=0.2, noise_std=0.002,
                           dtype=torch.float64).throw(80, generator=gen(5))
    obs = balls.head(26)
    mask = obs.mask.clone()
    mask[::3, :2] = False            # some throws seen later: their own clocks (t0 > 0)
    t_q = torch.arange(0.25, 2.0, 0.005, dtype=torch.float64)
    for plane in ({}, {"base": (0.1, 0.3, 0.5), "normal": (0.2, 1.0, -0.1), "r_max": 1.2},
                  {"base": (0.0, 0.0, 1.8), "normal": (0.0, 0.0, 1.0)},  # some graze it:
                  {"base": (0.0, 2.5, 0.0)}):  # the whole-grid search; the last: never reached
        fast = wm.catch_point(obs.times, obs.pos, t_q, mask=mask, **plane)
        ref = tm.catch_point(t_q, wm.predict(obs.times, obs.pos, t_q, mask=mask), **plane)
        assert torch.equal(fast.crossed, ref.crossed) and torch.equal(fast.reachable,
                                                                      ref.reachable)
        assert 0 < int(ref.crossed.sum()) and (plane.get("base") != (0.0, 2.5, 0.0)
                                               or not bool(ref.crossed.all()))
        assert torch.allclose(fast.point, ref.point, atol=1e-12)
        assert torch.equal(torch.isinf(fast.time), torch.isinf(ref.time))
        assert torch.allclose(fast.time[ref.crossed], ref.time[ref.crossed], atol=1e-12)
        assert torch.allclose(fast.velocity, ref.velocity, atol=1e-9)   # the soft catch's
    with pytest.raises(ValueError, match="t_query"):
        wm.catch_point(obs.times, obs.pos, t_q.flip(0))
    for call in (wm.predict, wm.catch_point):  # no throws: named, not a reduction error
        with pytest.raises(ValueError, match="p_obs: expected at least one throw"):
            call(obs.times[:0], obs.pos[:0], t_q)
    with pytest.raises(ValueError, match="normal"):
        wm.catch_point(obs.times, obs.pos, t_q, normal=(0.0, 0.0, 0.0))


def test_perception_holds_the_folded_layers_for_one_call_only():
    """A call's flights share one folding of the layers (``_layers_held``); a parameter changed
    between calls (an optimiser step) acts on the next call, also after a call that raised."""
    wm = _spun_model()
    obs = tm.BallPhysics(drag=0.05, spin_std=0.2, noise_std=0.002,
                         dtype=torch.float64).throw(12, generator=gen(6)).head(26)
    t_q = torch.arange(0.25, 2.0, 0.005, dtype=torch.float64)
    before = wm.catch_point(obs.times, obs.pos, t_q)
    with pytest.raises(ValueError, match="t_query"):   # raises after the state estimate
        wm.catch_point(obs.times, obs.pos, t_q.flip(0))
    with torch.no_grad():
        wm.gravity.add_(torch.tensor([0.0, 0.3, -0.5], dtype=torch.float64))
        wm.residual[0].bias.add_(0.2)
    fresh = _spun_model()
    fresh.load_state_dict(wm.state_dict())
    for call in (lambda m: m.catch_point(obs.times, obs.pos, t_q),
                 lambda m: m.predict(obs.times, obs.pos, t_q),
                 lambda m: m.estimate_state(obs.times, obs.pos)[0]):
        out, ref = call(wm), call(fresh)
        if isinstance(out, tuple):
            assert bool(out.crossed.any()) and torch.equal(out.crossed, ref.crossed)
            out, ref = out.point, ref.point
        assert torch.equal(out, ref)
    moved = wm.catch_point(obs.times, obs.pos, t_q).point - before.point
    assert float(moved.abs().max()) > 1e-3                # the change acts


@pytest.mark.parametrize("kind", ["ballistic", "ensemble"])
def test_catch_point_of_models_without_a_window_is_the_catch_point_of_their_prediction(kind):
    # kinds with no state-estimation window fly on from the estimated state itself (one sample)
    physics = tm.BallPhysics(noise_std=0.001, dtype=torch.float64)
    wm = tm.WorldModel(kind=kind, seed=0, **({"n_members": 2} if kind == "ensemble" else {}))
    wm = wm.double().fit(physics.throw(10, generator=gen(3)), n_iter=10)
    obs = physics.throw(20, generator=gen(4)).head(26)
    t_q = torch.arange(0.25, 2.0, 0.005, dtype=torch.float64)
    fast = wm.catch_point(obs.times, obs.pos, t_q, mask=obs.mask)
    ref = tm.catch_point(t_q, wm.predict(obs.times, obs.pos, t_q, mask=obs.mask))
    assert bool(ref.crossed.any()) and torch.equal(fast.crossed, ref.crossed)
    assert torch.allclose(fast.point, ref.point, atol=1e-9)
    assert torch.allclose(fast.time[ref.crossed], ref.time[ref.crossed], atol=1e-9)



def test_float32_perception_fast_path_equals_a_fine_float64_reference():
    """The fast path as the catching task runs it (float32; the window not flown again, the
    crossing searched only near the plane) against the same estimate computed the slow way:
    the same chord steps in float64, the flight integrated at dt / 8 and crossed on the whole
    grid. Tolerance 5e-5 m: float32 rounding of the chord's least squares (on the catching
    benchmark's model: 1.2e-5 m max before the fast path, 0.9e-5 m with it)."""
    wm = _spun_model()
    wm32 = tm.WorldModel(**wm.config()).float()
    wm32.load_state_dict(wm.float().state_dict())
    wm.double()
    balls = tm.BallPhysics(drag=0.05, spin_std=0.3, noise_std=0.002).throw(150, generator=gen(7))
    obs, obs64 = balls.head(26), balls.to(torch.float64).head(26)
    t_q = torch.arange(0.25, 2.0, 0.005)
    fast = wm32.catch_point(obs.times, obs.pos, t_q, mask=obs.mask)
    state, _ = wm.estimate_state(obs64.times, obs64.pos, obs64.mask)
    h = wm.dt / 8
    with torch.no_grad():
        flights = wm._flights(state, int(2.0 / h) + 2, h)
    ref = tm.catch_point(t_q.double(), tm.world._integrate.hermite(flights, h, t_q.double()
                                                                   .expand(len(balls), -1)))
    assert torch.equal(fast.crossed, ref.crossed) and torch.equal(fast.reachable, ref.reachable)
    assert int(ref.crossed.sum()) > 100
    err = (fast.point.double() - ref.point).norm(dim=-1)[ref.crossed]
    assert float(err.max()) < 5e-5
    assert float((fast.time.double() - ref.time)[ref.crossed].abs().max()) < 1e-5


def test_catch_bound_is_attained_by_the_true_models_perception_and_bounds_a_regression():
    """Independent truth: Monte Carlo. Throws drawn from the true model's own prior (release
    states, spins w ~ N(0, I)), observed 0.25 s with 2 mm noise, perceived by the true model:
    its mean squared catch-point error equals the linearised Cramér-Rao bound's mean trace within
    the Monte-Carlo spread (the MAP is efficient here), and a worse estimator (the seed's free
    quadratic) stays above it."""
    physics = tm.BallPhysics(drag=0.05, spin_std=0.1, noise_std=0.002, dtype=torch.float64)
    wm = true_world_model(physics)
    g = gen(11)
    n, draws = 150, 8
    state = torch.cat([physics.release.sample(n, physics.gravity, generator=g),
                       torch.randn(n, 3, generator=g, dtype=torch.float64)], -1)
    t_obs = torch.arange(26, dtype=torch.float64) * 0.01
    point, time, cov = wm.catch_bound(state, t_obs, 0.002)
    assert bool(torch.isfinite(time).all())
    with torch.no_grad():
        clean = tm.world._integrate.hermite(wm._flights(state, 50, wm.dt), wm.dt,
                                            t_obs.expand(n, -1))
    t_q = torch.arange(0.25, 2.0, 0.005, dtype=torch.float64)
    err2, reg2 = [], []
    for _ in range(draws):
        obs = clean + 0.002 * torch.randn(clean.shape, generator=g, dtype=torch.float64)
        cp = wm.catch_point(t_obs, obs, t_q, r_min=0.0, r_max=100.0)
        err2.append(((cp.point - point) ** 2).sum(-1))
        quad = tm.BallRegression().fit(t_obs, obs).predict(t_q)
        reg2.append(((tm.catch_point(t_q, quad, r_max=100.0).point - point) ** 2).sum(-1))
    mse, bound = float(torch.stack(err2).mean()), float(cov.diagonal(dim1=-2, dim2=-1).sum(-1)
                                                         .mean())
    assert 0.8 < mse / bound < 1.25
    assert float(torch.stack(reg2).mean()) > 2 * bound
    assert bool((torch.linalg.eigvalsh(cov) > -1e-12).all())      # a covariance
    with pytest.raises(ValueError, match="kind"):
        tm.WorldModel("ballistic").catch_bound(state, t_obs, 0.002)
    with pytest.raises(ValueError, match="noise_std"):
        wm.catch_bound(state, t_obs, -1.0)
