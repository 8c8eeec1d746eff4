"""MoMP: the gate (eq. 2.56), responsibilities (eqs. 2.58-2.60) and PoWER (eq. 2.57)."""

import json
import math

import pytest
import torch

import torchmi as tm
from torchmi.momp import PoWERMemory


def _line_momp(K=2, n_basis=10, bandwidth=1.0, **kw):
    """K copies of a 1-D minimum-jerk reach 0 -> 1, with 1-D stimuli 0, 1, ..."""
    t = torch.linspace(0, 1, 101, dtype=torch.float64)
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    demo = s[None, :, None].expand(K, -1, 1).contiguous()
    dmp = tm.DMP(1, n_basis, batch_shape=(K,)).double()
    dmp.imitate(demo, dt=0.01)
    stimuli = torch.arange(K, dtype=torch.float64)[:, None]
    return tm.MoMP(dmp, stimuli, bandwidth=bandwidth, **kw)


def test_gate_matches_eq_2_56_by_hand():
    m = _line_momp(K=2)
    m.gamma.copy_(torch.tensor([1.0, 0.5], dtype=torch.float64))
    x = torch.tensor([[0.25]], dtype=torch.float64)
    k1, k2 = math.exp(-0.25**2 / 2), math.exp(-0.75**2 / 2)
    expected = torch.tensor([[k1, 0.5 * k2]], dtype=torch.float64) / (k1 + 0.5 * k2)
    torch.testing.assert_close(m.gate(x), expected)
    # far from every stimulus the gate stays a distribution (no 0/0) and picks the nearest
    far = m.gate(torch.tensor([[1e3]], dtype=torch.float64))
    assert torch.isfinite(far).all() and far[0, 1] > 0.999


def test_responsibility_update_by_hand():
    m = _line_momp(K=2, kappa=2.0, xi=0.5)
    x = torch.tensor([[0.0], [1.0], [0.5]], dtype=torch.float64)
    r = torch.tensor([1.0, 0.0, 0.5], dtype=torch.float64)
    k = torch.exp(-0.5 * (x - torch.tensor([[0.0, 1.0]], dtype=torch.float64)) ** 2)
    g = k / k.sum(-1, keepdim=True)                    # gamma = 1 initially
    n = g.sum(0)                                       # eq. 2.59
    s = (g * r[:, None]).sum(0)                        # eq. 2.60
    gamma = torch.exp(2.0 * (s - n) / (0.5 * n + 1))   # eq. 2.58
    torch.testing.assert_close(m.update_responsibilities(x, r), gamma)


def test_failing_primitive_is_down_weighted():
    m = _line_momp(K=2, bandwidth=0.3)
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        x = torch.randint(0, 2, (20, 1), generator=g).double()
        x = x + 0.1 * torch.randn(20, 1, generator=g, dtype=torch.float64)
        r = (x[:, 0] < 0.5).double()                   # primitive 1 always fails
        m.update_responsibilities(x, r)
    assert m.gamma[1] < 0.5 * m.gamma[0]
    g = m.gate(torch.tensor([[0.5]], dtype=torch.float64))
    assert g[0, 0] > g[0, 1]                           # half-way, the good primitive leads


def test_power_memory_update_by_hand():
    mem = PoWERMemory(n_policies=1, n_params=1, memory=10, n_best=2)
    theta = torch.zeros(1, 1)
    explored = torch.tensor([[[1.0]], [[-1.0]], [[3.0]]])
    mem.add(explored, torch.ones(3, 1), torch.tensor([1.0, 0.1, 0.5]))
    new, var, ok = mem.update(theta)
    # the two best rollouts (returns 1.0 and 0.5) enter: (1*1 + 3*0.5) / 1.5
    torch.testing.assert_close(new, torch.tensor([[2.5 / 1.5]]))
    torch.testing.assert_close(var, torch.tensor([[(1 * 1 + 9 * 0.5) / 1.5]]))
    assert bool(ok.all())
    # zero returns: no update, reported
    mem2 = PoWERMemory(1, 1)
    mem2.add(explored, torch.ones(3, 1), torch.zeros(3))
    new2, _, ok2 = mem2.update(theta)
    assert not bool(ok2.any()) and torch.equal(new2, theta)


