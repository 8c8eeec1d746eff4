"""Padded batches of ball flights: the type every world (physical, recorded, imagined) returns."""

from __future__ import annotations

import math
from pathlib import Path

import torch

from .._validation import as_tensor, check_finite, check_int, check_last_dim, check_ndim
from ..errors import ShapeError


class BallTrajectories:
    """``n`` ball flights of possibly different lengths and clocks, in padded tensors.

    Args:
        t: sample times in seconds, ``(T,)`` when all throws share one clock or ``(n, T)``.
        pos: positions in metres (world frame, z up), ``(n, T, 3)``.
        mask: ``(n, T)`` bool, True where a sample was observed. Default: all True. Padded or
            missing samples keep finite placeholder values (whatever ``pos`` holds there).
        vel: optional true velocities ``(n, T, 3)`` (simulated and imagined throws carry them).
        spin: optional true per-throw Magnus vectors ``(n, 3)`` in 1/s (simulated throws carry
            them; the acceleration they add is ``spin x v``).

    The batch is also a *replay world*: :meth:`throw` draws recorded flights with the same
    interface as :meth:`BallPhysics.throw`, so recorded throws can stand in for the physical world.
    """

    def __init__(self, t, pos, mask=None, vel=None, spin=None) -> None:
        pos = check_finite(as_tensor(pos, "pos"), "pos")
        check_ndim(pos, "pos", (3,), "(n_throws, T, 3)")
        check_last_dim(pos, "pos", 3, "x, y, z")
        n, T = pos.shape[:2]
        t = check_finite(as_tensor(t, "t", dtype=pos.dtype, device=pos.device), "t")
        check_ndim(t, "t", (1, 2), "(T,) or (n_throws, T)")
        if t.shape[-1] != T or (t.ndim == 2 and t.shape[0] != n):
            raise ShapeError(f"t: expected shape ({T},) or ({n}, {T}) to match pos "
                             f"{tuple(pos.shape)}, got {tuple(t.shape)}")
        if mask is None:
            mask = torch.ones(n, T, dtype=torch.bool, device=pos.device)
        else:
            mask = torch.as_tensor(mask, device=pos.device)
            if mask.shape != (n, T):
                raise ShapeError(f"mask: expected shape ({n}, {T}), got {tuple(mask.shape)}")
            mask = mask.to(torch.bool)
        if vel is not None:
            vel = check_finite(as_tensor(vel, "vel", dtype=pos.dtype, device=pos.device), "vel")
            if vel.shape != pos.shape:
                raise ShapeError(f"vel: expected shape {tuple(pos.shape)} like pos, "
                                 f"got {tuple(vel.shape)}")
        if spin is not None:
            spin = check_finite(as_tensor(spin, "spin", dtype=pos.dtype, device=pos.device),
                                "spin")
            if spin.shape != (n, 3):
                raise ShapeError(f"spin: expected shape ({n}, 3), got {tuple(spin.shape)}")
        self.t, self.pos, self.mask, self.vel, self.spin = t, pos, mask, vel, spin

    # ------------------------------------------------------------------ basic views
    def __len__(self) -> int:
        return self.pos.shape[0]

    def __repr__(self) -> str:
        return (f"BallTrajectories(n={len(self)}, T={self.pos.shape[1]}, "
                f"shared_clock={self.t.ndim == 1}, vel={self.vel is not None})")

    @property
    def times(self) -> torch.Tensor:
        """Sample times broadcast to ``(n, T)``."""
        return self.t.expand(self.pos.shape[:2])

    @property
    def lengths(self) -> torch.Tensor:
        """Number of observed samples per throw, ``(n,)`` long."""
        return self.mask.sum(-1)

    def _last_index(self) -> torch.Tensor:
        T = self.pos.shape[1]
        idx = torch.arange(T, device=self.pos.device).expand_as(self.mask)
        return torch.where(self.mask, idx, -1).amax(-1).clamp_min(0)

    @property
    def end_points(self) -> torch.Tensor:
        """Last observed position of every throw, ``(n, 3)``."""
        i = self._last_index()
        return self.pos.gather(1, i[:, None, None].expand(-1, 1, 3))[:, 0]

    @property
    def end_times(self) -> torch.Tensor:
        """Time of the last observed sample of every throw, ``(n,)``."""
        return self.times.gather(1, self._last_index()[:, None])[:, 0]

    @property
    def start_times(self) -> torch.Tensor:
        """Time of the first observed sample of every throw, ``(n,)``."""
        T = self.pos.shape[1]
        idx = torch.arange(T, device=self.pos.device).expand_as(self.mask)
        first = torch.where(self.mask, idx, T).amin(-1).clamp_max(T - 1)
        return self.times.gather(1, first[:, None])[:, 0]

    def to(self, *args, **kwargs) -> BallTrajectories:
        """Move/cast the float tensors (``mask`` stays bool), like ``Tensor.to``."""
        vel = None if self.vel is None else self.vel.to(*args, **kwargs)
        spin = None if self.spin is None else self.spin.to(*args, **kwargs)
        return BallTrajectories(self.t.to(*args, **kwargs), self.pos.to(*args, **kwargs),
                                self.mask.to(self.pos.to(*args, **kwargs).device), vel, spin)

    # ------------------------------------------------------------------ indexing / splitting
    def __getitem__(self, index) -> BallTrajectories:
        """Select throws: ``balls[3]``, ``balls[2:5]``, ``balls[indices]``, ``balls[bools]``."""
        if isinstance(index, int):
            index = slice(index, index + 1) if index != -1 else slice(-1, None)
        t = self.t if self.t.ndim == 1 else self.t[index]
        vel = None if self.vel is None else self.vel[index]
        spin = None if self.spin is None else self.spin[index]
        return BallTrajectories(t, self.pos[index], self.mask[index], vel, spin)

    def split(self, fraction: float = 0.5, generator: torch.Generator | None = None
              ) -> tuple[BallTrajectories, BallTrajectories]:
        """Split the throws into two batches, the first holding ``round(fraction * n)`` throws.

        Without a generator the split is by order (first throws, remaining throws); with one it is
        a random permutation drawn from ``generator``.
        """
        if not 0.0 < float(fraction) < 1.0:
            raise ValueError(f"fraction: expected a number in (0, 1), got {fraction!r}")
        n = len(self)
        k = min(max(int(round(fraction * n)), 1), n - 1) if n > 1 else n
        if generator is None:
            order = torch.arange(n, device=self.pos.device)
        else:
            order = torch.randperm(n, generator=generator, device=generator.device)
            order = order.to(self.pos.device)
        return self[order[:k]], self[order[k:]]

    def head(self, k: int | float) -> BallTrajectories:
        """The first part of every flight, as an observer sees it before catching.

        Args:
            k: an int keeps the first ``k`` samples of the padded clock; a float in (0, 1] keeps,
                per throw, the first ``ceil(k * span)`` seconds-worth of observed samples, i.e. the
                samples with ``t <= t_first + k * (t_last - t_first)`` (the "observed fraction").

        Returns:
            BallTrajectories with ``T' <= T`` samples and the mask restricted accordingly.
        """
        if isinstance(k, bool):
            raise TypeError(f"k: expected an int or a float, got {k!r}")
        if isinstance(k, int):
            check_int(k, "k")
            k = min(k, self.pos.shape[1])
            t = self.t[..., :k]
            vel = None if self.vel is None else self.vel[:, :k]
            return BallTrajectories(t, self.pos[:, :k], self.mask[:, :k], vel, self.spin)
        frac = float(k)
        if not 0.0 < frac <= 1.0 or math.isnan(frac):
            raise ValueError(f"k: a fraction must lie in (0, 1], got {k!r}")
        t0, t1 = self.start_times, self.end_times
        cut = t0 + frac * (t1 - t0)
        keep = self.mask & (self.times <= cut[:, None] + 1e-9 * (1 + cut.abs()[:, None]))
        T_new = int(torch.where(keep.any(0))[0].max()) + 1 if bool(keep.any()) else 1
        t = self.t[..., :T_new]
        vel = None if self.vel is None else self.vel[:, :T_new]
        return BallTrajectories(t, self.pos[:, :T_new], keep[:, :T_new], vel, self.spin)

    # ------------------------------------------------------------------ replay world
    def throw(self, n: int, generator: torch.Generator | None = None) -> BallTrajectories:
        """Replay ``n`` recorded throws (same interface as :meth:`BallPhysics.throw`).

        Draws without replacement while ``n <= len(self)`` (a random permutation), with
        replacement beyond that. Randomness only from ``generator``.
        """
        check_int(n, "n")
        N = len(self)
        gdev = generator.device if generator is not None else self.pos.device
        if n <= N:
            idx = torch.randperm(N, generator=generator, device=gdev)[:n]
        else:
            idx = torch.randint(N, (n,), generator=generator, device=gdev)
        return self[idx.to(self.pos.device)]

    # ------------------------------------------------------------------ files
    def to_csv(self, path: str | Path) -> None:
        """Write the observed samples as CSV ``throw,t,x,y,z`` (seconds, metres)."""
        keep = self.mask.cpu()
        throw_id = torch.arange(len(self))[:, None].expand_as(keep)[keep]
        t = self.times.detach().cpu().double()[keep]
        p = self.pos.detach().cpu().double()[keep]
        lines = ["throw,t,x,y,z"]
        lines += [f"{i},{ti!r},{x!r},{y!r},{z!r}" for i, ti, (x, y, z)
                  in zip(throw_id.tolist(), t.tolist(), p.tolist(), strict=True)]
        Path(path).write_text("\n".join(lines) + "\n")
