"""Distributed fits on two CPU processes (gloo): the union of the shards equals one process.

One spawn runs every case (starting processes dominates the cost); each case fits the same
model on rank-ordered shards of one data set, and every rank saves what the test compares with
the single-process fit of the concatenated data. The Lightning cases run ``MoERun`` under
Lightning's DDP strategy in the same two processes (``RANK``/``LOCAL_RANK``/``WORLD_SIZE`` set,
as torchrun does), on :class:`SineData`'s per-rank shards.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

import torchmi as tm
from torchmi._distributed import Collective
from torchmi.errors import RankError

F64 = torch.float64
SPLIT = 230  # unequal shards: rank 0 holds points [0, 230), rank 1 the rest of 400

CASES = {
    # name: (model kwargs, fit method, fit kwargs)
    "gaussian_kmeans": (dict(gate="gaussian"), "em", dict(n_iter=25, init="kmeans")),
    "gaussian_sections": (dict(gate="gaussian", gate_covariance="diag"), "em",
                          dict(n_iter=25, init="sections")),
    "gaussian_random": (dict(gate="gaussian", expert_covariance="spherical"), "em",
                        dict(n_iter=25, init="random")),
    "softmax_kmeans": (dict(gate="softmax"), "em", dict(n_iter=10, init="kmeans")),
    "gradient_adam": (dict(gate="gaussian"), "gradient",
                      dict(n_iter=40, init="sections", lr=2e-2)),
    "gradient_lbfgs_softmax": (dict(gate="softmax"), "gradient",
                               dict(n_iter=8, init="kmeans", optimizer="lbfgs")),
    # each rank streams its block of .npy files; reference: in-memory EM from the same start
    "stream_exact": (dict(gate="gaussian"), "stream", dict(n_iter=20, tol=0, init=None)),
}


def data(n: int = 400) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(7)
    x = torch.rand(n, 2, generator=g, dtype=F64) * 4 - 2
    t = torch.stack([torch.sin(2 * x[:, 0]) + x[:, 1], torch.cos(x[:, 1]) * x[:, 0]], 1)
    return x, t + 0.1 * torch.randn(n, 2, generator=g, dtype=F64)


def fit(name: str, x: torch.Tensor, t: torch.Tensor, group=None, folder: str = ""
        ) -> tuple[dict, list]:
    kwargs, method, fit_kwargs = CASES[name]
    model = tm.MixtureOfExperts(2, 2, 4, **kwargs).double()
    g = torch.Generator().manual_seed(3)
    if method == "stream":
        full_x, full_t = data()
        model.initialize(full_x, full_t, "kmeans", generator=g)   # the same start everywhere
        if group is None:
            return model.state_dict(), model.fit_em(full_x, full_t, **fit_kwargs).loglik
        chunks = tm.NpyChunks(f"{folder}/x.npy", f"{folder}/t.npy", chunk_size=60, dtype=F64,
                              process_group=group)
        return model.state_dict(), model.fit_em_stream(chunks, process_group=group,
                                                       **fit_kwargs).loglik
    fn = model.fit_em if method == "em" else model.fit_gradient
    hist = fn(x, t, generator=g, process_group=group, **fit_kwargs)
    return model.state_dict(), hist.loglik


LIGHTNING_CASES = {"lightning_em": ("em", 12), "lightning_adam": ("gradient", 25)}


def lightning_fit(name: str, devices: int) -> dict:
    import lightning as L

    from torchmi.training import MoERun, SineData

    method, steps = LIGHTNING_CASES[name]
    run = MoERun(tm.MixtureOfExperts(1, 1, 3), method=method, init="sections", lr=2e-2)
    data = SineData(n=301, steps_per_epoch=steps)  # 301: unequal shards (150 + 151)
    trainer = L.Trainer(accelerator="cpu", devices=devices,
                        strategy="ddp" if devices > 1 else "auto", precision="64-true",
                        max_steps=steps, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False,
                        limit_val_batches=0, deterministic=True)
    trainer.fit(run, datamodule=data)
    return run.model.state_dict()


def mental_fit(devices: int, body: bool = False) -> tuple[dict, list]:
    """A tiny MentalTrainingRun (batches of 5 trials split 2 + 3 over two ranks); ``body``:
    through the two-link arm body and a learned self-model, as ``torchmi catch``, in one cycle
    (physical practice, capture, imagined practice; seed 3: most batches hold a block whose
    episodes all take fewer servo substeps than the batch's longest, 2 vs 3)."""
    import lightning as L

    from torchmi.training import MentalTrainingRun

    cycles, seed = (1, 3) if body else (2, 0)
    run = MentalTrainingRun(eta=5, chi=10, cycles=cycles, batch_size=5, n_eval=20, fit_iter=3,
                            seed=seed, body=body, body_model="learned", body_fit_iter=2)
    trainer = L.Trainer(accelerator="cpu", devices=devices,
                        strategy="ddp" if devices > 1 else "auto", max_epochs=cycles,
                        logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=0, deterministic=True)
    trainer.fit(run)
    parts = {"": run.model, "world_model.": run.world_model,
             "body_model.": getattr(run, "body_model", None)}
    state = {prefix + k: v for prefix, module in parts.items() if module is not None
             for k, v in module.state_dict().items()}
    return state, [vars(r) for r in run.records]


def lightning_bad_shard(folder: str) -> tuple[str, dict, list]:
    """MoERun on NpyData whose rank-1 rows hold a NaN: the error, and what was checkpointed."""
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint

    from torchmi.training import AtomicCheckpointIO, MoERun, NpyData

    run = MoERun(tm.MixtureOfExperts(2, 2, 4), init="sections", chunked=True)
    data = NpyData(f"{folder}/x.npy", f"{folder}/bad_t.npy", chunk_size=60, dtype="float64")
    ckpt = Path(folder) / "ckpt_bad"
    trainer = L.Trainer(accelerator="cpu", devices=2, strategy="ddp", precision="64-true",
                        max_steps=3, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, plugins=[AtomicCheckpointIO()],
                        callbacks=[ModelCheckpoint(dirpath=ckpt, save_last=True)])
    try:
        trainer.fit(run, datamodule=data)
    except RankError as exc:
        return str(exc), exc.failures, sorted(p.name for p in ckpt.glob("*")) if ckpt.exists() \
            else []
    return "", {}, []


def _worker(rank: int, port: int, out: str, folder: str) -> None:
    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      LOCAL_RANK=str(rank), WORLD_SIZE="2", NODE_RANK="0")
    dist.init_process_group("gloo", rank=rank, world_size=2)
    try:
        x, t = data()
        part = slice(0, SPLIT) if rank == 0 else slice(SPLIT, None)
        results = {name: fit(name, x[part], t[part], dist.group.WORLD, folder)
                   for name in CASES}
        # every rank holds the same model
        ref = torch.cat([v.flatten() for v in results["softmax_kmeans"][0].values()])
        assert torch.equal(Collective(dist.group.WORLD).max(ref), ref)
        # a bad shard (NaN on rank 1) stops both ranks with an error naming rank 1
        bad = t[part].clone()
        if rank == 1:
            bad[3, 0] = float("nan")
        try:
            tm.MixtureOfExperts(2, 2, 4).double().fit_em(x[part], bad, n_iter=2,
                                                        process_group=dist.group.WORLD)
            results["error"] = None
        except RankError as exc:
            results["error"] = (str(exc), exc.failures)
        # a NaN in rank 1's block of a streamed file: every rank stops, naming rank 1 and the file
        try:
            chunks = tm.NpyChunks(f"{folder}/x.npy", f"{folder}/bad_t.npy", chunk_size=60,
                                  dtype=F64, process_group=dist.group.WORLD)
            tm.MixtureOfExperts(2, 2, 4).double().fit_em_stream(chunks, n_iter=2, init=None,
                                                                process_group=dist.group.WORLD)
            results["stream_error"] = None
        except RankError as exc:
            results["stream_error"] = (str(exc), exc.failures)
        for name in LIGHTNING_CASES:
            results[name] = (lightning_fit(name, 2), [])
        results["mental"] = mental_fit(2)
        results["mental_body"] = mental_fit(2, body=True)
        results["lightning_bad_shard"] = lightning_bad_shard(folder)
        torch.save(results, f"{out}.{rank}")
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def two_process_results(tmp_path_factory) -> list[dict]:
    tmp = tmp_path_factory.mktemp("dist")
    with socket.socket() as sock:  # a free port for the rendezvous
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    x, t = data()
    tm.save_npy_chunks(x, t, tmp)
    t[300, 1] = float("nan")                                   # row 300: rank 1's block
    np.save(tmp / "bad_t.npy", t.numpy())
    mp.spawn(_worker, args=(port, str(tmp / "out"), str(tmp)), nprocs=2, join=True)
    return [torch.load(Path(f"{tmp / 'out'}.{r}"), weights_only=False) for r in range(2)]