def test_power_memory_two_policies_unequal_shares_by_hand():
    # Each policy's update weights rollout j by its own share k_ij times the return r_j, and
    # ranks the rollouts by k_ij r_j per policy (n_best=2 of 3).
    mem = PoWERMemory(n_policies=2, n_params=2, memory=10, n_best=2)
    theta = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=torch.float64)
    explored = torch.tensor([[[1.0, 0.0], [2.0, 1.0]],     # rollout 0: policy 0, policy 1
                             [[0.0, 2.0], [1.0, 3.0]],     # rollout 1
                             [[3.0, 1.0], [0.0, 0.0]]],    # rollout 2
                            dtype=torch.float64)
    share = torch.tensor([[0.8, 0.2], [0.5, 0.5], [0.1, 0.9]], dtype=torch.float64)
    reward = torch.tensor([1.0, 0.3, 0.5], dtype=torch.float64)
    mem.add(explored, share, reward)
    new, var, ok = mem.update(theta)
    # policy 0: k r = 0.8, 0.15, 0.05 -> rollouts 0 and 1 enter with weights 0.8, 0.15
    step0 = (0.8 * torch.tensor([1.0, 0.0]) + 0.15 * torch.tensor([0.0, 2.0])) / 0.95
    var0 = (0.8 * torch.tensor([1.0, 0.0]) + 0.15 * torch.tensor([0.0, 4.0])) / 0.95
    # policy 1: k r = 0.2, 0.15, 0.45 -> rollouts 2 and 0 enter with weights 0.45, 0.2
    step1 = (0.45 * torch.tensor([-1.0, -1.0]) + 0.2 * torch.tensor([1.0, 0.0])) / 0.65
    var1 = (0.45 * torch.tensor([1.0, 1.0]) + 0.2 * torch.tensor([1.0, 0.0])) / 0.65
    torch.testing.assert_close(new, theta + torch.stack([step0, step1]).double())
    torch.testing.assert_close(var, torch.stack([var0, var1]).double())
    assert bool(ok.all())


def test_power_memory_one_hot_shares_credit_only_the_executed_policy():
    # rollout 0 executed policy 0 only, rollout 1 policy 1 only: each policy moves to its own
    # exploration ([1, -1]); without the shares both would average to [0, 0].
    mem = PoWERMemory(n_policies=2, n_params=1, memory=4, n_best=4)
    explored = torch.tensor([[[1.0], [-1.0]], [[1.0], [-1.0]]])
    mem.add(explored, torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([1.0, 1.0]))
    mem.add(torch.tensor([[[-1.0], [1.0]]]), torch.tensor([[0.0, 1.0]]), torch.tensor([0.0]))
    new, _, ok = mem.update(torch.zeros(2, 1))
    torch.testing.assert_close(new, torch.tensor([[1.0], [-1.0]]))
    assert bool(ok.all())
    # a policy with no share in any rewarded rollout keeps its parameters and says so
    mem2 = PoWERMemory(n_policies=2, n_params=1)
    mem2.add(torch.ones(1, 2, 1), torch.tensor([[1.0, 0.0]]), torch.tensor([1.0]))
    new2, var2, ok2 = mem2.update(torch.zeros(2, 1))
    assert ok2.tolist() == [True, False]
    torch.testing.assert_close(new2, torch.tensor([[1.0], [0.0]]))
    torch.testing.assert_close(var2, torch.tensor([[1.0], [0.0]]))


def test_momp_update_credits_primitives_by_their_gate_share():
    # MoMP.update hands the gate (or the given shares) to PoWER: with K=2 primitives and two
    # trials at stimuli where the gate is unequal, each primitive's new parameters are the
    # share-and-return-weighted mean of the exploration, computed here by hand.
    m = _line_momp(K=2, n_basis=3, bandwidth=1.0, n_best=20, adapt_exploration=False)
    theta0 = m.theta().clone()
    x = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
    g = m.gate(x)                                               # (2 trials, 2 primitives)
    assert abs(float(g[0, 0]) - float(g[0, 1])) > 0.2           # unequal shares
    eps = torch.zeros(2, m.n_params, dtype=torch.float64)
    eps[0, 0], eps[1, 0] = 2.0, -1.0
    r = torch.tensor([0.9, 0.3], dtype=torch.float64)
    m.update(x, eps, r, responsibilities=False)
    kr = g * r[:, None]                                         # (J, K)
    expected = theta0 + (kr[:, :, None] * eps[:, None, :]).sum(0) / kr.sum(0)[:, None]
    torch.testing.assert_close(m.theta(), expected)
    # explicit one-hot shares (a pre-selection executed one primitive per trial)
    m2 = _line_momp(K=2, n_basis=3, bandwidth=1.0, n_best=20, adapt_exploration=False)
    m2.update(x, eps, r, shares=torch.eye(2, dtype=torch.float64), responsibilities=False)
    torch.testing.assert_close(m2.theta(), theta0 + eps)


