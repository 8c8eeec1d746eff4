"""The result type of every primitive's rollout."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Trajectory:
    """A sampled movement: positions, velocities and accelerations on a common clock.

    Attributes:
        t: (T,) sample times in seconds, ``t_k = k * dt``.
        y: (..., T, D) positions.
        yd: (..., T, D) velocities.
        ydd: (..., T, D) accelerations.
    """

    t: torch.Tensor
    y: torch.Tensor
    yd: torch.Tensor
    ydd: torch.Tensor
