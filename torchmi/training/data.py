"""LightningDataModules for torchmi's runs: the seed's sine data, demonstrations, throws.

Every dataset here is small and lives in memory; a batch is the whole split (EM, closed-form
fits and rollouts over all throws are full-batch), as a tuple or dict of tensors that Lightning
moves to the module's device. Under a multi-process strategy (DDP) every rank is served every
batch (no distributed sampler splits the steps); :class:`SineData` serves each rank its own
shard of the points instead, and :class:`NpyData` streams each rank's shard of ``.npy`` files.
"""

from __future__ import annotations

import math
from pathlib import Path

import lightning as L
import torch
from torch.utils.data import DataLoader, IterableDataset

from .._distributed import Collective, world_group

__all__ = ["DemoData", "NpyData", "RecordedThrowsData", "SimulatedThrowsData", "SineData",
           "batch_throws", "throws_batch"]


class _Whole(IterableDataset):
    """The whole split as one item, served ``repeat`` times (one batch = one full-batch step).

    Iterable, so that Lightning never puts a distributed sampler in front of it: under DDP
    every rank takes every step (a run that shards its data serves each rank its shard)."""

    def __init__(self, item, repeat: int = 1) -> None:
        self.item, self.repeat = item, repeat

    def __len__(self) -> int:
        return self.repeat

    def __iter__(self):
        return (self.item for _ in range(self.repeat))


