"""Test-session settings: one intra-op thread (the suite's tensors are small; on a shared 2-core
machine extra threads only contend), and a headless matplotlib backend."""

import contextlib
import os

os.environ.setdefault("MPLBACKEND", "Agg")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture
def assert_each_alone():
    """``check(run, q_ref, dt)``: every trajectory of a batched execution ``run(q_ref, dt)``
    (``q_ref (B, T, n)``, ``dt (B,)``) equals ``run(q_ref[i], dt[i])`` alone, bit for bit within
    ``rowwise.batch_invariant()`` (what a distributed practice needs), to rounding outside it
    (BLAS rounds by batch size). Returns the batch's ``q`` (outside the mode)."""
    from torchmi._rowwise import batch_invariant

    def check(run, q_ref, dt):
        for invariant in (True, False):
            with torch.no_grad(), batch_invariant() if invariant else contextlib.nullcontext():
                q, qd = run(q_ref, dt)
                alone = [run(q_ref[i], float(dt[i])) for i in range(len(dt))]
            for i, (qi, qdi) in enumerate(alone):
                if invariant:
                    assert torch.equal(q[i], qi) and torch.equal(qd[i], qdi), i
                else:
                    torch.testing.assert_close(q[i], qi, rtol=1e-12, atol=1e-12)
                    torch.testing.assert_close(qd[i], qdi, rtol=1e-12, atol=1e-10)
        return q
    return check