@pytest.mark.parametrize("name", [*CASES, *LIGHTNING_CASES])
def test_two_processes_equal_one(two_process_results, name):
    if name in LIGHTNING_CASES:
        state, loglik = lightning_fit(name, 1), []
    else:
        x, t = data()
        state, loglik = fit(name, x, t)
    for rank in range(2):
        d_state, d_loglik = two_process_results[rank][name]
        for key, value in state.items():
            if key == "gate_weight":
                # softmax logits are defined up to a shift over experts, and a gate that turns
                # into hard boundaries (weights in the hundreds) is ill-conditioned in its
                # parameters, not in its probabilities: compare those to 1e-9, the weights to
                # 1e-7 (one-process fits of this case move them by 1.4e-8 when x moves by one
                # ulp, so summing the shards' moments in another order moves them as much)
                gate = tm.MixtureOfExperts(2, 2, 4, gate="softmax").double()
                probs = [gate.load_state_dict(st) or gate.gate(data()[0]) for st in
                         (state, d_state)]
                torch.testing.assert_close(probs[1], probs[0], rtol=0, atol=1e-9)
                shift = [w - w.mean(0) for w in (value, d_state[key])]
                assert float((shift[1] - shift[0]).norm() / shift[0].norm()) < 1e-7
                continue
            torch.testing.assert_close(d_state[key], value, rtol=1e-9, atol=1e-9 * (
                1 + float(value.abs().max())), msg=f"{name}: {key} on rank {rank}")
        torch.testing.assert_close(torch.tensor(d_loglik), torch.tensor(loglik), rtol=1e-9,
                                   atol=0)