def test_power_memory_ring_buffer_keeps_latest():
    mem = PoWERMemory(1, 1, memory=3, n_best=3)
    for v in range(5):
        mem.add(torch.full((1, 1, 1), float(v)), torch.ones(1, 1), torch.ones(1))
    assert mem.size == 3
    assert sorted(mem.theta[:, 0, 0].tolist()) == [2.0, 3.0, 4.0]


def _via_point_reward(m, eps):
    """Toy reaching task: pass through 0.8 at mid-movement (the demo passes through 0.5)."""
    x = torch.zeros(eps.shape[0], 1, dtype=torch.float64)
    with torch.no_grad():
        plan = m.plan(x, torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64),
                      torch.tensor(1.0, dtype=torch.float64), n_steps=101, dt=0.01, eps=eps)
    mid = plan.movement.y[:, 50, 0]
    return torch.exp(-((mid - 0.8) ** 2) / (2 * 0.1**2))


def test_power_raises_reward_on_toy_reaching_task():
    gains = []
    for seed in range(3):
        m = _line_momp(K=1, weight_std=50.0, offset_std=0.0, learn_offsets=False, n_best=10)
        g = torch.Generator().manual_seed(seed)
        x = torch.zeros(10, 1, dtype=torch.float64)
        first = last = None
        for it in range(15):
            eps = m.explore(x, generator=g)
            r = _via_point_reward(m, eps)
            m.update(x, eps, r)
            first = float(r.mean()) if it == 0 else first
        last = float(_via_point_reward(m, torch.zeros(1, m.n_params, dtype=torch.float64)))
        gains.append(last - first)
    assert sum(gains) / len(gains) > 0.2, gains


def test_plan_reaches_goal_plus_offset_and_mixes_by_gate():
    m = _line_momp(K=2)
    m.goal_offset.data[:] = torch.tensor([[0.0], [0.2]], dtype=torch.float64)
    x = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
    goal = torch.tensor([[2.0], [3.0]], dtype=torch.float64)
    plan = m.plan(x, torch.zeros(1, dtype=torch.float64), goal,
                  torch.tensor(1.0, dtype=torch.float64), n_steps=201, dt=0.01)
    end = plan.primitives.y[:, :, -1, 0]
    torch.testing.assert_close(end, goal + torch.tensor([0.0, 0.2], dtype=torch.float64),
                               atol=1e-3, rtol=0)
    mixed = (plan.gate[..., None, None] * plan.primitives.y).sum(1)
    torch.testing.assert_close(plan.movement.y, mixed)


def test_exploration_is_seeded_and_scaled():
    m = _line_momp(K=2, weight_std=3.0, offset_std=0.5)
    x = torch.zeros(4000, 1, dtype=torch.float64)
    e1 = m.explore(x, generator=torch.Generator().manual_seed(0))
    e2 = m.explore(x, generator=torch.Generator().manual_seed(0))
    assert torch.equal(e1, e2)
    assert abs(float(e1[:, :-1].std()) - 3.0) < 0.1
    assert abs(float(e1[:, -1].std()) - 0.5) < 0.03


def test_config_round_trip_is_bit_identical():
    m = _line_momp(K=2)
    x = torch.tensor([[0.3], [0.9]], dtype=torch.float64)
    eps = m.explore(x, generator=torch.Generator().manual_seed(1))
    m.update(x, eps, torch.tensor([0.9, 0.2], dtype=torch.float64))
    cfg = json.loads(json.dumps(m.config()))
    m2 = tm.MoMP(**cfg).double()
    m2.load_state_dict(m.state_dict())
    args = (x, torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64),
            torch.tensor(0.7, dtype=torch.float64))
    assert torch.equal(m.plan(*args, n_steps=50, dt=0.02).movement.y,
                       m2.plan(*args, n_steps=50, dt=0.02).movement.y)
    assert torch.equal(m.gamma, m2.gamma) and torch.equal(m.std, m2.std)


