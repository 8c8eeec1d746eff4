"""torchmi.world: physics, loading, regression, catch points, world models, imagination."""

import math

import pytest
import torch

import torchmi as tm
from torchmi.errors import DataFormatError
from torchmi.world.io import jugglebot_path


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny tensors: intra-op threads only add overhead (and contention on a shared machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ---------------------------------------------------------------- physics
def test_dragfree_matches_parabola():
    ph = tm.BallPhysics(drag=0.0, noise_std=0.0, dtype=torch.float64)
    b = ph.throw(8, generator=gen())
    p0, v0 = b.pos[:, 0], b.vel[:, 0]
    t = b.t[:, None]
    exact = p0[:, None] + v0[:, None] * t + 0.5 * torch.tensor([0, 0, -9.81],
                                                                dtype=torch.float64) * t**2
    assert (b.pos - exact).abs().max() < 1e-9


def test_drag_energy_decreases_and_range_shrinks():
    kw = dict(noise_std=0.0, dtype=torch.float64)
    free = tm.BallPhysics(drag=0.0, **kw).throw(16, generator=gen(3))
    drag = tm.BallPhysics(drag=0.1, **kw).throw(16, generator=gen(3))
    assert torch.equal(free.pos[:, 0], drag.pos[:, 0]) and torch.equal(free.vel[:, 0],
                                                                      drag.vel[:, 0])
    energy = 0.5 * (drag.vel**2).sum(-1) + 9.81 * drag.pos[..., 2]
    assert (energy.diff(dim=-1) < 0).all()
    horiz = lambda b: (b.pos[:, -1, :2] - b.pos[:, 0, :2]).norm(dim=-1)  # noqa: E731
    assert (horiz(drag) < horiz(free)).all()


def test_same_seed_same_throws_and_default_release_reaches_arm():
    ph = tm.BallPhysics()
    a, b = ph.throw(200, generator=gen(7)), ph.throw(200, generator=gen(7))
    assert torch.equal(a.pos, b.pos)
    cp = tm.catch_point(a.t, a.pos)
    assert cp.reachable.float().mean() > 0.9
    assert ((cp.time > 0.5) & (cp.time < 1.2)).all()
    assert (a.t[-1] > cp.time + 0.2).all()  # flights last well past the crossing


# ---------------------------------------------------------------- trajectories / loading
def test_csv_round_trip_missing_frames_and_replay(tmp_path):
    b = tm.BallPhysics(noise_std=0.0, dtype=torch.float64).throw(3, generator=gen())
    mask = b.mask.clone()
    mask[1, 5:9] = False
    b = tm.BallTrajectories(b.t, b.pos, mask)
    b.to_csv(tmp_path / "a.csv")
    c = tm.load_throws(tmp_path / "a.csv", dtype=torch.float64)
    assert c.lengths.tolist() == b.lengths.tolist()
    assert torch.allclose(c.pos[c.mask], b.pos[b.mask], atol=1e-12)
    assert torch.allclose(c.times[c.mask], b.times[b.mask], atol=1e-12)
    # empty cells are missing frames
    text = (tmp_path / "a.csv").read_text().splitlines()
    f = text[3].split(",")
    text[3] = ",".join(f[:2] + ["", "", ""])
    (tmp_path / "b.csv").write_text("\n".join(text))
    d = tm.load_throws(tmp_path / "b.csv")
    assert int(d.lengths.sum()) == int(b.lengths.sum()) - 1 and not bool(d.mask[0, 2])
    r = c.throw(2, generator=gen(1))
    assert isinstance(r, tm.BallTrajectories) and len(r) == 2


def test_malformed_file_names_file_and_line(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("throw,t,x,y,z\n0,0.0,1,2,3\n0,0.1,1,oops,3\n")
    with pytest.raises(DataFormatError, match=r"bad\.csv:3"):
        tm.load_throws(p)
    q = tmp_path / "short.csv"
    q.write_text("throw,t,x,y,z\n0,0.0,1,2\n")
    with pytest.raises(DataFormatError, match=r"short\.csv:2"):
        tm.load_throws(q)


def test_qualisys_tsv_cut_into_arcs_contains_shipped_arcs():
    arcs = tm.load_throws(jugglebot_path("6_throws_minimal_tracking_loss.tsv"))
    ref = tm.jugglebot_throws()
    assert len(ref) == 56 and 4 <= len(arcs) <= 12
    for i in range(6):  # arcs 0-5 of throws.csv were cut from this recording
        d = torch.where(arcs.mask, (arcs.pos - ref.pos[i, 0]).norm(dim=-1), torch.inf)
        assert float(d.min()) < 1e-4
    # every cut arc is a free flight: a parabola fits it to capture noise
    reg = tm.BallRegression().fit(arcs.times, arcs.pos, arcs.mask)
    res = (reg.predict(arcs.times) - arcs.pos).norm(dim=-1)[arcs.mask]
    assert float(res.max()) < 0.05


def test_tsv_arcs_match_shipped_arcs_and_are_parabolic():
    """The cut arcs are the shipped free flights 0-5 (hand push trimmed) and fit one parabola."""
    arcs = tm.load_throws(jugglebot_path("6_throws_minimal_tracking_loss.tsv"),
                          dtype=torch.float64)
    ref = tm.jugglebot_throws(dtype=torch.float64)
    dev, covered = [], []
    for i in range(6):
        p_ref = ref.pos[i][ref.mask[i]]
        # each shipped sample's distance to the nearest sample of every cut arc: (arcs, L_ref)
        d = (arcs.pos[:, :, None] - p_ref).norm(dim=-1).masked_fill(~arcs.mask[..., None], 1.0)
        hit = d.min(1).values < 1e-5
        k = int(hit.sum(1).argmax())  # the cut arc holding this shipped arc
        covered.append(float(hit[k].float().mean()))
        j = d[k].argmin(0)  # sample index in the cut arc of each shipped sample
        dev += [int(j[0]), int(arcs.mask[k].sum()) - 1 - int(j[-1])]  # extra before / after
    dev_t = torch.tensor(dev)
    assert min(covered) >= 0.95
    assert (dev_t.abs() <= 30).all() and float(dev_t.abs().float().median()) <= 10, dev
    # before the fix the arcs started 49-113 frames early (the hand's push passed the test)
    reg = tm.BallRegression(degrees=(2, 2, 2)).fit(arcs.times, arcs.pos, arcs.mask)
    res = (reg.predict(arcs.times) - arcs.pos).norm(dim=-1)
    rms = (res.square() * arcs.mask).sum(1).div(arcs.mask.sum(1)).sqrt()
    assert float(rms.max()) < 0.003
    assert float(res[arcs.mask].max()) < 0.0046  # the cutting tolerance fit_tol, 4.5 mm


def test_head_and_split():
    b = tm.BallPhysics().throw(10, generator=gen())
    h = b.head(0.3)
    assert (h.end_times <= 0.3 * b.end_times + 1e-6).all() and h.pos.shape[1] < b.pos.shape[1]
    a, c = b.split(0.3, generator=gen())
    assert len(a) == 3 and len(c) == 7


# ---------------------------------------------------------------- regression
def test_regression_recovers_parabola_and_catch_error_decreases():
    t = torch.linspace(0, 1, 50, dtype=torch.float64)
    coef = torch.tensor([[0.3, -1.0], [2.0, -3.0], [1.0, 4.0]], dtype=torch.float64)
    pos = torch.stack([coef[0, 0] + coef[0, 1] * t, coef[1, 0] + coef[1, 1] * t,
                       coef[2, 0] + coef[2, 1] * t - 4.905 * t**2], -1)
    reg = tm.BallRegression().fit(t, pos)
    tq = torch.linspace(-1, 3, 7, dtype=torch.float64)
    exact = torch.stack([coef[0, 0] + coef[0, 1] * tq, coef[1, 0] + coef[1, 1] * tq,
                         coef[2, 0] + coef[2, 1] * tq - 4.905 * tq**2], -1)
    assert (reg.predict(tq) - exact).abs().max() < 1e-9
    balls = tm.BallPhysics(noise_std=0.005).throw(100, generator=gen(2))
    truth = tm.catch_point(balls.t, balls.vel * 0 + balls.pos)  # noisy but dense: ~truth
    errs = []
    for k in (15, 35, 60):
        r = tm.BallRegression().fit(balls.t[:k], balls.pos[:, :k])
        cp = tm.catch_point(balls.t, r.predict(balls.t))
        errs.append(float((cp.point - truth.point).norm(dim=-1).mean()))
    assert errs[0] > errs[1] > errs[2]


def test_catch_point_analytic():
    t = torch.linspace(0, 1, 101, dtype=torch.float64)
    pos = torch.stack([torch.full_like(t, 0.5), 2.0 - 4.0 * t, 1.0 + 0 * t], -1)
    cp = tm.catch_point(t, pos[None])
    assert torch.allclose(cp.time, torch.tensor([0.5], dtype=torch.float64))
    assert bool(cp.reachable[0])
    cp2 = tm.catch_point(t, pos[None], r_min=1.5)
    assert not bool(cp2.reachable[0]) and bool(cp2.crossed[0])


def test_regression_config_round_trip():
    b = tm.BallPhysics().throw(4, generator=gen())
    reg = tm.BallRegression(degrees=(2, 1, 2)).fit(b.t[:20], b.pos[:, :20])
    reg2 = tm.BallRegression(**reg.config())
    reg2.load_state_dict(reg.state_dict())
    assert torch.equal(reg.predict(b.t), reg2.predict(b.t))


def test_bad_inputs():
    with pytest.raises(ValueError, match="degrees"):
        tm.BallRegression(degrees=(1, 2))
    with pytest.raises(ValueError, match="kind"):
        tm.WorldModel(kind="magic")
    with pytest.raises(ValueError, match="pos"):
        tm.BallTrajectories(torch.zeros(3), torch.full((1, 3, 3), math.nan))


def test_regression_curves_settings_on_simulated_throws():
    kw = dict(noise_std=0.0, dtype=torch.float64)
    free = tm.BallPhysics(drag=0.0, **kw).throw(12, generator=gen(4))
    out = tm.regression_curves(free, ks=[3, 10, 40], generator=gen(0))
    assert out["last_error"].shape == (3, 3) and out["rmse_per_throw"].shape == (3, 12, 3)
    assert out["count"].tolist() == [12, 12, 12]
    # a noise-free parabola: A is exact from 3 points, and so is C (gravity is shared)
    assert out["last_error"][[0, 2]].max() < 1e-6 and out["rmse"][[0, 2]].max() < 1e-6
    assert (out["last_error"][1] > 1e-3).all()
    drag = tm.BallPhysics(drag=0.1, **kw).throw(12, generator=gen(4))
    out = tm.regression_curves(drag, ks=[5, 15, 40, 80], generator=gen(0))
    a, b = out["last_error"][0], out["last_error"][1]
    assert (a.diff() < 0).all() and (out["rmse"][0].diff() < 0).all()
    assert (b > a).all() and (out["rmse"][1] > out["rmse"][0]).all()
    per_axis = out["last_error_axis"][0]
    assert (per_axis.norm(dim=-1) <= a + 1e-12).all()   # mean |e_d| per axis vs mean |e|


def test_regression_curves_on_real_arcs():
    real = tm.jugglebot_throws(dtype=torch.float64)
    out = tm.regression_curves(real, ks=[3, 5, 20, 100], generator=gen(0))
    short = real.lengths <= 100
    assert int(out["count"][-1]) == int((~short).sum()) and bool(short.any())
    assert out["last_error_per_throw"][:, short, -1].isnan().all()
    a, b, c = out["last_error"]
    assert a[0] > a[-1] and (b > a).all()
    assert (c[:2] < 0.5 * a[:2]).all()    # learned gravity helps most when few points are seen
    with pytest.raises(ValueError, match="ks"):
        tm.regression_curves(real, ks=[2])


def test_estimate_state_recovers_release_state():
    ph = tm.BallPhysics(drag=0.1, noise_std=0.0, dtype=torch.float64)
    b = ph.throw(20, generator=gen(4))
    wm = tm.WorldModel(kind="ballistic", drag=0.1, dt=0.01).double()
    obs = b.head(0.3)
    true = torch.cat([b.pos[:, 0], b.vel[:, 0]], -1)
    s0, _ = wm.estimate_state(obs.times, obs.pos, obs.mask, n_iter=0)
    s3, t0 = wm.estimate_state(obs.times, obs.pos, obs.mask)
    assert (s0 - true).abs().max() > 1e-2 and (s3 - true).abs().max() < 1e-5
    assert torch.equal(t0, torch.zeros(20, dtype=torch.float64))


# ---------------------------------------------------------------- world models
@pytest.fixture(scope="module")
def sim():
    ph = tm.BallPhysics(drag=0.1, noise_std=0.002, dtype=torch.float64)
    return ph.throw(10, generator=gen(0)), ph.throw(100, generator=gen(1))


def end_error(wm, test, frac):
    obs = test.head(frac)
    pred = wm.predict(obs.times, obs.pos, test.end_times[:, None], mask=obs.mask)[:, 0]
    return float((pred - test.end_points).norm(dim=-1).mean())


def test_graybox_beats_dragfree_ballistic(sim):
    train, test = sim
    wm = tm.WorldModel(kind="graybox").double().fit(train)
    base = tm.WorldModel(kind="ballistic", drag=0.0).double()
    assert wm.history.n_iter > 0 and wm.history.rmse[-1] < wm.history.rmse[0]
    assert end_error(wm, test, 0.3) < 0.5 * end_error(base, test, 0.3)
    # the physics part identifies the true drag; predictions nearly as good as the true model
    # (README: within 1 % of the truth on 50 throws; this is 10)
    assert abs(float(torch.nn.functional.softplus(wm.raw_drag.detach())) - 0.1) < 0.001
    truth = tm.WorldModel(kind="ballistic", drag=0.1).double()
    assert end_error(wm, test, 0.3) < 1.5 * end_error(truth, test, 0.3)
    wm2 = tm.WorldModel(**wm.config()).double()
    wm2.load_state_dict(wm.state_dict())
    s0 = torch.cat([test.pos[:3, 0], test.vel[:3, 0]], -1)
    assert torch.equal(wm.rollout(s0, 20), wm2.rollout(s0, 20))


def test_ensemble_beats_dragfree_and_spread_grows_far_away(sim):
    train, test = sim
    train, test = train.to(torch.float32), test.to(torch.float32)
    wm = tm.WorldModel(kind="ensemble", hidden=16, n_members=4)
    wm.fit(train, n_iter=15, generator=gen(0))
    base = tm.WorldModel(kind="ballistic", drag=0.0)
    assert end_error(wm, test, 0.3) < 0.5 * end_error(base, test, 0.3)
    near = torch.cat([test.pos[:20, 0], test.vel[:20, 0]], -1)
    far = near + torch.tensor([3.0, 3.0, 2.0, 6.0, 6.0, 6.0])
    assert wm.spread(far, 5)[:, -1].mean() > 2 * wm.spread(near, 5)[:, -1].mean()
    wm2 = tm.WorldModel(**wm.config())
    wm2.load_state_dict(wm.state_dict())
    assert torch.equal(wm.rollout(near, 10), wm2.rollout(near, 10))


def test_graybox_on_real_arcs_beats_g981_ballistic():
    real = tm.jugglebot_throws(dtype=torch.float64)
    train, test = real.split(0.5, generator=gen(0))
    wm = tm.WorldModel(kind="graybox").double().fit(train)
    base = tm.WorldModel(kind="ballistic", gravity=9.81, drag=0.0).double()
    assert end_error(wm, test, 0.4) < end_error(base, test, 0.4)


# ---------------------------------------------------------------- imagination
def test_imagination_matches_captured_distribution_and_round_trips(sim):
    train, test = sim
    wm = tm.WorldModel(kind="ballistic", drag=0.1).double()
    mind = tm.Imagination(wm, test, n_components=1)
    captured = mind.release_states(test)
    imagined = mind.throw(20000, generator=gen(5))
    assert isinstance(imagined, tm.BallTrajectories) and imagined.pos.shape[0] == 20000
    x = torch.cat([imagined.pos[:, 0], imagined.vel[:, 0]], -1)
    sd = captured.std(0)
    assert ((x.mean(0) - captured.mean(0)).abs() < 4 * sd / math.sqrt(20000) + 1e-9).all()
    rel = (torch.cov(x.T) - torch.cov(captured.T)).abs() / (sd[:, None] * sd[None])
    assert rel.max() < 0.05
    mind2 = tm.Imagination(**mind.config())
    mind2.double().load_state_dict(mind.state_dict())
    assert torch.equal(mind.throw(5, generator=gen(1)).pos, mind2.throw(5, generator=gen(1)).pos)
    wide = tm.Imagination(wm, test, n_components=2, widen=2.0)
    xw = wide.sample_release(5000, generator=gen(2))
    assert (xw.std(0) > 1.5 * sd).all()


def test_diverging_fit_restores_the_best_iterate_and_reports_it():
    balls = tm.BallPhysics(drag=0.05).throw(10, generator=torch.Generator().manual_seed(0))
    wm = tm.WorldModel("graybox")
    wm.fit(balls, n_iter=20, lr=1e8)                   # absurd step size: L-BFGS blows up
    assert any("diverged" in e for e in wm.history.events)
    assert all(bool(torch.isfinite(p).all()) for p in wm.parameters())
    assert math.isfinite(wm.history.final("rmse"))
    pred = wm.predict(balls.t[:30], balls.pos[:, :30], balls.t)
    assert bool(torch.isfinite(pred).all())


def test_imagined_capture_noise():
    balls = tm.BallPhysics(noise_std=0.0).throw(30, generator=torch.Generator().manual_seed(0))
    wm = tm.WorldModel("ballistic", drag=0.02)
    wm.fit(balls)
    clean = tm.Imagination(wm, balls, dt=0.01).throw(
        200, generator=torch.Generator().manual_seed(1))
    noisy = tm.Imagination(wm, balls, dt=0.01, noise_std=0.004).throw(
        200, generator=torch.Generator().manual_seed(1))
    assert torch.equal(clean.vel, noisy.vel)            # the same flights, only observed noisily
    err = noisy.pos - clean.pos
    assert abs(float(err.std()) - 0.004) < 2e-4 and abs(float(err.mean())) < 2e-4


def test_world_model_initialisation_is_seeded_locally():
    state = torch.random.get_rng_state()
    a, b = tm.WorldModel("graybox", seed=3), tm.WorldModel("graybox", seed=3)
    c = tm.WorldModel("graybox", seed=4)
    assert torch.equal(torch.random.get_rng_state(), state)     # the caller's RNG is untouched
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    assert not torch.equal(a.residual[0].weight, c.residual[0].weight)
