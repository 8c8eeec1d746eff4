"""Demonstration curves used by the tests, benchmarks, plots and demos.

Every function returns ``(t, y)``: times ``(T,)`` in seconds on ``[0, duration]`` and positions
``(..., T, D)``, in the default dtype unless ``dtype`` is given.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from .._validation import check_int, check_positive

#: order of the demonstrations returned by :func:`reaching_demos` (seed Fig. 5.14: DMP 1-3)
REACHING_NAMES = ("sine", "parabolic", "linear")


def minimum_jerk(t: torch.Tensor) -> torch.Tensor:
    """Minimum-jerk time warp ``s = 10 t^3 - 15 t^4 + 6 t^5`` on ``t`` in [0, 1] (any shape).

    ``s`` goes from 0 to 1 with zero velocity and acceleration at both ends (Flash & Hogan 1985).
    """
    return t ** 3 * (10.0 + t * (-15.0 + 6.0 * t))


def _curve(s: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.sin(2.0 * math.pi * s) + s, torch.cos(math.pi * s)], dim=-1)


def minimum_jerk_demo(T: int = 1000, dtype: torch.dtype | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Rest-to-rest 2-D demo: ``y1 = sin(2 pi s) + s``, ``y2 = cos(pi s)``, ``s`` minimum-jerk.

    ``t`` spans [0, 1] s with ``T`` samples; returns ``t`` (T,) and ``y`` (T, 2).
    """
    t = torch.linspace(0.0, 1.0, check_int(T, "T", minimum=3), dtype=dtype)
    return t, _curve(minimum_jerk(t))


def nonrest_demo(T: int = 1000, dtype: torch.dtype | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The curve of :func:`minimum_jerk_demo` without the warp (``s = t``).

    It starts and ends moving: ``|y'(0)| = |y'(1)| = 2 pi + 1 ~ 7.3`` in the first dimension.
    Returns ``t`` (T,) and ``y`` (T, 2).
    """
    t = torch.linspace(0.0, 1.0, check_int(T, "T", minimum=3), dtype=dtype)
    return t, _curve(t)


def reaching_demos(start: Sequence[float] = (0.0, 0.0), goal: Sequence[float] = (3.0, 3.0),
                   T: int = 500, duration: float = 1.0, bump: float = 0.75,
                   wave_amplitude: float = 1.0, n_waves: int = 3,
                   dtype: torch.dtype | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Three 2-D reaching demonstrations from ``start`` to a common ``goal`` (seed Fig. 5.14).

    All three follow a minimum-jerk timing ``s(t)`` along the start-goal line and differ in their
    sideways offset (perpendicular to that line, to its left):

    * ``"sine"``: ``wave_amplitude * sin(2 pi n_waves s)``, the long detour (DMP 1);
    * ``"parabolic"``: ``4 * bump * s (1 - s)``, one arc (DMP 2);
    * ``"linear"``: none, the straight line (DMP 3).

    Returns ``t`` (T,) on [0, duration] and ``y`` (3, T, 2) in the order of :data:`REACHING_NAMES`.
    """
    T = check_int(T, "T", minimum=3)
    duration = check_positive(duration, "duration")
    n_waves = check_int(n_waves, "n_waves")
    t = torch.linspace(0.0, duration, T, dtype=dtype)
    p0 = torch.as_tensor(start, dtype=t.dtype)
    p1 = torch.as_tensor(goal, dtype=t.dtype)
    if p0.shape != (2,) or p1.shape != (2,):
        raise ValueError(f"start, goal: expected 2 coordinates each, got {tuple(p0.shape)} "
                         f"and {tuple(p1.shape)}")
    direction = p1 - p0
    if float(direction.norm()) == 0.0:
        raise ValueError("goal: expected a goal different from start")
    normal = torch.stack([-direction[1], direction[0]]) / direction.norm()
    s = minimum_jerk(t / duration)
    offsets = torch.stack([wave_amplitude * torch.sin(2.0 * math.pi * n_waves * s),
                           4.0 * bump * s * (1.0 - s), torch.zeros_like(s)])  # (3, T)
    y = p0 + s[:, None] * direction + offsets[..., None] * normal
    return t, y