def test_bad_input_is_named():
    m = _line_momp(K=2)
    x = torch.zeros(2, 1, dtype=torch.float64)
    eps = m.explore(x)
    with pytest.raises(ValueError, match="rewards"):
        m.update(x, eps, torch.tensor([1.5, 0.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="rewards"):
        m.update(x, eps, torch.tensor([float("nan"), 0.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="eps"):
        m.update(x, eps[:, :3], torch.tensor([1.0, 0.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="x"):
        m.gate(torch.zeros(3, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="goal"):
        m.plan(x, torch.zeros(1, dtype=torch.float64), torch.zeros(2, 3, dtype=torch.float64), 1.0)
    with pytest.raises(ValueError, match="stimuli"):
        tm.MoMP(m.primitives, torch.zeros(3, 1), bandwidth=1.0)
    with pytest.raises(ValueError, match="bandwidth"):
        tm.MoMP(m.primitives, torch.zeros(2, 1), bandwidth=-1.0)
    with pytest.raises(TypeError, match="primitives"):
        tm.MoMP("not a dmp", torch.zeros(2, 1), bandwidth=1.0)


def test_gate_fitted_as_a_mixture_of_experts_finds_the_region_boundary():
    m = _line_momp(K=2, bandwidth=0.5)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(400, 1, generator=g, dtype=torch.float64) * 1.6 - 0.3
    # two regions with different linear outcomes; their boundary (0.7) is not the kernels' (0.5)
    t = torch.where(x < 0.7, 2 * x + 1, 3 - x)
    t = t + 0.01 * torch.randn(400, 1, generator=g, dtype=torch.float64)
    grid = torch.linspace(-0.3, 1.3, 161, dtype=torch.float64)[:, None]
    kernel_boundary = grid[(m.gate(grid)[:, 0] < 0.5).nonzero()[0]].item()
    hist = m.fit_gate(x, t)
    boundary = grid[(m.gate(grid)[:, 0] < 0.5).nonzero()[0]].item()
    assert abs(kernel_boundary - 0.5) < 0.02
    assert abs(boundary - 0.7) < 0.05                     # 5 % of the input range
    ll = torch.tensor(hist.loglik)
    assert bool((ll[1:] >= ll[:-1] - 1e-9 * ll[:-1].abs()).all())   # EM never decreases
    # component i stays primitive i's: each primitive keeps its own stimulus
    assert m.gate(m.stimuli)[0, 0] > 0.5 and m.gate(m.stimuli)[1, 1] > 0.5
    # the fitted gate is part of the model: config + state_dict round trip
    cfg = json.loads(json.dumps(m.config()))
    m2 = tm.MoMP(**cfg).double()
    m2.load_state_dict(m.state_dict())
    assert torch.equal(m.gate(grid), m2.gate(grid))
    with pytest.raises(ValueError, match="gate_model"):
        tm.MoMP(m.primitives, m.stimuli, 0.5, gate_model=tm.MixtureOfExperts(1, 1, 3))


def test_momp_argument_errors_name_the_argument():
    m = _line_momp(K=2)
    assert m.resp_n.dtype == m.gamma.dtype == torch.float64  # the primitives' dtype
    with pytest.raises(ValueError, match="xi"):
        _line_momp(K=2, xi=-1.0)
    nan = torch.tensor([float("nan")], dtype=torch.float64)
    one = torch.ones(1, dtype=torch.float64)
    with pytest.raises(ValueError, match="x"):
        m.gate(nan[:, None])
    with pytest.raises(ValueError, match="y0"):
        m.rollouts(nan, one, 1.0)
    with pytest.raises(ValueError, match="goal"):
        m.rollouts(one * 0, nan, 1.0)
    with pytest.raises((TypeError, ValueError), match="tau"):
        m.rollouts(one * 0, one, "slow")
    x = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
    r = torch.tensor([1.0, 0.5], dtype=torch.float64)
    with pytest.raises(ValueError, match="weight"):
        m.update_responsibilities(x, r, weight=torch.tensor([1.0, -0.5], dtype=torch.float64))
    # fractional trial weights (imagined trials count less): the weighted sums of eq. 2.59-2.60
    g = m.gate(x)
    w = torch.tensor([0.5, 0.25], dtype=torch.float64)
    m.update_responsibilities(x, r, weight=w)
    torch.testing.assert_close(m.resp_n, (g * w[:, None]).sum(0))
    torch.testing.assert_close(m.resp_s, (g * (w * r)[:, None]).sum(0))
    mem = PoWERMemory(2, 1)
    with pytest.raises(ValueError, match=r"got \(1, 3\) and \(1,\)"):
        mem.add(torch.zeros(1, 2, 1), torch.zeros(1, 3), torch.zeros(1))
