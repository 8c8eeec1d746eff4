"""Whole-arm collision checking against obstacles, a differentiable penalty, path length.

Every link is the segment between consecutive joint positions, optionally thickened into a
capsule of radius ``link_radius`` (one for all links, or one per link). A planar arm meets planar
obstacles (:class:`Circle`, :class:`Box`), a 3-D :class:`SerialArm` meets 3-D ones
(:class:`Sphere`, :class:`Cuboid`). All checks are tensor ops over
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
            raise TypeError(f"obstacles[{i}]: expected a tm.Circle, tm.Box, tm.Sphere or "
                            f"tm.Cuboid, got {type(o).__name__}")
    return items


def _links(arm: nn.Module, q_traj: torch.Tensor, items: list[Obstacle]
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Start and end points ``(..., T, n_links, D)`` of every link at every step."""
    if not callable(getattr(arm, "joint_positions", None)):
        raise TypeError(f"arm: expected an arm with joint_positions(q) (tm.PlanarArm or "
                        f"tm.SerialArm), got {type(arm).__name__} {arm!r}")
    q_traj = as_tensor(q_traj, "q_traj")
    n_joints = getattr(arm, "n_joints", None)
    if isinstance(n_joints, int):
        check_last_dim(q_traj, "q_traj", n_joints, "one angle per joint of the arm")
    if q_traj.ndim < 2:
        raise ShapeError(f"q_traj: expected shape (..., T, n_joints), got {tuple(q_traj.shape)}")
    finite(q_traj, "q_traj")
    pos = arm.joint_positions(q_traj)
    for i, o in enumerate(items):
        if o.dim != pos.shape[-1]:
            where = "in the arm plane" if o.dim == 2 else "in 3-D"
            raise ShapeError(f"obstacles[{i}]: a {type(o).__name__} lives {where} ({o.dim} "
                             f"coordinates), but the arm's joint positions have "
                             f"{pos.shape[-1]}; planar arms meet Circle/Box, 3-D arms "
                             f"Sphere/Cuboid")
    return pos[..., :-1, :], pos[..., 1:, :]


def _radii(link_radius, a: torch.Tensor) -> torch.Tensor | float:
    """``link_radius`` as a float (one for all links) or a ``(n_links, 1)`` tensor."""
    if isinstance(link_radius, (int, float)) and not isinstance(link_radius, bool):
        return check_positive(link_radius, "link_radius", allow_zero=True)
    r = as_tensor(link_radius, "link_radius", dtype=a.dtype, device=a.device)
    n_links = a.shape[-2]
    if r.shape != (n_links,):
        raise ShapeError(f"link_radius: expected a number or one radius per link ({n_links},), "
                         f"got shape {tuple(r.shape)}")
    check_finite(r, "link_radius")
    if bool((r < 0).any()):
        raise ValueError(f"link_radius: expected radii >= 0, got {r.tolist()}")
    return r[:, None]


def clearance(arm: nn.Module, q_traj: torch.Tensor, obstacles: Obstacle | Sequence[Obstacle],
              link_radius: float | Sequence[float] | torch.Tensor = 0.0) -> torch.Tensor:
    """Signed gap between every link and every obstacle at every step.

    Args:
        arm: a planar arm (``joint_positions(q) -> (..., L + 1, 2)``, e.g. :class:`PlanarArm`)
            with planar obstacles, or a 3-D arm (``(..., L + 1, 3)``, :class:`SerialArm`) with
            3-D obstacles.
        q_traj: ``(..., T, n)`` joint trajectories.
        obstacles: one obstacle (batch) or a sequence of them; ``K`` shapes in total.
        link_radius: capsule radius (>= 0) of all links, or ``(L,)`` one per link.

    Returns:
        ``(..., T, L, K)``: ``segment_distance - link_radius``; <= 0 where a link touches or
        penetrates an obstacle. Differentiable w.r.t. ``q_traj`` (and arm/obstacle tensors).
    """
    items = _obstacle_list(obstacles)
    a, b = _links(arm, q_traj, items)
    radius = _radii(link_radius, a)
    if not items:
        return a.new_zeros((*a.shape[:-1], 0))
    gaps = [o.segment_distance(a, b) for o in items]
    return torch.cat(gaps, dim=-1) - radius


def collides(arm: nn.Module, q_traj: torch.Tensor, obstacles: Obstacle | Sequence[Obstacle],
             link_radius: float | Sequence[float] | torch.Tensor = 0.0) -> torch.Tensor:
    """Does any link touch any obstacle at any step? ``(..., T, n)`` -> bool ``(...,)``.

    Touching (zero gap) counts as a collision; the answer equals ``clearance(...) <= 0``
    (see :func:`clearance` for the arguments) but uses each obstacle's cheaper boolean test
    ``segment_hits``.
    """
    items = _obstacle_list(obstacles)
    a, b = _links(arm, q_traj, items)
    return _segments_collide(a, b, items, _radii(link_radius, a))


def links_collide(points: torch.Tensor, obstacles: Obstacle | Sequence[Obstacle],
                  link_radius: float | Sequence[float] | torch.Tensor = 0.0) -> torch.Tensor:
    """:func:`collides` from the joint positions instead of the angles: ``points (..., T, L +
    1, D)`` (base, joints, end effector at every step, e.g. ``PlanarArm.elbow_points``) ->
    bool ``(...,)``."""
    items = _obstacle_list(obstacles)
    points = as_tensor(points, "points")
    if points.ndim < 3:
        raise ShapeError(f"points: expected shape (..., T, L + 1, D), got "
                         f"{tuple(points.shape)}")
    a, b = points[..., :-1, :], points[..., 1:, :]
    return _segments_collide(a, b, items, _radii(link_radius, a))


def _segments_collide(a: torch.Tensor, b: torch.Tensor, items: list[Obstacle],
                      radius: torch.Tensor | float) -> torch.Tensor:
    """Any link segment ``[a, b] (..., T, L, D)`` touching any obstacle -> bool ``(...,)``."""
    if not items:
        return torch.zeros(a.shape[:-3], dtype=torch.bool, device=a.device)
    if isinstance(radius, torch.Tensor):     # per-link radii: the exact gaps, without a graph
        with torch.no_grad():
            gaps = torch.cat([o.segment_distance(a, b) for o in items], dim=-1) - radius
        return (gaps <= 0).flatten(-3).any(-1)
    hits = [o.segment_hits(a, b, radius).flatten(-3).any(-1) for o in items]
    return torch.stack(hits, dim=-1).any(-1)


def collision_penalty(arm: nn.Module, q_traj: torch.Tensor,
                      obstacles: Obstacle | Sequence[Obstacle],
                      link_radius: float | Sequence[float] | torch.Tensor = 0.0,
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
