"""DMP.imitate of demos with their own lengths and time stamps, against each demo alone and
against the analytic curves the demos were sampled from."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

import torchmi as tm
from torchmi.dmp.examples import minimum_jerk
from torchmi.errors import ShapeError

F64 = torch.float64


def curves() -> list[torch.Tensor]:
    """Four demos of different lengths, on one 100 Hz clock, that exercise every branch of the
    fit: a rest-to-rest reach, a loop back to its start (Hoffmann's form under "auto"), a
    recording cut mid-stroke at both ends (initial velocity kept, no resting tail) and a short
    one."""
    def clock(n):
        return torch.linspace(0, 1, n, dtype=F64)

    s = minimum_jerk(clock(181))
    reach = torch.stack([s, 0.5 - 2 * s], -1)
    s = minimum_jerk(clock(240))
    loop = torch.stack([torch.sin(math.pi * s) + 0.01 * s, 1 + 0.7 * s], -1)
    u = clock(133)
    cut = torch.stack([minimum_jerk(0.2 + 0.6 * u), torch.sin(2.5 * u)], -1)
    short = torch.stack([minimum_jerk(clock(40)), -minimum_jerk(clock(40))], -1)
    return [reach, loop, cut, short]


def test_demos_of_different_lengths_fit_as_each_alone(tmp_path):
    demos, dt = curves(), 0.01
    n = [len(d) for d in demos]
    batch = tm.DMP(2, 30).double().imitate(demos, dt=dt)
    assert batch.batch_shape == (4,) and batch.n_samples.tolist() == n
    torch.testing.assert_close(batch.tau, (torch.tensor(n, dtype=F64) - 1) * dt)
    # the same problems as a padded tensor with lengths (the padding, NaN here, is ignored)
    padded = torch.full((4, max(n), 2), float("nan"), dtype=F64)
    for k, d in enumerate(demos):
        padded[k, :len(d)] = d
    again = tm.DMP(2, 30).double().imitate(padded, dt=dt, lengths=n)
    torch.testing.assert_close(again.weights, batch.weights, rtol=1e-12, atol=0)
    traj = batch.rollout()
    assert traj.y.shape == (4, max(n), 2)
    for k, d in enumerate(demos):
        alone = tm.DMP(2, 30).double().imitate(d, dt=dt)
        assert torch.equal(batch.hoffmann_dims[k], alone.hoffmann_dims)
        torch.testing.assert_close(batch.demo_yd0[k], alone.demo_yd0, rtol=1e-12, atol=1e-12)
        scale = alone.weights.abs().max()
        torch.testing.assert_close(batch.weights[k] / scale, alone.weights / scale,
                                   rtol=0, atol=1e-9)
        mine = traj.y[k, :len(d)]
        torch.testing.assert_close(mine, alone.rollout().y, rtol=0, atol=1e-9)
        assert (mine - d).abs().max() < 2e-3  # and it does reproduce the demo
    # the branches were exercised: Hoffmann on the loop, a moving start and end on the cut
    assert batch.hoffmann_dims[1, 0] and not batch.hoffmann_dims[0].any()
    assert (batch.demo_yd0[2] != 0).all() and (batch.demo_yd0[0] == 0).all()
    # per-primitive durations survive tm.save / tm.load and drive the rollout
    loaded = tm.load(tm.save(batch, tmp_path / "ragged.ckpt")).double()
    assert loaded.tau.shape == (4,) and loaded.n_samples.tolist() == n
    torch.testing.assert_close(loaded.rollout().y, traj.y, rtol=0, atol=1e-4)


def motion(t: torch.Tensor, speed: float) -> torch.Tensor:
    return torch.stack([torch.sin(speed * t) + 0.3 * t**2, torch.cos(2 * t) * (1 - t / 3)], -1)


def test_per_demo_jittered_time_stamps_reproduce_the_analytic_curves():
    # three recordings of different durations, each with its own irregular clock (jitter of
    # +-30 % of a step) and, in the list form, its own number of samples
    g = torch.Generator().manual_seed(1)
    durations, speeds, counts = (2.0, 1.4, 2.6), (1.5, 2.0, 1.1), (500, 350, 640)
    ts, ys = [], []
    for dur, speed, m in zip(durations, speeds, counts, strict=True):
        t = torch.linspace(0, dur, m, dtype=F64)
        t[1:-1] += (torch.rand(m - 2, generator=g, dtype=F64) - 0.5) * 0.6 * dur / (m - 1)
        t = t + 0.25  # a recording's clock need not start at 0
        ts.append(t)
        ys.append(motion(t - 0.25, speed))
    dmp = tm.DMP(2, 50).double().imitate(ys, t=ts)
    torch.testing.assert_close(dmp.tau, torch.tensor(durations, dtype=F64))
    assert abs(float(dmp.dt) - min(d / (m - 1) for d, m in zip(durations, counts, strict=True))
               ) < 1e-15
    traj = dmp.rollout()
    for k, speed in enumerate(speeds):
        m = int(dmp.n_samples[k])
        assert abs(float(traj.t[m - 1]) - durations[k]) < float(dmp.dt)
        err = (traj.y[k, :m] - motion(traj.t[:m], speed)).abs().max()
        assert err < 1e-5, (k, float(err))
    # equal counts: one (B, T) tensor of stamps gives the same as the list
    t2 = torch.stack([ts[0], ts[0] * 0.7])
    y2 = torch.stack([ys[0], motion(t2[1] - 0.25 * 0.7, 1.5)])
    two = tm.DMP(2, 50).double().imitate(y2, t=t2)
    listed = tm.DMP(2, 50).double().imitate(list(y2), t=list(t2))
    torch.testing.assert_close(two.weights, listed.weights, rtol=1e-12, atol=0)
    m = int(two.n_samples[1])
    out = two.rollout().y[1, :m]
    assert (out - motion(two.rollout().t[:m], 1.5)).abs().max() < 1e-5
    # ignoring the stamps (treating the samples as uniform) is much worse: the test can fail
    naive = tm.DMP(2, 50).double().imitate([ys[0], ys[1]], dt=durations[0] / (counts[0] - 1))
    m = int(naive.n_samples[0])
    assert (naive.rollout().y[0, :m] - motion(naive.rollout().t[:m], speeds[0])).abs().max() \
        > 100 * 1e-5


def test_ragged_bad_input_names_the_argument():
    demos = curves()
    dmp = tm.DMP(2, 20).double()
    with pytest.raises(ShapeError, match=r"demo\[1\]: expected shape \(T_i, 2\)"):
        dmp.imitate([demos[0], torch.zeros(50, 3, dtype=F64)], dt=0.01)
    with pytest.raises(ShapeError, match="at least 3 samples"):
        dmp.imitate([demos[0], demos[1][:2]], dt=0.01)
    bad = demos[1].clone()
    bad[7, 1] = float("nan")
    with pytest.raises(ValueError, match="demo.*NaN"):
        dmp.imitate([demos[0], bad], dt=0.01)
    padded = torch.zeros(2, 100, 2, dtype=F64)
    with pytest.raises(ShapeError, match="lengths: expected one sample count per demo"):
        dmp.imitate(padded, dt=0.01, lengths=[100, 50, 20])
    with pytest.raises(ShapeError, match="lengths: expected at most"):
        dmp.imitate(padded, dt=0.01, lengths=[101, 50])
    with pytest.raises(TypeError, match="lengths: expected integer"):
        dmp.imitate(padded, dt=0.01, lengths=[50.0, 40.0])
    with pytest.raises(ShapeError, match="lengths.*at least 3"):
        dmp.imitate(padded, dt=0.01, lengths=[50, 2])
    with pytest.raises(TypeError, match="lengths: only with a padded"):
        dmp.imitate(demos, dt=0.01, lengths=[1, 2, 3, 4])
    ts = [torch.linspace(0, 1, len(d), dtype=F64) for d in demos]
    flipped = ts[:2] + [ts[2].flip(0)] + ts[3:]
    with pytest.raises(ValueError, match="t: expected strictly increasing"):
        dmp.imitate(demos, t=flipped)
    with pytest.raises(ShapeError, match=r"t\[3\]: expected demo\[3\]'s sample times"):
        dmp.imitate(demos, t=ts[:3] + [ts[3][:-1]])
    with pytest.raises(ShapeError, match="t: expected one time vector per demo"):
        dmp.imitate(demos, t=ts[:3])
    nan_t = [t.clone() for t in ts]
    nan_t[0][3] = float("nan")
    with pytest.raises(ValueError, match="t.*NaN"):
        dmp.imitate(demos, t=nan_t)
    with pytest.raises(ValueError, match="method: demos of different lengths"):
        dmp.imitate(demos, dt=0.01, method="lstsq")
    with pytest.raises(ValueError, match="dt"):
        dmp.imitate(demos, dt=-0.01)
    with pytest.raises(ShapeError, match="an empty list"):
        dmp.imitate([], dt=0.01)


def test_outlier_demos_are_named_with_the_reason():
    # five smooth demos; in demo 3 one sample is a tracking glitch, demo 4 wiggles faster
    # than 10 kernels resolve: both are named, with why; fit_rmse is the rollout's own RMSE
    t = torch.linspace(0, 1, 200, dtype=F64)
    s = minimum_jerk(t)
    demos = torch.stack([torch.stack([a * s, torch.sin(math.pi * s) * b], -1)
                         for a, b in ((1, 0.5), (2, 0.3), (1.5, 0.8), (1, 1), (0.7, 0.6))])
    demos[3, 90, 1] -= 0.6
    demos[4, :, 0] += 0.05 * torch.sin(60 * t)
    with pytest.warns(RuntimeWarning) as record:
        dmp = tm.DMP(2, 10).double().imitate(demos, dt=1 / 199)
    text = "\n".join(str(w.message) for w in record)
    assert "demo 3:" in text and "sample 90 jumps" in text and "glitch" in text
    assert "demo 4:" in text and "finer than 10 kernels" in text
    assert "demo 0:" not in text and "demo 1:" not in text and "demo 2:" not in text
    rollout_rmse = (dmp.rollout().y - demos).pow(2).mean((-1, -2)).sqrt()
    torch.testing.assert_close(dmp.fit_rmse, rollout_rmse, rtol=1e-9, atol=1e-12)
    # the clean demos alone: no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tm.DMP(2, 10).double().imitate(demos[:3], dt=1 / 199)