@pytest.mark.parametrize("body", [False, True])
def test_mental_training_across_two_processes_is_bit_identical(two_process_results, body):
    # bit for bit: each rank's block of a batch's episodes rounds as in the whole batch (the
    # episode path's products and atan2 are batch-invariant, and with a body every episode
    # runs on its own servo substeps, tests/test_tasks.py), so the gathered trials, the PoWER
    # updates, the world model fitted on the gathered flights and the self-model fitted on
    # the gathered executions equal the one-process run's
    state, records = mental_fit(1, body)
    # imagined practice ran in every cycle (validation may halve it after cycle 1)
    assert all(r["imagined_throws"] > 0 for r in records)
    assert any(k.startswith("body_model.") for k in state) == body
    for rank in range(2):
        d_state, d_records = two_process_results[rank]["mental_body" if body else "mental"]
        assert d_state.keys() == state.keys()
        for key, value in state.items():
            assert torch.equal(d_state[key], value), f"{key} differs on rank {rank}"
        assert str(d_records) == str(records)   # NaN-safe comparison of the cycle records


def test_bad_shard_stops_every_rank_naming_it(two_process_results):
    for rank in range(2):
        message, failures = two_process_results[rank]["error"]
        assert list(failures) == [1]
        assert "rank 1" in message and "NaN" in message and "t:" in message


def test_bad_streamed_file_stops_every_rank_naming_rank_and_file(two_process_results):
    for rank in range(2):
        message, failures = two_process_results[rank]["stream_error"]
        assert list(failures) == [1]
        assert "rank 1: NonFiniteError" in message and "bad_t.npy" in message
        assert "first at row 300" in message


def test_lightning_run_with_a_bad_shard_stops_before_any_checkpoint(two_process_results):
    for rank in range(2):
        message, failures, written = two_process_results[rank]["lightning_bad_shard"]
        assert list(failures) == [1], message
        assert "bad_t.npy" in message and "rank 1: NonFiniteError" in message
        assert written == []


def test_single_process_collective_is_identity():
    c = Collective()
    v = torch.arange(3.0)
    assert c.world_size == 1 and torch.equal(c.sum1(v), v) and torch.equal(c.cat(v), v)
    with pytest.raises(ZeroDivisionError):
        c.checked(lambda: 1 / 0, "dividing")
    with pytest.raises(ValueError, match="process_group: torch.distributed is not initialised"):
        Collective(object())
