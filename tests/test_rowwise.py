"""Batch invariance of ``torchmi._rowwise`` (the products a distributed practice relies on):
a row's bits must not depend on how many rows are computed with it, nor on the operands'
memory layout (independent truth: the same row computed alone)."""

import pytest
import torch

import torchmi as tm
from torchmi import _rowwise as rw

BLOCKS = (slice(0, 1), slice(4, 5), slice(8, 9), slice(1, 3), slice(3, 7), slice(0, 8))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_products_of_a_block_equal_the_whole_batchs_rows(dtype):
    g = torch.Generator().manual_seed(0)
    w1, b1 = torch.randn(32, 6, generator=g, dtype=dtype), torch.randn(32, 1, generator=g,
                                                                        dtype=dtype)
    w2, b2 = torch.randn(3, 32, generator=g, dtype=dtype), torch.randn(3, 1, generator=g,
                                                                       dtype=dtype)
    x = torch.randn(6, 9, generator=g, dtype=dtype)            # batch-last, as the flights
    xt = torch.randn(9, 6, generator=g, dtype=dtype).T         # batch-last, ball-major memory

    def layers(x):  # the graybox's two layers, the second on the first's (strided) output
        return rw.addmm(b2, w2, rw.addmm(b1, w1, x).sigmoid_())

    with rw.batch_invariant():
        for inp in (x, xt):
            whole = layers(inp)
            for rows in BLOCKS:
                assert torch.equal(layers(inp[:, rows]), whole[:, rows]), rows
                assert torch.equal(layers(inp[:, rows].contiguous()), whole[:, rows]), rows
        a = torch.randn(9, 32, generator=g, dtype=dtype)
        whole_lin, whole_mm = rw.linear(a, w2), rw.matmul(a, w2.T)
        for rows in BLOCKS:
            assert torch.equal(rw.linear(a[rows], w2), whole_lin[rows]), rows
            assert torch.equal(rw.matmul(a[rows], w2.T), whole_mm[rows]), rows
    # outside the mode addmm is BLAS's (the same values to rounding)
    torch.testing.assert_close(layers(x), torch.addmm(b2, w2, torch.addmm(b1, w1, x).sigmoid()))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_spinning_graybox_catch_point_of_a_block_equals_the_batchs(dtype):
    # the perception of a practice episode (no-grad batch-last flights, tangents, chord) with
    # per-throw spin acting: every block gives the whole batch's catch points bit for bit
    g = torch.Generator().manual_seed(0)
    physics = tm.BallPhysics(drag=0.05, spin_std=0.1, noise_std=0.002)
    wm = tm.WorldModel("graybox").fit(physics.throw(10, generator=g), n_iter=15)
    model = tm.WorldModel(**wm.config()).to(dtype)
    model.load_state_dict(wm.state_dict())
    balls = tm.BallPhysics(drag=0.05, spin_std=0.1, noise_std=0.002, dtype=dtype).throw(
        9, generator=g)
    obs = balls.head(0.25)

    def perceive(rows):
        with rw.batch_invariant(), torch.no_grad():
            t_obs = obs.times[rows] if obs.times.ndim > 1 else obs.times
            out = model.catch_point(t_obs, obs.pos[rows], balls.t, mask=obs.mask[rows])
        return [x for x in out if isinstance(x, torch.Tensor)]

    whole = perceive(slice(0, 9))
    assert bool(torch.isfinite(whole[0]).any())
    for rows in BLOCKS:
        for got, want in zip(perceive(rows), whole, strict=True):
            assert torch.equal(got.nan_to_num(), want[rows].nan_to_num()), rows