def shard_rows(n: int) -> slice:
    """This process's contiguous block of ``n`` rows under ``torch.distributed`` (rank ``r`` of
    ``R`` gets rows ``[r n // R, (r + 1) n // R)``, so the shards in rank order are the data);
    all rows in a single process."""
    comm = Collective(world_group())
    return slice(comm.rank * n // comm.world_size, (comm.rank + 1) * n // comm.world_size)


def _loader(item, repeat: int = 1) -> DataLoader:
    return DataLoader(_Whole(item, repeat), batch_size=None, shuffle=False)


class SineData(L.LightningDataModule):
    """The seed's MoE experiment (§5.2.2): ``t = sin(x) + noise``, ``x ~ U(0, 2 pi)``.

    Drawn by :func:`torchmi.moe.datasets.sine_data`. Batches are ``(x, t, t_true)``, each
    (N, 1): inputs, noisy targets and the noise-free ``sin(x)`` (the RMSE of eq. 5.3 is measured
    against it). The validation/test split is drawn independently with the same size. Under
    DDP each rank gets its block of the points (:func:`shard_rows`), and :class:`MoERun` sums
    the fit's statistics over the ranks.

    Args:
        n: points per split. noise: standard deviation of the additive Gaussian noise.
        seed: seed of the data generator (independent of the run's seed).
        steps_per_epoch: full-batch training steps per epoch (an epoch ends in validation and
            a checkpoint, so fewer, longer epochs keep many-step runs cheap).
    """

    def __init__(self, n: int = 300, noise: float = 0.05, seed: int = 0,
                 steps_per_epoch: int = 1) -> None:
        super().__init__()
        if steps_per_epoch < 1:
            raise ValueError(f"steps_per_epoch: expected a positive int, got {steps_per_epoch}")
        self.save_hyperparameters()
        self.n, self.noise, self.seed, self.steps_per_epoch = n, noise, seed, steps_per_epoch

    def _split(self, index: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        from ..moe.datasets import sine_data

        g = torch.Generator().manual_seed(self.seed * 1000 + index)
        rows = shard_rows(self.n)
        return tuple(v[rows] for v in sine_data(self.n, self.noise, generator=g))

    def train_dataloader(self) -> DataLoader:
        return _loader(self._split(0), self.steps_per_epoch)

    def val_dataloader(self) -> DataLoader:
        return _loader(self._split(1))

    def test_dataloader(self) -> DataLoader:
        return _loader(self._split(2))

    predict_dataloader = test_dataloader


class _Chunks(IterableDataset):
    """The chunks of a :class:`~torchmi.moe.NpyChunks` as one pass (one epoch)."""

    def __init__(self, chunks) -> None:
        self.chunks = chunks

    def __len__(self) -> int:
        return len(self.chunks)

    def __iter__(self):
        return iter(self.chunks)


class NpyData(L.LightningDataModule):
    """``(x, t)`` streamed from memory-mapped ``.npy`` files in chunks (data larger than memory).

    Each training batch is one chunk ``(x (n, D), t (n, O))`` of :class:`~torchmi.moe.NpyChunks`
    and an epoch is one pass over the file; under DDP each rank streams its own block of rows
    (as many chunks on every rank). With ``MoERun(method="em", chunked=True)`` an epoch is one
    exact EM iteration. ``setup`` reads this rank's rows once and checks them: a bad shard (NaN,
    unreadable file) stops every rank with :class:`~torchmi.errors.RankError` naming the rank and
    the file, before any step or checkpoint.

    Args:
        x_path, t_path: training arrays (N, D) and (N, O).
        val_x_path, val_t_path: optional held-out arrays (default: no validation).
        chunk_size: rows per chunk. dtype: ``"float64"`` or ``"float32"`` (default: torch's).
    """

    def __init__(self, x_path: str, t_path: str, val_x_path: str | None = None,
                 val_t_path: str | None = None, chunk_size: int = 1 << 16,
                 dtype: str | None = None) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.paths = (x_path, t_path)
        self.val_paths = (val_x_path, val_t_path) if val_x_path and val_t_path else None
        self.chunk_size = chunk_size
        self.dtype = getattr(torch, dtype) if dtype else None
        self.train = self.val = None

    def _chunks(self, paths):
        from ..moe import NpyChunks

        return NpyChunks(*paths, chunk_size=self.chunk_size, dtype=self.dtype,
                         process_group=world_group())

    def setup(self, stage: str | None = None) -> None:
        comm = Collective(world_group())
        for attr, paths in (("train", self.paths), ("val", self.val_paths)):
            if paths is None or getattr(self, attr) is not None:
                continue

            def check(paths=paths):
                chunks = self._chunks(paths)
                for _ in chunks:   # one read of this rank's rows: NpyChunks checks each chunk
                    pass
                return chunks

            setattr(self, attr, comm.checked(check, f"reading {paths[0]}, {paths[1]}"))

    def train_dataloader(self) -> DataLoader:
        return DataLoader(_Chunks(self.train), batch_size=None)

    def val_dataloader(self) -> DataLoader:
        return DataLoader(_Chunks(self.val), batch_size=None) if self.val else []


_SHAPES = ("min_jerk_sine", "min_jerk", "parabola")


def synthetic_demo(shape: str, n_steps: int, n_dims: int, duration: float) -> torch.Tensor:
    """A smooth demonstration (n_steps, n_dims) from 0 to 1 (plus 0.5, 1, ... per extra dim).

    ``"min_jerk"``: the minimum-jerk profile ``10 s^3 - 15 s^4 + 6 s^5``; ``"min_jerk_sine"``:
    that plus ``0.3 sin(2 pi s)`` (a detour, as the seed's sine-like demonstration);
    ``"parabola"``: ``s`` plus a bump ``s (1 - s)``.
    """
    if shape not in _SHAPES:
        raise ValueError(f"shape: expected one of {_SHAPES}, got {shape!r}")
    s = torch.linspace(0.0, 1.0, n_steps).unsqueeze(-1)
    goal = 1.0 + 0.5 * torch.arange(n_dims)
    mj = 10 * s**3 - 15 * s**4 + 6 * s**5
    if shape == "min_jerk":
        path = mj * goal
    elif shape == "min_jerk_sine":
        path = mj * goal + 0.3 * torch.sin(2 * math.pi * s)
    else:
        path = s * goal + s * (1 - s)
    return path


def read_demo(path: str | Path) -> tuple[torch.Tensor, float]:
    """Read a demonstration file; returns the trajectory (T, D) or (B, T, D) and its time step.

    ``.csv``: a header, then rows ``t, y_1, ..., y_D`` (uniform time step). ``.pt``: a dict
    ``{"y": tensor (T, D) or (B, T, D), "dt": float}`` saved with ``torch.save`` (read with
    ``weights_only=True``).
    """
    path = Path(path)
    if path.suffix == ".csv":
        rows = [line.split(",") for line in path.read_text().splitlines()[1:] if line.strip()]
        try:
            data = torch.tensor([[float(v) for v in row] for row in rows])
        except ValueError as exc:
            raise ValueError(f"path: {path} must hold a header then numeric rows t,y1,...") from exc
        if data.ndim != 2 or data.shape[0] < 2 or data.shape[1] < 2:
            raise ValueError(f"path: {path} needs >= 2 rows of t,y1,...; got shape "
                             f"{tuple(data.shape)}")
        return data[:, 1:], float(data[1, 0] - data[0, 0])
    if path.suffix == ".pt":
        obj = torch.load(path, weights_only=True)
        if not (isinstance(obj, dict) and "y" in obj and "dt" in obj):
            raise ValueError(f"path: {path} must hold a dict with keys 'y' and 'dt'")
        return obj["y"], float(obj["dt"])
    raise ValueError(f"path: expected a .csv or .pt demonstration file, got {path}")


class DemoData(L.LightningDataModule):
    """Demonstrations for DMP imitation, from a file or a built-in smooth shape.

    Batches are dicts ``{"y": (T, D) or (B, T, D), "dt": ()}``; every split is the same demo
    (imitation is judged by how well it is reproduced).

    Args:
        path: a ``.csv`` or ``.pt`` file (see :func:`read_demo`); None: the built-in ``shape``.
        shape: ``"min_jerk_sine"``, ``"min_jerk"`` or ``"parabola"`` (used when path is None).
        n_steps, n_dims, duration: size and length in seconds of the built-in demo.
    """

    def __init__(self, path: str | None = None, shape: str = "min_jerk_sine", n_steps: int = 501,
                 n_dims: int = 2, duration: float = 1.0) -> None:
        super().__init__()
        self.save_hyperparameters()
        if path is None:
            self.y = synthetic_demo(shape, n_steps, n_dims, duration)
            self.dt = duration / (n_steps - 1)
        else:
            self.y, self.dt = read_demo(path)
        self.y = self.y.to(torch.get_default_dtype())

    def _batch(self) -> dict[str, torch.Tensor]:
        return {"y": self.y, "dt": torch.tensor(self.dt, dtype=self.y.dtype)}

    def train_dataloader(self) -> DataLoader:
        return _loader(self._batch())

    def val_dataloader(self) -> DataLoader:
        return _loader(self._batch())

    test_dataloader = val_dataloader
    predict_dataloader = val_dataloader


def throws_batch(balls) -> dict[str, torch.Tensor]:
    """A :class:`~torchmi.BallTrajectories` as a dict of tensors ``t, pos, mask`` for batching."""
    return {"t": balls.t, "pos": balls.pos, "mask": balls.mask}


def batch_throws(batch: dict[str, torch.Tensor]):
    """The inverse of :func:`throws_batch`: a batch dict back to ``BallTrajectories``."""
    from ..world import BallTrajectories

    return BallTrajectories(batch["t"], batch["pos"], mask=batch["mask"])


class SimulatedThrowsData(L.LightningDataModule):
    """Throws from the ground-truth simulator :class:`~torchmi.BallPhysics`.

    Batches are dicts ``{"t": (n, T) or (T,), "pos": (n, T, 3), "mask": (n, T)}``.

    Args:
        n_train, n_val: throws per split. seed: seed of the throw generator.
        physics: keyword arguments of :class:`~torchmi.BallPhysics` (gravity, drag, noise_std...).
    """

    def __init__(self, n_train: int = 32, n_val: int = 16, seed: int = 0,
                 physics: dict | None = None) -> None:
        super().__init__()
        self.save_hyperparameters()
        from ..world import BallPhysics

        self.world = BallPhysics(**(physics or {}))
        self.n_train, self.n_val, self.seed = n_train, n_val, seed

    def _split(self, n: int, index: int) -> dict[str, torch.Tensor]:
        g = torch.Generator().manual_seed(self.seed * 1000 + index)
        return throws_batch(self.world.throw(n, generator=g))

    def train_dataloader(self) -> DataLoader:
        return _loader(self._split(self.n_train, 0))

    def val_dataloader(self) -> DataLoader:
        return _loader(self._split(self.n_val, 1))

    def test_dataloader(self) -> DataLoader:
        return _loader(self._split(self.n_val, 2))

    predict_dataloader = test_dataloader


class RecordedThrowsData(L.LightningDataModule):
    """Recorded throws (:func:`~torchmi.load_throws`), split into train and validation throws.

    Batches are dicts like :class:`SimulatedThrowsData`'s, with per-throw clocks ``t (n, T)``.

    Args:
        path: CSV (``throw,t,x,y,z``) or Qualisys TSV of throws; None: the 56 shipped Jugglebot
            arcs (:func:`~torchmi.jugglebot_throws`).
        val_fraction: fraction of throws held out; ``validate`` and ``test`` both use this one
            held-out set (56 arcs are too few for a third split). seed: seed of the split.
    """

    def __init__(self, path: str | None = None, val_fraction: float = 0.25, seed: int = 0) -> None:
        super().__init__()
        self.save_hyperparameters()
        from ..world import jugglebot_throws, load_throws

        balls = jugglebot_throws() if path is None else load_throws(Path(path))
        g = torch.Generator().manual_seed(seed)
        self.val, self.train = balls.split(val_fraction, generator=g)

    def train_dataloader(self) -> DataLoader:
        return _loader(throws_batch(self.train))

    def val_dataloader(self) -> DataLoader:
        return _loader(throws_batch(self.val))

    test_dataloader = val_dataloader
    predict_dataloader = val_dataloader
