"""Planar obstacles with differentiable signed distances to points and to line segments.

Each obstacle class holds a batch of ``K`` shapes as tensors, so a scene is a few tensors.
Coordinates are the arm plane's (world x, world z). Signed distance: positive outside,
zero on the boundary, negative inside (the negated depth).
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import nn

from .._validation import as_tensor, check_finite, check_last_dim, check_positive
from ..errors import ShapeError
from ._checks import finite

_COORDS = {2: "(world x, world z)", 3: "world (x, y, z)"}


def _points(p: torch.Tensor, name: str, dim: int = 2) -> torch.Tensor:
    p = as_tensor(p, name)
    check_last_dim(p, name, dim, _COORDS[dim])
    return finite(p, name)


def _split(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Coordinates of segment ends as ``(..., 1)`` tensors that broadcast against ``(K,)``."""
    return a[..., 0:1], a[..., 1:2], b[..., 0:1], b[..., 1:2]


def _point_segment_sq(cx, cz, ax, az, bx, bz) -> torch.Tensor:
    """Squared distance of points ``(cx, cz)`` to segments, on broadcast component tensors."""
    abx, abz = bx - ax, bz - az
    acx, acz = cx - ax, cz - az
    ab2 = (abx * abx + abz * abz).clamp_min(torch.finfo(abx.dtype).tiny)
    t = ((acx * abx + acz * abz) / ab2).clamp(0.0, 1.0)
    dx, dz = acx - t * abx, acz - t * abz
    return dx * dx + dz * dz


def _point_segment_distance(c: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Euclidean distance of points ``c`` to segments ``[a, b]`` (broadcast ``(..., 2)``)."""
    ab = b - a
    t = ((c - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(torch.finfo(ab.dtype).tiny)
    closest = a + t.clamp(0.0, 1.0)[..., None] * ab
    return torch.linalg.vector_norm(c - closest, dim=-1)


class Obstacle(nn.Module, ABC):
    """Base class: ``K`` shapes with signed distances to points and segments (``dim`` = 2: the
    arm plane's coordinates; 3-D shapes in :mod:`torchmi.robot.obstacles3d`)."""

    dim: int = 2

    @abstractmethod
    def __len__(self) -> int:
        """Number of shapes ``K``."""

    @abstractmethod
    def sdf(self, p: torch.Tensor) -> torch.Tensor:
        """Signed distance of points to every shape: ``(..., 2)`` -> ``(..., K)``."""

    @abstractmethod
    def segment_distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Smallest signed distance along segments ``[a, b]``: ``(..., 2)`` x2 -> ``(..., K)``.

        ``min_{t in [0, 1]} sdf(a + t (b - a))``: > 0 is the gap between segment and shape,
        <= 0 means they touch or overlap (then it is minus the deepest penetration).
        """

    @abstractmethod
    def segment_hits(self, a: torch.Tensor, b: torch.Tensor, radius: float = 0.0) -> torch.Tensor:
        """Does the capsule ``[a, b]`` of ``radius`` touch each shape? ``(..., 2)`` x2 ->
        bool ``(..., K)``; equals ``segment_distance(a, b) <= radius`` at a fraction of the cost
        (no square roots, no penetration depth; x and z kept apart so every op is elementwise).
        """


class Circle(Obstacle):
    """Discs ``|p - center| <= radius``.

    Args:
        center: ``(2,)`` or ``(K, 2)`` centres.
        radius: scalar or ``(K,)`` radii, > 0 (broadcast against ``center``).

    Gradients flow to ``center``/``radius`` when they require grad.
    """

    def __init__(self, center: torch.Tensor | list, radius: torch.Tensor | float | list) -> None:
        super().__init__()
        c = as_tensor(center, "center")
        r = as_tensor(radius, "radius", dtype=c.dtype, device=c.device)
        d = self.dim
        check_last_dim(c, "center", d, _COORDS[d])
        if c.ndim > 2 or r.ndim > 1:
            raise ShapeError(f"center/radius: expected (K, {d}) and (K,) (or ({d},) and a scalar), "
                             f"got {tuple(c.shape)} and {tuple(r.shape)}")
        check_finite(c, "center")
        check_finite(r, "radius")
        if bool((r <= 0).any()):
            raise ValueError(f"radius: expected values > 0, got {r.tolist()}")
        kc, kr = c.reshape(-1, d).shape[0], r.numel()
        if kc != kr and 1 not in (kc, kr):
            raise ShapeError(f"radius: {kr} radii for {kc} centres (expected one radius per "
                             f"centre, or one for all)")
        c, r = torch.broadcast_tensors(c.reshape(-1, d), r.reshape(-1, 1))
        self.register_buffer("center", c)
        self.register_buffer("radius", r[:, 0])

    def __len__(self) -> int:
        return self.center.shape[0]

    def config(self) -> dict:
        return {"center": self.center.tolist(), "radius": self.radius.tolist()}

    def _like(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return (self.center.to(dtype=p.dtype, device=p.device),
                self.radius.to(dtype=p.dtype, device=p.device))

    def sdf(self, p: torch.Tensor) -> torch.Tensor:
        """``|p - center| - radius``: ``(..., dim)`` -> ``(..., K)``."""
        p = _points(p, "p", self.dim)
        c, r = self._like(p)
        return torch.linalg.vector_norm(p[..., None, :] - c, dim=-1) - r

    def segment_distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Distance of each centre to the segment minus the radius: ``(..., dim)`` ->
        ``(..., K)``. Exact: the closest segment point to the centre is also the deepest one.
        """
        a, b = _points(a, "a", self.dim), _points(b, "b", self.dim)
        c, r = self._like(a)
        return _point_segment_distance(c, a[..., None, :], b[..., None, :]) - r

    def segment_hits(self, a: torch.Tensor, b: torch.Tensor, radius: float = 0.0) -> torch.Tensor:
        """``|centre - segment|^2 <= (r + radius)^2``: ``(..., 2)`` x2 -> bool ``(..., K)``."""
        a, b = _points(a, "a"), _points(b, "b")
        c, r = self._like(a)
        reach = r + check_positive(radius, "radius", allow_zero=True)
        return _point_segment_sq(c[:, 0], c[:, 1], *_split(a, b)) <= reach * reach


# The four face functions of a box, f = (x - hx, z - hz, -x - hx, -z - hz) in box coordinates:
# their maximum is the signed distance inside; pairs whose crossings bound min_t max_i f_i(t).
_PAIRS_I = (0, 0, 0, 1, 1, 2)
_PAIRS_J = (1, 2, 3, 2, 3, 3)
_CORNERS = ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0))


