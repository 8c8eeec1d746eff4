"""The seed's restricted-workspace example (thesis section 5.4.1, Fig. 5.14).

Three movements reach the same goal: a linear, a parabolic and a sine-like one. An obstacle
blocks the linear one; the robot imagines all three with its whole arm (``follow`` + ``collides``)
and picks the shortest that does not collide. In the thesis the three are DMP rollouts of three
demonstrations; here any task-space trajectories can be passed in (e.g. ``dmp.rollout().y``),
and the defaults are the analytic demonstrations themselves, so this module needs no DMP.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch

from .._validation import as_tensor, check_finite, check_int
from ..errors import ShapeError
from .collision import collides, path_length
from .obstacles import Circle, Obstacle
from .planar import PlanarArm

PATH_NAMES = ("linear", "parabolic", "sine-like")


def example_paths(n_steps: int = 200, dtype: torch.dtype | None = None,
                  device: torch.device | str | None = None) -> torch.Tensor:
    """The three default paths ``(3, n_steps, 2)``: linear, parabolic, sine-like.

    All go from ``(1.4, -0.6)`` to ``(1.4, 0.6)`` in the arm plane; the parabolic one bows
    ``0.3 * 4 s (1 - s)`` towards the base, the sine-like one
    ``0.4 sin(pi s) + 0.15 sin(7 pi s)``, for the path parameter ``s in [0, 1]``.
    """
    check_int(n_steps, "n_steps", minimum=2)
    s = torch.linspace(0.0, 1.0, n_steps, dtype=dtype, device=device)[:, None]
    start = s.new_tensor([1.4, -0.6])
    goal = s.new_tensor([1.4, 0.6])
    towards_base = s.new_tensor([-1.0, 0.0])
    line = start + s * (goal - start)
    bows = torch.stack((torch.zeros_like(s), 1.2 * s * (1 - s),
                        0.4 * torch.sin(math.pi * s) + 0.15 * torch.sin(7 * math.pi * s)))
    return line + bows * towards_base


class PathChoice(NamedTuple):
    """Result of :func:`restricted_workspace`: per-path ``(K,)`` tensors and the choice."""

    names: tuple[str, ...]
    lengths: torch.Tensor          # (K,) path lengths
    collides: torch.Tensor         # (K,) bool, whole arm against the obstacles
    chosen: int | None             # index of the shortest collision-free path, None if none
    q: torch.Tensor                # (K, T, n) the joint trajectories that were checked


def restricted_workspace(paths: torch.Tensor | None = None,
                         obstacles: Obstacle | Sequence[Obstacle] | None = None,
                         arm: PlanarArm | None = None, names: Sequence[str] | None = None,
                         elbow: str = "down", link_radius: float = 0.0,
                         verbose: bool = True) -> PathChoice:
    """Choose the shortest path whose whole-arm execution is collision-free (thesis 5.4.1).

    Args:
        paths: ``(K, T, 2)`` task-space trajectories to the same goal (default
            :func:`example_paths`).
        obstacles: default ``tm.Circle((1.4, 0.0), 0.1)``, on the linear path.
        arm: default ``tm.PlanarArm((1.0, 0.8))``.
        names: ``K`` labels (default linear / parabolic / sine-like for three paths).
        elbow, link_radius: passed to ``arm.follow`` and :func:`collides`.
        verbose: print one line per path and the choice.
    """
    paths = example_paths() if paths is None else as_tensor(paths, "paths")
    if paths.ndim != 3 or paths.shape[-1] != 2:
        raise ShapeError(f"paths: expected shape (K, T, 2), got {tuple(paths.shape)}")
    check_finite(paths, "paths")
    k = paths.shape[0]
    if names is None:
        names = PATH_NAMES if k == 3 else tuple(f"path {i}" for i in range(k))
    if len(names) != k:
        raise ValueError(f"names: expected {k} labels, got {len(names)}")
    obstacles = Circle(paths.new_tensor([1.4, 0.0]), 0.1) if obstacles is None else obstacles
    arm = PlanarArm((1.0, 0.8)) if arm is None else arm
    lengths = path_length(paths)
    q = arm.follow(paths, elbow=elbow)
    hit = collides(arm, q, obstacles, link_radius=link_radius)
    free_lengths = torch.where(hit, torch.full_like(lengths, math.inf), lengths)
    chosen = None if bool(hit.all()) else int(free_lengths.argmin())
    if verbose:
        for i, name in enumerate(names):
            print(f"{name:>12}: length {float(lengths[i]):.4f}  "
                  f"{'collides' if hit[i] else 'collision-free'}")
        print("chosen:", "none (every path collides)" if chosen is None else names[chosen])
    return PathChoice(tuple(names), lengths, hit, chosen, q)
