"""3-D obstacles (world frame, metres) for whole-arm collision checks of a :class:`SerialArm`.

Same interface as the planar :class:`~torchmi.Circle` / :class:`~torchmi.Box` (``sdf``,
``segment_distance``, ``segment_hits``) on ``(..., 3)`` points; a link is the capsule around the
segment between consecutive joint positions. Signed distance: positive outside, negative inside.
"""

from __future__ import annotations

import math

import torch

from .obstacles import Box, Circle, _points


class Sphere(Circle):
    """Balls ``|p - center| <= radius`` (a :class:`Circle` in 3-D: the same exact distances).

    Args:
        center: ``(3,)`` or ``(K, 3)`` centres.
        radius: scalar or ``(K,)`` radii, > 0.
    """

    dim = 3

    def segment_hits(self, a: torch.Tensor, b: torch.Tensor, radius: float = 0.0) -> torch.Tensor:
        """``segment_distance(a, b) <= radius`` -> bool ``(..., K)``."""
        with torch.no_grad():
            return self.segment_distance(a, b) <= radius


_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


class Cuboid(Box):
    """Axis-aligned boxes ``low <= p <= high`` in 3-D (a :class:`Box` in 3-D; same ``sdf``).

    Args:
        low: ``(3,)`` or ``(K, 3)`` lower corners.
        high: same shape, ``high > low``.
        n_search: golden-section iterations of :meth:`segment_distance` (the bracket shrinks by
            0.618 per iteration: 40 locate the deepest/closest point to 5e-9 of the link length).
    """

    dim = 3

    def __init__(self, low: torch.Tensor | list, high: torch.Tensor | list,
                 n_search: int = 40) -> None:
        super().__init__(low, high)
        if isinstance(n_search, bool) or not isinstance(n_search, int) or n_search < 1:
            raise ValueError(f"n_search: expected an int >= 1, got {n_search!r}")
        self.n_search = n_search

    def config(self) -> dict:
        return {"low": self.low.tolist(), "high": self.high.tolist(), "n_search": self.n_search}

    def segment_distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``min_{t in [0, 1]} sdf(a + t (b - a))``: ``(..., 3)`` x2 -> ``(..., K)``.

        The signed distance of a convex set is convex, so along a segment it is a convex
        function of ``t`` and golden-section search finds its minimiser ``t*``; the value is
        then ``sdf`` at ``t*`` held fixed, whose gradient is the gradient of the minimum
        (envelope theorem), so the penalty stays differentiable.
        """
        a, b = _points(a, "a", 3), _points(b, "b", 3)
        centre, half = self._like(a)
        ua, ub = a[..., None, :] - centre, b[..., None, :] - centre     # (..., K, 3)
        with torch.no_grad():
            d = ub - ua
            lo = torch.zeros_like(ua[..., 0])
            hi = torch.ones_like(lo)

            def f(t: torch.Tensor) -> torch.Tensor:
                return self._sdf_local(ua + t[..., None] * d, half)

            x1, x2 = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
            f1, f2 = f(x1), f(x2)
            for _ in range(self.n_search):
                left = f1 <= f2                         # the minimum lies in [lo, x2]
                hi = torch.where(left, x2, hi)
                lo = torch.where(left, lo, x1)
                x1n = hi - _GOLDEN * (hi - lo)
                x2n = lo + _GOLDEN * (hi - lo)
                x1, x2 = torch.where(left, x1n, x2), torch.where(left, x1, x2n)
                fn = f(torch.where(left, x1, x2))
                f1, f2 = torch.where(left, fn, f2), torch.where(left, f1, fn)
            t = (lo + hi) / 2
            # the endpoints themselves (the search never evaluates t = 0 or 1 exactly)
            cand = torch.stack((t, torch.zeros_like(t), torch.ones_like(t)), dim=-1)
            vals = self._sdf_local(ua[..., None, :] + cand[..., None] * d[..., None, :],
                                   half[:, None, :])
            t = cand.gather(-1, vals.argmin(-1, keepdim=True))[..., 0]
        return self._sdf_local(ua + t[..., None] * (ub - ua), half)

    def segment_hits(self, a: torch.Tensor, b: torch.Tensor, radius: float = 0.0) -> torch.Tensor:
        """``segment_distance(a, b) <= radius`` -> bool ``(..., K)``."""
        with torch.no_grad():
            return self.segment_distance(a, b) <= radius