class Box(Obstacle):
    """Axis-aligned rectangles ``low <= p <= high`` in the arm plane.

    Args:
        low: ``(2,)`` or ``(K, 2)`` lower corners (world x, world z).
        high: same shape, ``high > low``.
    """

    def __init__(self, low: torch.Tensor | list, high: torch.Tensor | list) -> None:
        super().__init__()
        lo = as_tensor(low, "low")
        hi = as_tensor(high, "high", dtype=lo.dtype, device=lo.device)
        d = self.dim
        check_last_dim(lo, "low", d, _COORDS[d])
        check_last_dim(hi, "high", d, _COORDS[d])
        if lo.ndim > 2 or hi.ndim > 2:
            raise ShapeError(f"low/high: expected (K, {d}) or ({d},), got {tuple(lo.shape)} and "
                             f"{tuple(hi.shape)}")
        check_finite(lo, "low")
        check_finite(hi, "high")
        kl, kh = lo.reshape(-1, d).shape[0], hi.reshape(-1, d).shape[0]
        if kl != kh and 1 not in (kl, kh):
            raise ShapeError(f"high: {kh} upper corners for {kl} lower corners (expected one "
                             f"per box, or one for all)")
        lo, hi = torch.broadcast_tensors(lo.reshape(-1, d), hi.reshape(-1, d))
        if bool((hi <= lo).any()):
            raise ValueError(f"high: expected high > low componentwise, got low={lo.tolist()}, "
                             f"high={hi.tolist()}")
        self.register_buffer("low", lo)
        self.register_buffer("high", hi)

    def __len__(self) -> int:
        return self.low.shape[0]

    def config(self) -> dict:
        return {"low": self.low.tolist(), "high": self.high.tolist()}

    def _like(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lo = self.low.to(dtype=p.dtype, device=p.device)
        hi = self.high.to(dtype=p.dtype, device=p.device)
        return (lo + hi) / 2, (hi - lo) / 2

    def sdf(self, p: torch.Tensor) -> torch.Tensor:
        """Exact box signed distance (Quilez): ``(..., dim)`` -> ``(..., K)``."""
        p = _points(p, "p", self.dim)
        centre, half = self._like(p)
        return self._sdf_local(p[..., None, :] - centre, half)

    @staticmethod
    def _sdf_local(u: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
        e = u.abs() - half
        outside = torch.linalg.vector_norm(e.clamp_min(0.0), dim=-1)
        return outside + e.amax(-1).clamp_max(0.0)

    def segment_distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Exact ``min_t sdf`` along segments: ``(..., 2)`` x2 -> ``(..., K)``.

        Overlapping: the minimum of ``max_i f_i(t)`` over the four affine face functions, found
        among ``t in {0, 1}`` and their pairwise crossings. Apart: for two disjoint convex
        polygons the gap is attained at a vertex of one of them, so it is the smallest of the
        endpoints' box distances and the corners' segment distances.
        """
        a, b = _points(a, "a"), _points(b, "b")
        centre, half = self._like(a)
        ua, ub = a[..., None, :] - centre, b[..., None, :] - centre     # (..., K, 2)
        h4 = torch.cat((half, half), dim=-1)
        fa = torch.cat((ua, -ua), dim=-1) - h4                           # (..., K, 4)
        slope = torch.cat((ub, -ub), dim=-1) - h4 - fa
        den = slope[..., _PAIRS_I] - slope[..., _PAIRS_J]
        num = fa[..., _PAIRS_J] - fa[..., _PAIRS_I]
        ok = den != 0
        t = torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), 0.0)
        t = torch.cat((t.clamp(0.0, 1.0), torch.zeros_like(t[..., :1]),
                       torch.ones_like(t[..., :1])), dim=-1)             # (..., K, 8)
        inner = (fa[..., None, :] + t[..., None] * slope[..., None, :]).amax(-1).amin(-1)
        corners = half[:, None, :] * half.new_tensor(_CORNERS)           # (K, 4, 2)
        gap = torch.minimum(self._sdf_local(ua, half), self._sdf_local(ub, half))
        gap = torch.minimum(gap, _point_segment_distance(
            corners, ua[..., None, :], ub[..., None, :]).amin(-1))
        return torch.where(inner > 0, gap, inner)

    def segment_hits(self, a: torch.Tensor, b: torch.Tensor, radius: float = 0.0) -> torch.Tensor:
        """Separating-axis test (box normals and the segment normal) for overlap, plus, for a
        thick link, the vertex distances of :meth:`segment_distance`: bool ``(..., K)``."""
        a, b = _points(a, "a"), _points(b, "b")
        radius = check_positive(radius, "radius", allow_zero=True)
        radius = check_positive(radius, "radius", allow_zero=True)
        centre, half = self._like(a)
        cx, cz, hx, hz = centre[:, 0], centre[:, 1], half[:, 0], half[:, 1]
        ax, az, bx, bz = _split(a, b)
        dx, dz = bx - ax, bz - az
        mx, mz = (ax + bx) / 2 - cx, (az + bz) / 2 - cz
        adx, adz = dx.abs(), dz.abs()
        hit = ((mx.abs() <= hx + adx / 2) & (mz.abs() <= hz + adz / 2)
               & ((dx * mz - dz * mx).abs() <= adz * hx + adx * hz))
        if radius == 0:
            return hit
        r2 = radius * radius
        for px, pz in ((ax, az), (bx, bz)):
            ex, ez = ((px - cx).abs() - hx).clamp_min(0), ((pz - cz).abs() - hz).clamp_min(0)
            hit = hit | (ex * ex + ez * ez <= r2)
        for sx, sz in _CORNERS:
            hit = hit | (_point_segment_sq(cx + sx * hx, cz + sz * hz, ax, az, bx, bz) <= r2)
        return hit
