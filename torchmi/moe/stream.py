"""Data larger than memory: ``(x, t)`` in chunks read from memory-mapped ``.npy`` files.

:class:`NpyChunks` is what :meth:`~torchmi.MixtureOfExperts.fit_em_stream` (and the Lightning
data module :class:`~torchmi.training.NpyData`) iterate over: two ``.npy`` arrays ``x`` (N, D)
and ``t`` (N, O), opened with ``numpy.load(mmap_mode="r")`` so that only one chunk at a time is
read into memory. Under ``torch.distributed`` each rank reads its own block of rows, split into
the same number of chunks on every rank (a stepwise EM takes one collective per chunk).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from .._distributed import Collective
from ..errors import DataFormatError, NonFiniteError

__all__ = ["NpyChunks", "save_npy_chunks"]


class NpyChunks:
    """Chunks ``(x (n, D), t (n, O))`` of two memory-mapped ``.npy`` files, in file order.

    Args:
        x_path, t_path: ``.npy`` files of equal length N, 2-D (or 1-D, read as one column).
        chunk_size: rows per chunk (the last chunk of a shard may be shorter).
        dtype: torch dtype of the chunks (default: ``torch.get_default_dtype()``).
        process_group: a ``torch.distributed`` group, or None (all rows). Rank ``r`` of ``R``
            reads rows ``[r N // R, (r + 1) N // R)`` (the shards in rank order are the file).
        rows: an explicit ``slice`` of rows to read instead (overrides the rank's block).

    Every chunk is checked as it is read: a NaN/Inf raises :class:`~torchmi.errors.NonFiniteError`
    naming the file and the rows. Iterating twice reads the files twice (one pass per EM
    iteration); nothing is cached.
    """

    def __init__(self, x_path: str | Path, t_path: str | Path, chunk_size: int = 1 << 16,
                 dtype: torch.dtype | None = None, process_group=None,
                 rows: slice | None = None) -> None:
        self.x_path, self.t_path = Path(x_path), Path(t_path)
        self.x, self.t = (self._open(p, name) for p, name in ((self.x_path, "x_path"),
                                                               (self.t_path, "t_path")))
        if self.x.shape[0] != self.t.shape[0]:
            raise DataFormatError(f"t_path: {self.t_path} has {self.t.shape[0]} rows, "
                                  f"{self.x_path} has {self.x.shape[0]}; they must match")
        if int(chunk_size) < 1:
            raise ValueError(f"chunk_size: expected a positive int, got {chunk_size!r}")
        self.chunk_size = int(chunk_size)
        self.dtype = dtype or torch.get_default_dtype()
        comm = Collective(process_group)
        n = self.x.shape[0]
        if rows is None:
            rows = slice(comm.rank * n // comm.world_size,
                         (comm.rank + 1) * n // comm.world_size)
        self.start, self.stop, _ = rows.indices(n)
        self.stop = max(self.stop, self.start)
        # every rank splits its block into as many chunks as the largest block needs
        largest = math.ceil(n / comm.world_size) if process_group is not None else self.n_rows
        self.n_chunks = max(1, math.ceil(largest / self.chunk_size))

    @staticmethod
    def _open(path: Path, name: str) -> np.ndarray:
        if path.suffix != ".npy":
            raise DataFormatError(f"{name}: expected a .npy file, got {path}")
        if not path.is_file():
            raise FileNotFoundError(f"{name}: no file {path}")
        try:
            array = np.load(path, mmap_mode="r", allow_pickle=False)
        except ValueError as exc:
            raise DataFormatError(f"{name}: {path} is not a readable .npy array ({exc})") from exc
        if array.ndim == 1:
            array = array[:, None]
        if array.ndim != 2 or not np.issubdtype(array.dtype, np.number):
            raise DataFormatError(f"{name}: {path} must hold a numeric (N, dim) array, got "
                                  f"shape {array.shape} dtype {array.dtype}")
        return array

    @property
    def n_rows(self) -> int:
        """Rows this process reads."""
        return self.stop - self.start

    def __len__(self) -> int:
        return self.n_chunks

    def bounds(self) -> list[tuple[int, int]]:
        """``(first, stop)`` file rows of each chunk."""
        edges = [self.start + i * self.n_rows // self.n_chunks for i in range(self.n_chunks + 1)]
        return list(zip(edges[:-1], edges[1:], strict=True))

    def _read(self, array: np.ndarray, path: Path, a: int, b: int) -> torch.Tensor:
        chunk = torch.from_numpy(np.array(array[a:b])).to(self.dtype)
        if not bool(torch.isfinite(chunk).all()):
            bad = int((~torch.isfinite(chunk)).any(-1).nonzero()[0, 0]) + a
            raise NonFiniteError(f"{path}: NaN/Inf in rows [{a}, {b}) (first at row {bad}); "
                                 f"data must be finite")
        return chunk

    def __iter__(self):
        for a, b in self.bounds():
            yield self._read(self.x, self.x_path, a, b), self._read(self.t, self.t_path, a, b)


def save_npy_chunks(x: torch.Tensor, t: torch.Tensor, folder: str | Path) -> tuple[Path, Path]:
    """Write ``x`` (N, D) and ``t`` (N, O) as ``folder/x.npy`` and ``folder/t.npy`` (the layout
    :class:`NpyChunks` reads); returns the two paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = folder / "x.npy", folder / "t.npy"
    for path, value in zip(paths, (x, t), strict=True):
        np.save(path, value.detach().cpu().numpy())
    return paths
