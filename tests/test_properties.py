"""Property-based checks (hypothesis): identities that must hold for any valid input."""

import math

import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import torchmi as tm

lengths = st.tuples(st.floats(0.3, 2.0), st.floats(0.3, 2.0))


@settings(max_examples=60, deadline=None)
@given(lengths=lengths, radius=st.floats(0.02, 0.98), angle=st.floats(-math.pi, math.pi),
       elbow=st.sampled_from(["down", "up"]))
def test_fk_of_ik_is_the_identity(lengths, radius, angle, elbow):
    arm = tm.PlanarArm(torch.tensor(lengths, dtype=torch.float64))
    r_min, r_max = arm.reach
    r = r_min + (r_max - r_min) * radius                    # strictly inside the annulus
    p = torch.tensor([r * math.cos(angle), r * math.sin(angle)], dtype=torch.float64)
    torch.testing.assert_close(arm.fk(arm.ik(p, elbow=elbow)), p, atol=1e-9, rtol=0)


@settings(max_examples=25, deadline=None)
@given(goal=st.tuples(st.floats(-3, 3), st.floats(-3, 3)))
def test_dmp_converges_to_any_goal(goal):
    t = torch.linspace(0, 1, 201, dtype=torch.float64)
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    demo = torch.stack([s, torch.sin(math.pi * s)], -1)
    dmp = tm.DMP(2, 20, feature_scaling=True).double().imitate(demo, dt=0.005)
    g = torch.tensor(goal, dtype=torch.float64)
    y = dmp.rollout(goal=g, n_steps=301).y                   # 1.5 durations
    assert float((y[-1] - g).norm()) < 1e-3 * max(1.0, float(g.norm()))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 40))
def test_em_never_decreases_the_log_likelihood(seed, n):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n + 10, 1, generator=g, dtype=torch.float64)
    t = torch.sin(6 * x) + 0.1 * torch.randn(n + 10, 1, generator=g, dtype=torch.float64)
    # exact EM: reg_covar=0 (a ridge on the covariances makes the M-step only nearly the maximiser;
    # with a dozen points that can cost ~1e-6 of log-likelihood)
    hist = tm.MixtureOfExperts(1, 1, 2).double().fit_em(x, t, n_iter=15, tol=0, init="random",
                                                          generator=g, reg_covar=0.0)
    assume(not hist.events)         # a re-initialised component is not an EM step
    ll = torch.tensor(hist.loglik)
    assert bool((ll[1:] >= ll[:-1] - 1e-9 * ll[:-1].abs()).all())
