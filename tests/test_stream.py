"""Streamed EM (memory-mapped .npy chunks): exact = in memory; stepwise approaches it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import torchmi as tm
from torchmi.errors import DataFormatError, NonFiniteError

F64 = torch.float64


def waves(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g, dtype=F64) * 4 - 2
    t = torch.stack([torch.sin(2 * x[:, 0]) + x[:, 1], torch.cos(x[:, 1]) * x[:, 0]], 1)
    return x, t + 0.1 * torch.randn(n, 2, generator=g, dtype=F64)


def start(x, t, k=6) -> tm.MixtureOfExperts:
    m = tm.MixtureOfExperts(2, 2, k).double()
    m.initialize(x[:1000], t[:1000], "kmeans", generator=torch.Generator().manual_seed(1))
    return m


def copy(m: tm.MixtureOfExperts) -> tm.MixtureOfExperts:
    out = tm.MixtureOfExperts(**m.config()).double()
    out.load_state_dict(m.state_dict())
    return out


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    x, t = waves(6000, 0)
    return x, t, tm.save_npy_chunks(x, t, tmp_path_factory.mktemp("npy"))


def test_exact_streamed_em_equals_in_memory(files):
    x, t, (xp, tp) = files
    chunks = tm.NpyChunks(xp, tp, chunk_size=700, dtype=F64)
    assert len(chunks) == 9 and sum(b - a for a, b in chunks.bounds()) == 6000
    m0 = start(x, t)
    a, b = copy(m0), copy(m0)
    ha = a.fit_em(x, t, n_iter=15, tol=0, init=None)
    hb = b.fit_em_stream(chunks, n_iter=15, tol=0, init=None)
    for key, value in a.state_dict().items():
        torch.testing.assert_close(b.state_dict()[key], value, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(hb.loglik, ha.loglik, rtol=1e-12)
    np.testing.assert_allclose(hb.rmse, ha.rmse, rtol=1e-10)
    # any re-iterable of tensor chunks works the same
    c = copy(m0)
    c.fit_em_stream([(x[:2500], t[:2500]), (x[2500:], t[2500:])], n_iter=15, tol=0, init=None)
    torch.testing.assert_close(c.expert_weight, a.expert_weight, rtol=1e-9, atol=1e-12)


def test_stepwise_em_approaches_the_exact_fit_on_held_out_data(files):
    x, t, (xp, tp) = files
    xh, th = waves(3000, 1)
    m0 = start(x, t)
    exact = copy(m0)
    exact.fit_em(x, t, n_iter=100, init=None)
    held = [float(exact.joint_log_prob(xh, th).detach().mean())]
    for passes in (1, 3):
        m = copy(m0)
        hist = m.fit_em_stream(tm.NpyChunks(xp, tp, chunk_size=100, dtype=F64), n_iter=passes,
                               init=None, method="stepwise")
        assert hist.method == "stepwise_em" and len(hist.loglik) == passes
        held.append(float(m.joint_log_prob(xh, th).detach().mean()))
    start_ll = float(m0.joint_log_prob(xh, th).detach().mean())
    # one pass already recovers most of the gap from the initialisation; more passes approach
    # the exact fit (a mixture: a worse local optimum is possible in principle, not here)
    assert held[1] > start_ll + 0.8 * (held[0] - start_ll)
    assert held[0] - held[2] < 0.03


def test_stream_rejects_nan_naming_the_file_and_rows(tmp_path):
    x, t = waves(500, 2)
    t[321, 1] = float("nan")
    xp, tp = tm.save_npy_chunks(x, t, tmp_path)
    with pytest.raises(NonFiniteError, match=r"t\.npy: NaN/Inf in rows \[300, 400\) "
                                             r"\(first at row 321\)"):
        tm.MixtureOfExperts(2, 2, 3).double().fit_em_stream(
            tm.NpyChunks(xp, tp, chunk_size=100, dtype=F64), n_iter=2)


def test_stream_argument_errors(tmp_path):
    x, t = waves(100, 3)
    xp, tp = tm.save_npy_chunks(x, t, tmp_path)
    np.save(tmp_path / "short.npy", t[:50].numpy())
    with pytest.raises(DataFormatError, match="t_path: .*short.npy has 50 rows"):
        tm.NpyChunks(xp, tmp_path / "short.npy")
    with pytest.raises(DataFormatError, match="x_path: expected a .npy file"):
        tm.NpyChunks(tmp_path / "x.csv", tp)
    with pytest.raises(ValueError, match="gate: fit_em_stream needs gate='gaussian'"):
        tm.MixtureOfExperts(2, 2, 3, gate="softmax").fit_em_stream(tm.NpyChunks(xp, tp))
    with pytest.raises(ValueError, match="alpha: expected 0.5 < alpha <= 1"):
        tm.MixtureOfExperts(2, 2, 3).fit_em_stream(tm.NpyChunks(xp, tp), method="stepwise",
                                                   alpha=0.3)
    # explicit row blocks in order are the file
    parts = [tm.NpyChunks(xp, tp, chunk_size=7, rows=slice(a, b)) for a, b in ((0, 33),
                                                                              (33, 100))]
    got = torch.cat([c[0] for p in parts for c in p])
    torch.testing.assert_close(got, x.to(got.dtype))


def test_lightning_chunked_em_on_npy_data_equals_fit_em_stream(files):
    import lightning as L

    from torchmi.training import MoERun, NpyData

    x, t, (xp, tp) = files
    run = MoERun(tm.MixtureOfExperts(2, 2, 4), init="sections", chunked=True)
    data = NpyData(str(xp), str(tp), chunk_size=1500, dtype="float64")
    trainer = L.Trainer(accelerator="cpu", devices=1, precision="64-true", max_steps=6,
                        logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False)
    trainer.fit(run, datamodule=data)
    assert trainer.global_step == 6 and trainer.current_epoch == 6
    ref = tm.MixtureOfExperts(2, 2, 4).double()
    ref.fit_em_stream(tm.NpyChunks(xp, tp, chunk_size=1500, dtype=F64), n_iter=6, tol=0,
                      init="sections")
    for key, value in ref.state_dict().items():
        torch.testing.assert_close(run.model.state_dict()[key], value, rtol=1e-9, atol=1e-12)
