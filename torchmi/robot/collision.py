"""Whole-arm collision checking against planar obstacles, a differentiable penalty, path length.

Every link is the segment between consecutive joint positions, optionally thickened into a
capsule of radius ``link_radius``. All checks are tensor ops over
(trajectories x steps x links x obstacles); nothing loops over samples.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from .._validation import as_tensor, check_finite, check_last_dim, check_positive
from ..errors import ShapeError
from ._checks import finite
from .obstacles import Obstacle


def _obstacle_list(obstacles: Obstacle | Sequence[Obstacle]) -> list[Obstacle]:
    if not isinstance(obstacles, Obstacle | Sequence):
        raise TypeError(f"obstacles: expected a tm.Circle/tm.Box or a sequence of them, got "
                        f"{type(obstacles).__name__} {obstacles!r}")
    items = [obstacles] if isinstance(obstacles, Obstacle) else list(obstacles)
    for i, o in enumerate(items):
        if not isinstance(o, Obstacle):
            raise TypeError(f"obstacles[{i}]: expected a tm.Circle or tm.Box, "
                            f"got {type(o).__name__}")
    return items


def _links(arm: nn.Module, q_traj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Start and end points ``(..., T, n, 2)`` of every link at every step."""
    if not callable(getattr(arm, "joint_positions", None)):
        raise TypeError(f"arm: expected an arm with joint_positions(q) (e.g. tm.PlanarArm), got "
                        f"{type(arm).__name__} {arm!r}")
    q_traj = as_tensor(q_traj, "q_traj")
    n_joints = getattr(arm, "n_joints", None)
    if isinstance(n_joints, int):
        check_last_dim(q_traj, "q_traj", n_joints, "one angle per joint of the arm")
    if q_traj.ndim < 2:
        raise ShapeError(f"q_traj: expected shape (..., T, n_joints), got {tuple(q_traj.shape)}")
    finite(q_traj, "q_traj")
    pos = arm.joint_positions(q_traj)
    if pos.shape[-1] != 2:
        raise ShapeError(f"arm: collision checks work in the arm plane, but its joint positions "
                         f"have {pos.shape[-1]} coordinates (expected 2)")
    return pos[..., :-1, :], pos[..., 1:, :]


def clearance(arm: nn.Module, q_traj: torch.Tensor, obstacles: Obstacle | Sequence[Obstacle],
              link_radius: float = 0.0) -> torch.Tensor:
    """Signed gap between every link and every obstacle at every step.

    Args:
        arm: a planar arm (``joint_positions(q) -> (..., n + 1, 2)``), e.g. :class:`PlanarArm`.
        q_traj: ``(..., T, n)`` joint trajectories.
        obstacles: one obstacle (batch) or a sequence of them; ``K`` shapes in total.
        link_radius: capsule radius of the links (>= 0).

    Returns:
        ``(..., T, n, K)``: ``segment_distance - link_radius``; <= 0 where a link touches or
        penetrates an obstacle. Differentiable w.r.t. ``q_traj`` (and arm/obstacle tensors).
    """
    radius = check_positive(link_radius, "link_radius", allow_zero=True)
    a, b = _links(arm, q_traj)
    items = _obstacle_list(obstacles)
    if not items:
        return a.new_zeros((*a.shape[:-1], 0))
    gaps = [o.segment_distance(a, b) for o in items]
    return torch.cat(gaps, dim=-1) - radius


def collides(arm: nn.Module, q_traj: torch.Tensor, obstacles: Obstacle | Sequence[Obstacle],
             link_radius: float = 0.0) -> torch.Tensor:
    """Does any link touch any obstacle at any step? ``(..., T, n)`` -> bool ``(...,)``.

    Touching (zero gap) counts as a collision; the answer equals ``clearance(...) <= 0``
    (see :func:`clearance` for the arguments) but uses each obstacle's cheaper boolean test
    ``segment_hits``.
    """
    radius = check_positive(link_radius, "link_radius", allow_zero=True)
    a, b = _links(arm, q_traj)
    items = _obstacle_list(obstacles)
    if not items:
        return torch.zeros(a.shape[:-3], dtype=torch.bool, device=a.device)
    hits = [o.segment_hits(a, b, radius).flatten(-3).any(-1) for o in items]
    return torch.stack(hits, dim=-1).any(-1)


def collision_penalty(arm: nn.Module, q_traj: torch.Tensor,
                      obstacles: Obstacle | Sequence[Obstacle], link_radius: float = 0.0,
                      margin: float = 0.0) -> torch.Tensor:
    """Differentiable penalty: summed violations ``sum relu(margin - clearance)`` -> ``(...,)``.

    Zero iff every link keeps at least ``margin`` from every obstacle at every step; its
    gradient pushes the links out of (and ``margin`` away from) the obstacles, for
    gradient-based avoidance. See :func:`clearance` for the other arguments.
    """
    margin = check_positive(margin, "margin", allow_zero=True)
    gap = clearance(arm, q_traj, obstacles, link_radius)
    return torch.relu(margin - gap).flatten(-3).sum(-1)


def path_length(y: torch.Tensor) -> torch.Tensor:
    """Length of a polyline trajectory ``sum_t |y_{t+1} - y_t|``: ``(..., T, D)`` -> ``(...,)``."""
    y = as_tensor(y, "y")
    if y.ndim < 2:
        raise ShapeError(f"y: expected shape (..., T, D), got {tuple(y.shape)}")
    check_finite(y, "y")
    return torch.linalg.vector_norm(torch.diff(y, dim=-2), dim=-1).sum(-1)
