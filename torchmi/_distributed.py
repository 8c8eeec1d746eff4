"""Sums over the processes of a ``torch.distributed`` group, for fits on sharded data.

Used by ``moe/`` (distributed EM) and ``training/`` (DDP runs). With ``group=None`` (or a group
of one process) every operation is the identity, so single-process code runs the very same path.
Lightning is not imported here: a Lightning run passes the default group its DDP strategy
initialised (``torch.distributed.group.WORLD``).

Shards are ordered by rank: the data of the union is ``cat([shard_0, shard_1, ...])``, so a
global point index ``i`` lives on the rank whose ``offset <= i < offset + n``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import torch
import torch.distributed as dist

from .errors import RankError

T = TypeVar("T")


def world_group() -> Any | None:
    """The default process group when ``torch.distributed`` runs more than one process, else
    None (single-process code path)."""
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        return dist.group.WORLD
    return None


class Collective:
    """Collectives of one process group (identity for ``group=None`` or a single process).

    Args:
        group: a ``torch.distributed`` process group (e.g. ``dist.group.WORLD``) or None.
    """

    def __init__(self, group: Any | None = None) -> None:
        if group is not None and not (dist.is_available() and dist.is_initialized()):
            raise ValueError("process_group: torch.distributed is not initialised on this "
                             "process (call torch.distributed.init_process_group first)")
        self.group = group
        self.active = group is not None and dist.get_world_size(group) > 1
        self.rank = dist.get_rank(group) if self.active else 0
        self.world_size = dist.get_world_size(group) if self.active else 1

    def sum(self, *tensors: torch.Tensor) -> list[torch.Tensor]:
        """Element-wise sums over the ranks, of all ``tensors`` in one all-reduce.

        Returns new tensors with the input shapes (the inputs themselves are not modified)."""
        if not self.active:
            return list(tensors)
        flat = torch.cat([t.reshape(-1) for t in tensors])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM, group=self.group)
        return [part.view_as(t) for part, t in zip(flat.split([t.numel() for t in tensors]),
                                                   tensors, strict=True)]

    def sum1(self, tensor: torch.Tensor) -> torch.Tensor:
        """:meth:`sum` of one tensor."""
        return self.sum(tensor)[0]

    def max(self, tensor: torch.Tensor) -> torch.Tensor:
        """Element-wise maximum over the ranks (a new tensor)."""
        if not self.active:
            return tensor
        out = tensor.clone()
        dist.all_reduce(out, op=dist.ReduceOp.MAX, group=self.group)
        return out

    def min(self, tensor: torch.Tensor) -> torch.Tensor:
        """Element-wise minimum over the ranks: ``-max(-tensor)``."""
        return -self.max(-tensor)

    def sizes(self, n: int, device: torch.device | None = None) -> torch.Tensor:
        """Every rank's ``n`` (world_size,) int64 (e.g. shard sizes, for global offsets)."""
        mine = torch.zeros(self.world_size, dtype=torch.float64, device=device)
        mine[self.rank] = float(n)
        return self.sum1(mine).long()

    def cat(self, tensor: torch.Tensor) -> torch.Tensor:
        """Concatenation over the ranks, in rank order, of ``tensor`` (n_rank, ...) whose first
        dimension may differ between ranks."""
        if not self.active:
            return tensor
        n = self.sizes(tensor.shape[0], tensor.device)
        padded = tensor.new_zeros(int(n.max()), *tensor.shape[1:])
        padded[:tensor.shape[0]] = tensor
        parts = [torch.empty_like(padded) for _ in range(self.world_size)]
        dist.all_gather(parts, padded, group=self.group)
        return torch.cat([p[:int(k)] for p, k in zip(parts, n, strict=True)])

    def broadcast_(self, tensor: torch.Tensor, src: int = 0) -> torch.Tensor:
        """Overwrite ``tensor`` in place with rank ``src``'s (group-local rank)."""
        if self.active:
            dist.broadcast(tensor, dist.get_global_rank(self.group, src), group=self.group)
        return tensor

    def checked(self, fn: Callable[[], T], what: str) -> T:
        """Run ``fn()`` on every rank; if it raises on any rank, raise :class:`RankError` on
        all of them, naming each failed rank and its message (``what``: what was being done,
        e.g. ``"reading the shard x.npy"``).

        One small collective; without it a failed rank would leave the others waiting in their
        next collective forever."""
        try:
            result, error = fn(), None
        except Exception as exc:  # noqa: BLE001 - every failure must reach the other ranks
            result, error = None, exc
        if not self.active:
            if error is not None:
                raise error
            return result  # type: ignore[return-value]
        messages: list[Any] = [None] * self.world_size
        mine = None if error is None else f"{type(error).__name__}: {error}"
        dist.all_gather_object(messages, mine, group=self.group)
        failures = {r: m for r, m in enumerate(messages) if m is not None}
        if failures:
            lines = "; ".join(f"rank {r}: {m}" for r, m in failures.items())
            raise RankError(f"{what} failed on {len(failures)} of {self.world_size} rank(s), "
                            f"stopping every rank: {lines}", failures) from error
        return result  # type: ignore[return-value]
