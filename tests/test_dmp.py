"""torchmi.dmp: discrete DMPs checked against independent truths (RK4, analytic curves)."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

import torchmi as tm
from torchmi.dmp.examples import (
    REACHING_NAMES,
    minimum_jerk,
    minimum_jerk_demo,
    nonrest_demo,
    reaching_demos,
)
from torchmi.errors import ShapeError

F64 = torch.float64
FORMULATIONS = ("ijspeert", "hoffmann")


def rmse(a: torch.Tensor, b: torch.Tensor) -> float:
    return (a - b).pow(2).mean().sqrt().item()


def fitted(formulation: str = "ijspeert", method: str = "lstsq", T: int = 1000, **kw) -> tm.DMP:
    t, y = minimum_jerk_demo(T, dtype=F64)
    dmp = tm.DMP(2, 50, formulation=formulation, **kw).double()
    return dmp.imitate(y, dt=float(t[1] - t[0]), method=method)


def rk4_reference(dmp: tm.DMP, y0, yd0, goal, tau: float, dt: float, n_steps: int,
                  sub: int = 4) -> torch.Tensor:
    """Classical RK4 of seed eqs. 2.6-2.7 in real time, forcing written out independently.

    Returns positions, velocities and accelerations (T, D) every ``dt`` (``sub`` RK4 steps)."""
    w = dmp.weights.detach()
    amp = goal - y0
    k = dmp.alpha_z * dmp.beta_z
    demo_amp = dmp.demo_goal - dmp.demo_y0

    hof = dmp.hoffmann_dims  # per dimension: Hoffmann's form (True) or Ijspeert's

    def forcing(t: float) -> torch.Tensor:
        s = torch.tensor(t / tau, dtype=F64)
        gate = dmp.phase.gate(s)
        learned = dmp.basis(dmp.phase.value(s)) @ w.T  # (D,)
        ijspeert = gate * (demo_amp * learned if dmp.feature_scaling else amp * learned)
        hoffmann = k * gate * (learned - (demo_amp if dmp.feature_scaling else amp))
        out = torch.where(hof, hoffmann, ijspeert)
        if dmp.feature_scaling:  # the demo's forcing, rotated and scaled onto the new goal
            out = tm.similarity(demo_amp, amp) @ out
        return out

    def deriv(t: float, y: torch.Tensor, z: torch.Tensor):
        dz = (dmp.alpha_z * (dmp.beta_z * (goal - y) - z) + forcing(t)) / tau
        return z / tau, dz

    h = dt / sub
    y, z = y0.clone(), tau * yd0.clone()
    out = [torch.cat([y, z / tau, deriv(0.0, y, z)[1] / tau])]
    for i in range((n_steps - 1) * sub):
        t = i * h
        k1 = deriv(t, y, z)
        k2 = deriv(t + h / 2, y + h / 2 * k1[0], z + h / 2 * k1[1])
        k3 = deriv(t + h / 2, y + h / 2 * k2[0], z + h / 2 * k2[1])
        k4 = deriv(t + h, y + h * k3[0], z + h * k3[1])
        y = y + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        z = z + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        if (i + 1) % sub == 0:
            out.append(torch.cat([y, z / tau, deriv(t + h, y, z)[1] / tau]))
    return torch.stack(out).unflatten(-1, (3, -1)).unbind(-2)  # y, yd, ydd: (T, D) each


# ------------------------------------------------------------------------------ phase, basis
def test_exponential_phase_closed_form_and_default_decay():
    phase = tm.ExponentialPhase()
    s = torch.linspace(0, 1, 1001, dtype=F64)
    x = phase.value(s)
    # tau dx/dt = -alpha_x x  <=>  dx/ds = -alpha_x x
    dx = torch.gradient(x, spacing=1e-3, edge_order=2)[0]
    assert torch.allclose(dx, -phase.alpha_x * x, rtol=1e-5, atol=1e-7)
    assert x[0] == 1.0 and abs(float(x[-1]) - 0.01) < 1e-12


def test_schaal_phase_solves_second_order_canonical_system():
    phase = tm.SchaalPhase()
    a = phase.alpha_x
    # eq. 2.2 integrated by RK4: dv/ds = a (a/4 (1 - p) - v), dp/ds = v
    h, p, v, ps, vs = 1e-4, 0.0, 0.0, [0.0], [0.0]

    def f(p, v):
        return v, a * (a / 4 * (1 - p) - v)

    for _ in range(10000):
        k1 = f(p, v)
        k2 = f(p + h / 2 * k1[0], v + h / 2 * k1[1])
        k3 = f(p + h / 2 * k2[0], v + h / 2 * k2[1])
        k4 = f(p + h * k3[0], v + h * k3[1])
        p += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        ps.append(p)
        vs.append(v)
    s = torch.linspace(0, 1, 10001, dtype=F64)
    assert torch.allclose(phase.value(s), torch.tensor(ps, dtype=F64), atol=1e-9)
    vmax = max(vs)
    assert torch.allclose(phase.gate(s), torch.tensor(vs, dtype=F64) / vmax, atol=1e-6)
    assert abs(float(phase.gate(torch.tensor(1.0))) - 0.01) < 1e-9


def test_gaussian_centres_equally_spaced_in_time():
    phase = tm.ExponentialPhase()
    basis = tm.GaussianBasis(10, phase)
    s = torch.linspace(0, 1, 10, dtype=F64)
    assert torch.allclose(basis.centres, phase.value(s))
    # each kernel peaks at its centre's time and has the value `overlap` at the next centre
    raw = basis.unnormalised(basis.centres)
    assert torch.allclose(raw.diagonal(), torch.ones(10, dtype=F64))
    assert torch.allclose(raw.diagonal(-1), torch.full((9,), 0.5, dtype=F64))
    act = basis(torch.rand(7, dtype=F64))
    assert torch.allclose(act.sum(-1), torch.ones(7, dtype=F64))


# ------------------------------------------------------------------------------ reproduction
@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_reproduces_rest_to_rest_demo(formulation):
    _, y = minimum_jerk_demo(1000, dtype=F64)
    traj = fitted(formulation).rollout()
    assert traj.y.shape == (1000, 2) and traj.t.shape == (1000,)
    assert abs(float(traj.t[-1]) - 1.0) < 1e-12
    assert rmse(traj.y, y) < 5e-5  # README: 1.7e-5


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_reproduces_nonrest_demo_with_initial_velocity(formulation):
    t, y = nonrest_demo(1000, dtype=F64)
    dt = float(t[1] - t[0])
    dmp = tm.DMP(2, 50, formulation=formulation).double().imitate(y, dt=dt)
    yd0 = torch.gradient(y, spacing=dt, dim=0, edge_order=2)[0][0]
    assert abs(float(yd0[0]) - (2 * math.pi + 1)) < 1e-3
    traj = dmp.rollout(yd0=yd0)
    n = 900
    assert rmse(traj.y[:n], y[:n]) < 2e-5  # README: 6.4e-6
    # the demo started in motion: the default rollout starts from the demo's velocity ...
    torch.testing.assert_close(dmp.demo_yd0, yd0)
    assert rmse(dmp.rollout().y[:n], y[:n]) < 2e-5
    # ... scaled to a new duration (units/s), and from rest it cannot follow
    torch.testing.assert_close(dmp.rollout(tau=2.0).yd[0], yd0 / 2)
    assert rmse(dmp.rollout(yd0=torch.zeros(2)).y[:n], y[:n]) > 3e-2


@pytest.mark.parametrize("formulation", FORMULATIONS)
@pytest.mark.parametrize("feature_scaling", [False, True])
def test_converges_to_any_goal(formulation, feature_scaling):
    dmp = fitted(formulation, feature_scaling=feature_scaling)
    y0 = dmp.demo_y0
    goals = torch.stack([dmp.demo_goal, torch.tensor([-2.0, 3.0], dtype=F64),
                         torch.tensor([5.0, -4.0], dtype=F64), y0,
                         y0 + torch.tensor([1e-3, -2.0], dtype=F64)])
    traj = dmp.rollout(goal=goals, tau=1.0, n_steps=1501, dt=1e-3)
    assert traj.y.shape == (5, 1501, 2)
    err = (traj.y[:, -1] - goals).abs().amax(-1)
    if formulation == "hoffmann" and not feature_scaling:
        # Hoffmann's goal-shift term -K x (g - y0) decays only with the phase (x(1.5) = 1e-3):
        # the demonstrated goal is reached within 1e-3, shifted goals within 3e-3 per unit of
        # shift of g - y0, and every goal within 1e-3 at 2.5 tau
        shift = ((goals - y0) - (dmp.demo_goal - y0)).abs().amax(-1)
        assert err[0] < 1e-3 and (err < 1e-3 + 3e-3 * shift).all()
        late = dmp.rollout(goal=goals, tau=1.0, n_steps=2501, dt=1e-3).y[:, -1]
        assert (late - goals).abs().max() < 1e-3
    else:
        assert err.max() < 1e-3
        assert traj.yd[:, -1].abs().max() < 2e-2
    if formulation == "hoffmann" and not feature_scaling:
        # g == y0: still the demonstrated motion (amplitude ~ the demo's), then back to the goal
        excursion = (traj.y[3] - y0).abs().amax(0)
        demo_range = (traj.y[0].amax(0) - traj.y[0].amin(0))
        assert (excursion > 0.3 * demo_range).all() and (excursion < 3 * demo_range).all()


def test_module_stays_differentiable_after_imitation():
    dmp = fitted(T=200)
    goal = torch.tensor([2.0, 0.5], dtype=F64, requires_grad=True)
    dmp(goal=goal).y[-1].sum().backward()
    assert dmp.weights.grad is not None and dmp.weights.grad.abs().sum() > 0
    assert torch.allclose(goal.grad, torch.ones(2, dtype=F64), atol=1e-3)  # y(T) ~ goal


def test_tau_stretches_time():
    dmp = fitted()
    y1 = dmp.rollout(tau=1.0, n_steps=501, dt=2e-3).y
    y2 = dmp.rollout(tau=2.0, n_steps=1001, dt=2e-3)
    assert torch.allclose(y2.y[::2], y1, atol=1e-7)
    yd1 = dmp.rollout(tau=1.0, n_steps=501, dt=2e-3).yd
    assert torch.allclose(y2.yd[::2], yd1 / 2, atol=1e-6)


@pytest.mark.parametrize("config", [
    dict(formulation="ijspeert"),
    dict(formulation="hoffmann", phase="schaal"),
    dict(formulation="ijspeert", feature_scaling=True),
    dict(formulation="hoffmann", feature_scaling=True, beta_z=3.0),   # over-damped
    dict(formulation="ijspeert", beta_z=12.0, alpha_z=20.0),          # under-damped
    dict(formulation="auto", mixed=True),                             # Hoffmann in dim 0 only
    dict(formulation="auto", mixed=True, feature_scaling=True),
])
def test_exact_against_fine_rk4(config):
    config = dict(config)
    mixed = config.pop("mixed", False)
    dmp = fitted(T=300, **config)
    if mixed:
        dmp.hoffmann_dims.copy_(torch.tensor([True, False]))
    with torch.no_grad():
        dmp.weights.add_(torch.randn(dmp.weights.shape, dtype=F64,
                                     generator=torch.Generator().manual_seed(1)) * 30)
    y0 = torch.tensor([0.3, 0.9], dtype=F64)
    yd0 = torch.tensor([-1.0, 2.0], dtype=F64)
    goal = torch.tensor([-1.5, 2.5], dtype=F64)
    tau, dt, n = 0.8, 4e-3, 301
    traj = dmp.rollout(y0=y0, yd0=yd0, goal=goal, tau=tau, n_steps=n, dt=dt)
    ref = rk4_reference(dmp, y0, yd0, goal, tau, dt, n)
    for got, want in zip((traj.y, traj.yd, traj.ydd), ref, strict=True):
        assert (got - want).abs().max() < 1e-6 * want.abs().max()
    assert torch.allclose(traj.yd[0], yd0)


@pytest.mark.parametrize("config", [dict(formulation="ijspeert"), dict(formulation="hoffmann"),
                                    dict(feature_scaling=True)])
def test_positions_fit_minimises_the_reproduction_error(config):
    # the default method solves least squares on the exact rollout: at its solution the
    # gradient of the squared reproduction error w.r.t. the weights vanishes (autograd through
    # the rollout, an independent route), and no other fit reproduces the demo better
    t, y = nonrest_demo(400, dtype=F64)
    dt = float(t[1] - t[0])
    dmp = tm.DMP(2, 30, **config).double().imitate(y, dt=dt, rest=0.0)


    def grad_norm() -> float:
        loss = (dmp.rollout().y - y).pow(2).sum()
        return float(torch.autograd.grad(loss, dmp.weights)[0].norm())

    at_solution = grad_norm()
    with torch.no_grad():
        dmp.weights.mul_(1.01)
    assert at_solution < 1e-6 * grad_norm()
    with torch.no_grad():
        dmp.weights.div_(1.01)
    for method in ("lstsq", "lwr", "ridge"):
        other = tm.DMP(2, 30, **config).double().imitate(y, dt=dt, rest=0.0, method=method)
        assert rmse(dmp.rollout().y, y) <= rmse(other.rollout().y, y) + 1e-12, method


def test_imitate_with_jittered_time_stamps():
    # a demo whose samples were taken at irregular times (sensor jitter of +-30 % of a step):
    # imitate(t=...) reproduces the underlying motion as well as a uniformly sampled demo, while
    # treating the samples as uniform (dt) does not
    g = torch.Generator().manual_seed(0)
    n = 500
    t = torch.linspace(0, 2, n, dtype=F64)
    t[1:-1] += (torch.rand(n - 2, generator=g, dtype=F64) - 0.5) * 0.6 * (2 / (n - 1))

    def motion(t):
        return torch.stack([torch.sin(1.5 * t) + 0.3 * t**2, torch.cos(2 * t) * (1 - t / 2)], -1)

    dmp = tm.DMP(2, 50).double().imitate(motion(t), t=t)
    traj = dmp.rollout()
    assert abs(float(traj.t[-1]) - 2.0) < 1e-12 and traj.y.shape == (n, 2)
    assert rmse(traj.y, motion(traj.t)) < 1e-6
    naive = tm.DMP(2, 50).double().imitate(motion(t), dt=2 / (n - 1)).rollout()
    assert rmse(naive.y, motion(naive.t)) > 100 * rmse(traj.y, motion(traj.t))
    with pytest.raises(TypeError, match="exactly one of dt"):
        tm.DMP(2, 50).imitate(motion(t), dt=0.01, t=t)
    with pytest.raises(ValueError, match="strictly increasing"):
        tm.DMP(2, 50).double().imitate(motion(t), t=t.flip(0))
    with pytest.raises(ShapeError, match="t: expected"):
        tm.DMP(2, 50).double().imitate(motion(t), t=t[:-1])


def test_very_long_demo():
    # 20 s at 1 kHz (20,001 samples): the fit and the exact rollout stay accurate and finite
    n = 20_001
    t = torch.linspace(0, 20, n, dtype=F64)
    y = torch.stack([torch.sin(0.6 * t) * (t / 20), 1 - torch.cos(0.3 * t)], -1)
    dmp = tm.DMP(2, 50).double().imitate(y, dt=1e-3)
    traj = dmp.rollout()
    assert traj.y.shape == (n, 2) and torch.isfinite(traj.y).all()
    assert rmse(traj.y, y) < 1e-4


def test_recording_that_starts_and_stops_mid_stroke():
    # a recording cut mid-motion at both ends (real demos often are): reproduced from its own
    # initial velocity, with no resting tail assumed after its moving end
    t = torch.linspace(0, 1, 500, dtype=F64)
    y = torch.stack([minimum_jerk(0.2 + 0.6 * t), torch.sin(2.5 * t)], -1)
    dmp = tm.DMP(2, 50).double().imitate(y, dt=1 / 499)
    assert rmse(dmp.rollout().y, y) < 1e-5
    # a kink at the first sample (a pen landing): the start velocity is the first-order
    # difference, not the second-order extrapolation of the kink
    kinked = y.clone()
    kinked[0, 0] -= 0.01
    dmp = tm.DMP(2, 50).double().imitate(kinked, dt=1 / 499)
    first = (kinked[1] - kinked[0]) * 499
    second = (-3 * kinked[0] + 4 * kinked[1] - kinked[2]) * 499 / 2
    torch.testing.assert_close(dmp.demo_yd0[0], first[0])   # the kinked dimension
    torch.testing.assert_close(dmp.demo_yd0[1], second[1])  # the smooth one
    assert rmse(dmp.rollout().y, kinked) < 5e-3


def test_auto_formulation_per_dimension_is_saved_and_loaded(tmp_path):
    # dim 0 returns to its start (|g - y0| = 0.02 of its extent), dim 1 reaches; one primitive
    # of the batch moves in dim 0 too: the choice is per primitive and per dimension
    t = torch.linspace(0, 1, 300, dtype=F64)
    s = minimum_jerk(t)
    loop = torch.stack([torch.sin(math.pi * s) + 0.02 * s, s], -1)
    reach = torch.stack([s, 2 * s], -1)
    dmp = tm.DMP(2, 30).double().imitate(torch.stack([loop, reach]), dt=1 / 299)
    assert dmp.hoffmann_dims.tolist() == [[True, False], [False, False]]
    # the same weights as the explicit formulation of each dimension
    hof = tm.DMP(2, 30, formulation="hoffmann").double().imitate(loop, dt=1 / 299)
    ijs = tm.DMP(2, 30, formulation="ijspeert").double().imitate(reach, dt=1 / 299)
    torch.testing.assert_close(dmp.weights[0, 0], hof.weights[0])
    torch.testing.assert_close(dmp.weights[1], ijs.weights)
    goal = torch.tensor([[0.3, 1.2], [1.5, 1.0]], dtype=F64)
    want = dmp.rollout(goal=goal).y
    torch.testing.assert_close(want[0, :, 0], hof.rollout(goal=goal[0]).y[:, 0])
    torch.testing.assert_close(want[1], ijs.rollout(goal=goal[1]).y)
    loaded = tm.load(tm.save(dmp, tmp_path / "auto.ckpt"))
    assert loaded.config()["formulation"] == "auto"
    assert torch.equal(loaded.hoffmann_dims, dmp.hoffmann_dims)
    got = loaded.rollout(goal=goal.to(loaded.weights.dtype)).y  # tm.load rebuilds in float32
    torch.testing.assert_close(got.double(), want.detach(), atol=1e-4, rtol=0)
    # explicit formulations keep their old checkpoints' keys (no hoffmann_dims saved)
    assert "hoffmann_dims" not in hof.state_dict() and "hoffmann_dims" in dmp.state_dict()


# ------------------------------------------------------------------------------ fitting
def test_batched_imitation_equals_individual():
    _, ys = reaching_demos(T=400, dtype=F64)
    dt = 1.0 / 399
    batched = tm.DMP(2, 30).double().imitate(ys, dt=dt)
    assert batched.batch_shape == (3,) and batched.weights.shape == (3, 2, 30)
    for k in range(3):
        alone = tm.DMP(2, 30).double().imitate(ys[k], dt=dt)
        assert torch.allclose(batched.weights[k], alone.weights, rtol=1e-8, atol=1e-6)
        assert torch.equal(batched.demo_goal[k], alone.demo_goal)


def test_batch_of_primitives_broadcasts_goals():
    _, ys = reaching_demos(T=300, dtype=F64)
    dmp = tm.DMP(2, 30, batch_shape=(3,)).double().imitate(ys, dt=1 / 299)
    goals = torch.randn(4, 3, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
    traj = dmp.rollout(goal=goals)
    assert traj.y.shape == (4, 3, 300, 2)
    single = tm.DMP(2, 30).double().imitate(ys[1], dt=1 / 299)
    assert torch.allclose(traj.y[2, 1], single.rollout(goal=goals[2, 1]).y, atol=1e-9)
    # one goal (D,) for all primitives, per-primitive durations (K,)
    assert dmp.rollout(goal=goals[0, 0], tau=torch.tensor([1.0, 1.5, 2.0])).y.shape == \
        (3, 599, 2)


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_closed_form_methods_agree_and_gradient_approaches(formulation):
    _, y = minimum_jerk_demo(300, dtype=F64)
    dt = 1 / 299
    runs = {m: tm.DMP(2, 30, formulation=formulation).double().imitate(y, dt=dt, method=m)
            for m in ("lstsq", "ridge", "lwr")}
    lstsq = runs["lstsq"].rollout().y
    assert rmse(runs["ridge"].rollout().y, lstsq) < 1e-3
    assert rmse(runs["lwr"].rollout().y, lstsq) < 5e-2
    assert rmse(lstsq, y) < rmse(runs["lwr"].rollout().y, y)
    grad = tm.DMP(2, 30, formulation=formulation).double().imitate(
        y, dt=dt, method="gradient", n_iter=200, lr=0.05)
    hist = grad.history
    assert hist is not None and hist.n_iter == 200 and hist.method == "adam"
    assert hist.loss[-1] < 1e-3 * hist.loss[0]
    assert rmse(grad.rollout().y, y) < 2e-2


def test_hoffmann_and_ijspeert_on_degenerate_demo():
    t = torch.linspace(0, 1, 400, dtype=F64)
    y = torch.stack([torch.sin(math.pi * minimum_jerk(t)), minimum_jerk(t)], -1)  # dim 0: g=y0
    with pytest.warns(RuntimeWarning, match="regularised"):
        ijs = tm.DMP(2, 30, formulation="ijspeert").double().imitate(y, dt=1 / 399)
    assert torch.isfinite(ijs.weights).all()
    assert rmse(ijs.rollout().y[:, 0], y[:, 0]) > 0.1  # dim 0 is lost: F = (g - y0) ... = 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        hof = tm.DMP(2, 30, formulation="hoffmann").double().imitate(y, dt=1 / 399)
        auto = tm.DMP(2, 30).double().imitate(y, dt=1 / 399)  # the default: no warning
    assert rmse(hof.rollout().y, y) < 5e-3
    # "auto" took Hoffmann's form for the dimension that returns to its start only
    assert auto.hoffmann_dims.tolist() == [True, False]
    assert rmse(auto.rollout().y, y) < 5e-3
    torch.testing.assert_close(auto.rollout().y[:, 0], hof.rollout().y[:, 0])


# ------------------------------------------------------------------------------ feature scaling
def test_similarity_maps_u_to_v_and_preserves_shape():
    g = torch.Generator().manual_seed(3)
    u, v = torch.randn(5, 3, dtype=F64, generator=g), torch.randn(5, 3, dtype=F64, generator=g)
    v[0] = -2 * u[0]  # opposite direction
    s = tm.similarity(u, v)
    assert torch.allclose((s @ u[..., None])[..., 0], v, atol=1e-10)
    ratio2 = (v.norm(dim=-1) / u.norm(dim=-1)) ** 2
    eye = torch.eye(3, dtype=F64)
    assert torch.allclose(s.transpose(-1, -2) @ s, ratio2[:, None, None] * eye, atol=1e-10)
    assert torch.allclose(tm.similarity(u, u), eye.expand(5, 3, 3), atol=1e-12)


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_feature_scaling_keeps_demo_shape_for_far_goal(formulation):
    _, y = minimum_jerk_demo(500, dtype=F64)
    dmp = tm.DMP(2, 50, formulation=formulation, feature_scaling=True).double()
    dmp.imitate(y, dt=1 / 499)
    y0, gd = dmp.demo_y0, dmp.demo_goal
    far = torch.tensor([8.0, -6.0], dtype=F64)
    traj = dmp.rollout(goal=far)
    s = tm.similarity(gd - y0, far - y0)
    expected = y0 + (y - y0) @ s.T  # the demonstration rotated and scaled onto the new goal
    assert (traj.y[-1] - far).abs().max() < 5e-3 * (far - y0).norm()
    assert rmse(traj.y, expected) < 5e-3 * (far - y0).norm()
    # per-dimension scaling (the default) does not keep the shape
    plain = tm.DMP(2, 50, formulation=formulation).double().imitate(y, dt=1 / 499)
    assert rmse(plain.rollout(goal=far).y, expected) > 10 * rmse(traj.y, expected)


# ------------------------------------------------------------------------------ autograd, state
def test_gradcheck_weights_goal_tau_start_velocity():
    dmp = tm.DMP(2, 5).double()
    w0 = torch.randn(2, 5, dtype=F64, generator=torch.Generator().manual_seed(0))
    inputs = (w0.requires_grad_(), torch.tensor([1.2, -0.4], dtype=F64, requires_grad=True),
              torch.tensor(0.7, dtype=F64, requires_grad=True),
              torch.tensor([0.1, 0.2], dtype=F64, requires_grad=True),
              torch.tensor([0.5, -1.0], dtype=F64, requires_grad=True))

    def f(w, goal, tau, y0, yd0):
        traj = torch.func.functional_call(dmp, {"weights": w}, (),
                                          dict(goal=goal, tau=tau, y0=y0, yd0=yd0,
                                               n_steps=8, dt=0.1))
        return traj.y, traj.yd, traj.ydd

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5)


def test_state_round_trip_bit_for_bit():
    _, ys = reaching_demos(T=200)
    dmp = tm.DMP(2, 20, formulation="hoffmann", phase="schaal", feature_scaling=True,
                 alpha_z=20.0).imitate(ys, dt=0.005)
    cfg = dmp.config()
    import json
    clone = tm.DMP(**json.loads(json.dumps(cfg)))
    clone.load_state_dict(dmp.state_dict())
    goals = torch.tensor([[1.0, 2.0], [0.5, -1.0], [3.0, 3.0]])
    assert torch.equal(clone.rollout(goal=goals).y, dmp.rollout(goal=goals).y)
    assert torch.equal(clone.rollout().ydd, dmp.rollout().ydd)


def test_dtype_follows_module():
    traj32 = tm.DMP(2, 10).float().rollout()
    traj64 = tm.DMP(2, 10).double().rollout(goal=[1.0, 2.0])
    assert traj32.y.dtype == torch.float32 and traj64.y.dtype == F64
    assert traj64.t.dtype == F64


# ------------------------------------------------------------------------------ bad input
def test_bad_input_raises_clear_errors():
    dmp = tm.DMP(2, 10)
    _, y = minimum_jerk_demo(50)
    bad = y.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="demo.*NaN"):
        dmp.imitate(bad, dt=0.01)
    bad[3, 1] = float("inf")
    with pytest.raises(ValueError, match="demo.*NaN/Inf"):
        dmp.imitate(bad, dt=0.01)
    with pytest.raises(ValueError, match="demo.*at least 3 samples"):
        dmp.imitate(y[:2], dt=0.01)
    with pytest.raises(ValueError, match="demo.*n_dims=2"):
        dmp.imitate(torch.zeros(50, 3), dt=0.01)
    with pytest.raises(ValueError, match="demo"):
        dmp.imitate(torch.zeros(50), dt=0.01)
    with pytest.raises(ValueError, match="dt"):
        dmp.imitate(y, dt=0.0)
    with pytest.raises(ValueError, match="dt"):
        dmp.rollout(dt=-1.0)
    with pytest.raises(ValueError, match="method"):
        dmp.imitate(y, dt=0.01, method="magic")
    with pytest.raises(TypeError, match="demo"):
        dmp.imitate("not a demo", dt=0.01)
    with pytest.raises(ValueError, match="n_basis"):
        tm.DMP(2, 0)
    with pytest.raises(TypeError, match="n_basis"):
        tm.DMP(2, 2.5)
    with pytest.raises(ValueError, match="formulation"):
        tm.DMP(2, 5, formulation="schaal")
    with pytest.raises(ValueError, match="phase"):
        tm.DMP(2, 5, phase="linear")
    batched = tm.DMP(2, 10, batch_shape=(3,))
    with pytest.raises(ValueError, match="batch shape"):
        batched.imitate(torch.zeros(4, 50, 2), dt=0.01)
    with pytest.raises(ValueError, match="do not broadcast"):
        batched.rollout(goal=torch.zeros(4, 2))
    with pytest.raises(ValueError, match="goal.*n_dims=2"):
        dmp.rollout(goal=torch.zeros(3))
    with pytest.raises(ValueError, match="y0.*NaN"):
        dmp.rollout(y0=[float("nan"), 0.0])
    with pytest.raises(ValueError, match="tau"):
        dmp.rollout(tau=-1.0)
    with pytest.raises(ValueError, match="n_steps"):
        dmp.rollout(n_steps=1)


# ------------------------------------------------------------------------------ examples
def test_example_demos():
    t, y = minimum_jerk_demo(1000, dtype=F64)
    vel = torch.gradient(y, spacing=float(t[1]), dim=0, edge_order=2)[0]
    assert vel[0].abs().max() < 1e-3 and vel[-1].abs().max() < 1e-3
    assert torch.allclose(y[0], torch.tensor([0.0, 1.0], dtype=F64))
    assert torch.allclose(y[-1], torch.tensor([1.0, -1.0], dtype=F64))
    _, yn = nonrest_demo(1000, dtype=F64)
    assert torch.allclose(yn[[0, -1]], y[[0, -1]])
    t, ys = reaching_demos(T=500, dtype=F64)
    assert ys.shape == (3, 500, 2) and REACHING_NAMES == ("sine", "parabolic", "linear")
    assert torch.allclose(ys[:, 0], ys[:1, 0].expand(3, 2))
    assert torch.allclose(ys[:, -1], ys[:1, -1].expand(3, 2), atol=1e-12)
    lengths = (ys[:, 1:] - ys[:, :-1]).norm(dim=-1).sum(-1)
    assert lengths[2] < lengths[1] < lengths[0]
    assert abs(float(lengths[2]) - math.sqrt(18)) < 1e-9
    assert lengths[0] > 2.5 * lengths[2]  # the sine detour is much longer (seed: 13.9 vs 4.2)


def test_list_of_demos():
    _, ys = reaching_demos(T=200, dtype=F64)
    listed = tm.DMP(2, 20).double().imitate(list(ys), dt=1 / 199)
    stacked = tm.DMP(2, 20).double().imitate(ys, dt=1 / 199)
    assert listed.batch_shape == (3,) and torch.equal(listed.weights, stacked.weights)
    # the rhythmic primitive shares one period across its batch (the DMP's ragged lists are
    # in test_dmp_ragged.py)
    with pytest.raises(ShapeError, match=r"different shapes \[\(150, 2\), \(200, 2\)\].*one clock"):
        tm.RhythmicDMP(2, 20).double().imitate([ys[0], ys[1, :150]], dt=1 / 199)


def test_small_argument_checks_and_edge_cases():
    assert tm.SchaalPhase(alpha_x=5.0).alpha_x == 5.0  # a given alpha_x is kept
    with pytest.raises(ValueError, match="batch_shape entries"):
        tm.DMP(2, 10, batch_shape=(0,))
    _, y = minimum_jerk_demo(100, dtype=F64)
    with pytest.raises((TypeError, ValueError), match="n_iter"):
        tm.DMP(2, 10).double().imitate(y, dt=0.01, method="gradient", n_iter=0)
    # 1-D similarity: v / u, with u = 0 moved to +eps (sign kept otherwise)
    u = torch.tensor([[0.0], [-1e-12], [2.0]], dtype=F64)
    v = torch.tensor([[1.0], [1.0], [1.0]], dtype=F64)
    torch.testing.assert_close(tm.similarity(u, v)[..., 0, 0],
                               torch.tensor([1e9, -1e9, 0.5], dtype=F64))
