"""Per-axis polynomial ball regression (seed §5.1.1) and catch-point prediction."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import nn

from .._validation import (
    as_tensor,
    check_finite,
    check_int,
    check_last_dim,
    check_mask,
    check_positive,
    check_real,
    check_shape,
)
from ..errors import NotFittedError, ShapeError


def _point3(value, name: str, like: torch.Tensor) -> torch.Tensor:
    if isinstance(value, str) or not hasattr(value, "__len__") or len(value) != 3:
        raise ValueError(f"{name}: expected 3 numbers (x, y, z), got {value!r}")
    return torch.tensor([check_real(v, name) for v in value], dtype=like.dtype,
                        device=like.device)


def _times_like(t: torch.Tensor, pos: torch.Tensor, name: str) -> torch.Tensor:
    """Broadcast times ``(T,)`` / ``(..., T)`` against positions ``(..., T, 3)``."""
    if t.shape[-1] != pos.shape[-2]:
        raise ShapeError(f"{name}: expected last dimension {pos.shape[-2]} (one time per sample "
                         f"of pos {tuple(pos.shape)}), got {tuple(t.shape)}")
    return t.expand(pos.shape[:-1])


class BallRegression(nn.Module):
    """Least-squares polynomial in time per axis, batched over throws (seed §5.1.1).

    ``p_d(t) = a_d (t - t_shift)^2 / 2 + sum_j c_dj ((t - t_shift) / t_scale)^j`` with degree
    ``degrees[d]`` per axis. Without ``gravity`` (``a = 0``) the default ``(1, 1, 2)`` is the
    drag-free ballistic model with a free curvature per throw (x, y linear, z quadratic). With a
    known or learned acceleration ``gravity`` only the release state is fitted (degrees default
    to ``(1, 1, 1)``: position and velocity, the seed's Setting C), a linear fit that stays
    bounded on short or noisy observations where a free quadratic extrapolates wildly. Time is
    shifted and scaled per throw for conditioning.

    Args:
        degrees: polynomial degree of x, y, z (default ``(1, 1, 2)``, or ``(1, 1, 1)`` with
            ``gravity``).
        batch_shape: batch shape of the fitted coefficients (set by :meth:`fit`; a constructor
            argument so that ``BallRegression(**reg.config())`` can load ``reg.state_dict()``).
        ridge: relative Tikhonov regularisation of the normal equations (keeps fits on too few
            points finite; such fits are reported with a warning).
        gravity: known acceleration: a magnitude along -z (m/s^2) or a 3-vector (e.g. a world
            model's learned gravity); None fits the curvature freely.

    Buffers: ``coef (*batch_shape, 3, max_degree + 1)``, ``t_shift``, ``t_scale``
    ``(*batch_shape,)``, ``fitted`` (bool scalar).
    """

    def __init__(self, degrees: Sequence[int] | None = None, batch_shape: Sequence[int] = (),
                 ridge: float = 1e-12, gravity: float | Sequence[float] | None = None) -> None:
        super().__init__()
        if gravity is None:
            acc = [0.0, 0.0, 0.0]
        elif isinstance(gravity, (int, float)) or (torch.is_tensor(gravity) and gravity.ndim == 0):
            acc = [0.0, 0.0, -check_positive(gravity, "gravity", allow_zero=True)]
        else:
            if isinstance(gravity, str) or not hasattr(gravity, "__len__") or len(gravity) != 3:
                raise ValueError(f"gravity: expected a magnitude or 3 finite numbers, "
                                 f"got {gravity!r}")
            acc = [check_real(a, "gravity") for a in gravity]
        self.gravity = None if gravity is None else acc
        if degrees is None:
            degrees = (1, 1, 2) if gravity is None else (1, 1, 1)
        if isinstance(degrees, str) or not hasattr(degrees, "__len__") or len(degrees) != 3:
            raise ValueError(f"degrees: expected 3 non-negative ints (x, y, z), got {degrees!r}")
        degrees = [check_int(d, "degrees", minimum=0) for d in degrees]
        self.degrees = degrees
        self.ridge = check_positive(ridge, "ridge", allow_zero=True)
        batch_shape = check_shape(batch_shape, "batch_shape")
        P = max(degrees) + 1
        self.register_buffer("coef", torch.zeros(*batch_shape, 3, P))
        self.register_buffer("t_shift", torch.zeros(batch_shape))
        self.register_buffer("t_scale", torch.ones(batch_shape))
        self.register_buffer("fitted", torch.tensor(False))
        self.register_buffer("_colmask", (torch.arange(P)[None] <= torch.tensor(degrees)[:, None])
                             .to(torch.get_default_dtype()), persistent=False)

    def config(self) -> dict:
        """JSON-serialisable constructor kwargs (see HELPERS: save/load round trip)."""
        return {"degrees": list(self.degrees), "batch_shape": list(self.coef.shape[:-2]),
                "ridge": self.ridge, "gravity": self.gravity}

    def _known(self, t: torch.Tensor) -> torch.Tensor:
        """The known-acceleration part ``a (t - t_shift)^2 / 2``, ``(..., T, 3)``."""
        u = t - self.t_shift[..., None]
        return 0.5 * u[..., None] ** 2 * torch.tensor(self.gravity, dtype=t.dtype, device=t.device)

    def _vander(self, t: torch.Tensor) -> torch.Tensor:
        u = (t - self.t_shift[..., None]) / self.t_scale[..., None]
        P = self.coef.shape[-1]
        return u[..., None] ** torch.arange(P, device=t.device, dtype=t.dtype)

    @torch.no_grad()
    def fit(self, t, pos, mask=None) -> BallRegression:
        """Fit every throw's polynomials by (masked) linear least squares.

        Args:
            t: times ``(T,)`` or ``(..., T)``.
            pos: positions ``(..., T, 3)``; the batch dims ``...`` become ``batch_shape``.
            mask: optional ``(..., T)`` bool, False samples are ignored (padding, missing frames).

        Returns:
            self. Normal equations ``(V^T W V + lambda I) c = V^T W p`` per throw and axis.
        """
        pos = check_finite(as_tensor(pos, "pos"), "pos")
        check_last_dim(pos, "pos", 3, "x, y, z")
        t = check_finite(as_tensor(t, "t", dtype=pos.dtype, device=pos.device), "t")
        t = _times_like(t, pos, "t")
        w = torch.ones_like(t) if mask is None else check_mask(mask, t.shape, "mask").to(pos)
        n_obs = w.sum(-1)
        need = max(self.degrees) + 1
        if bool((n_obs < need).any()):
            i = int((n_obs < need).flatten().nonzero()[0])
            raise ValueError(f"mask: throw {i} has {int(n_obs.flatten()[i])} observed sample(s); "
                             f"a polynomial of degree {need - 1} needs at least {need} (observe "
                             f"longer, or fit lower degrees=)")
        wsum = n_obs.clamp_min(1)
        shift = (w * t).sum(-1) / wsum
        spread = ((w * (t - shift[..., None]) ** 2).sum(-1) / wsum).sqrt()
        if need > 1 and bool((spread <= 0).any()):
            raise ValueError("t: the observed sample times of a throw are all equal; a "
                             "polynomial in time needs distinct times")
        batch = pos.shape[:-2]
        if self.coef.shape[:-2] != batch:
            self.coef = torch.zeros(*batch, *self.coef.shape[-2:], dtype=pos.dtype,
                                    device=pos.device)
        self.t_shift = shift
        self.t_scale = torch.where(spread > 0, spread, torch.ones_like(spread))
        V = self._vander(t)[..., None, :, :] * self._colmask.to(pos)[:, None, :]  # (...,3,T,P)
        Vw = V * w[..., None, :, None]
        A = Vw.transpose(-1, -2) @ V
        eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
        scale = A.diagonal(dim1=-2, dim2=-1).mean(-1)[..., None, None].clamp_min(1e-300)
        A = A + eye * (1 - self._colmask.to(pos))[:, :, None] + self.ridge * scale * eye
        if self.gravity is not None:
            pos = pos - self._known(t)
        b = Vw.transpose(-1, -2) @ pos.transpose(-1, -2)[..., None]
        self.coef = torch.linalg.solve(A, b)[..., 0]
        self.fitted = torch.tensor(True, device=pos.device)
        return self

    def _check_fitted(self) -> None:
        if not bool(self.fitted):
            raise NotFittedError("BallRegression: call fit(t, pos) before predict/velocity")

    def predict(self, t_query) -> torch.Tensor:
        """Positions at ``t_query`` (``(Tq,)`` or ``(*batch_shape, Tq)``) -> ``(*batch, Tq, 3)``."""
        self._check_fitted()
        t_query = self._query_times(t_query)
        out = self._vander(t_query) @ self.coef.transpose(-1, -2)
        return out if self.gravity is None else out + self._known(t_query)

    def _query_times(self, t_query) -> torch.Tensor:
        """``t_query`` as ``(*batch_shape, Tq)``, checked (finite; ``(Tq,)`` or batched)."""
        t_query = as_tensor(t_query, "t_query", dtype=self.coef.dtype, device=self.coef.device)
        check_finite(t_query, "t_query")
        batch = tuple(self.coef.shape[:-2])
        if t_query.ndim == 0 or (t_query.ndim > 1 and tuple(t_query.shape[:-1]) != batch):
            raise ShapeError(f"t_query: expected (Tq,) or (*batch_shape, Tq) with batch_shape "
                             f"{batch}, got {tuple(t_query.shape)}")
        return t_query.expand(*batch, t_query.shape[-1])

    def velocity(self, t_query) -> torch.Tensor:
        """Time derivative of :meth:`predict`, ``(*batch, Tq, 3)``."""
        self._check_fitted()
        t_query = self._query_times(t_query)
        P = self.coef.shape[-1]
        j = torch.arange(P, device=t_query.device, dtype=t_query.dtype)
        u = (t_query - self.t_shift[..., None]) / self.t_scale[..., None]
        dV = j * u[..., None] ** (j - 1).clamp_min(0)
        vel = dV @ self.coef.transpose(-1, -2) / self.t_scale[..., None, None]
        if self.gravity is not None:
            acc = torch.tensor(self.gravity, dtype=vel.dtype, device=vel.device)
            vel = vel + (t_query - self.t_shift[..., None])[..., None] * acc
        return vel


class CatchPoint(NamedTuple):
    """Where and when flights first cross the catch plane (all ``(n,)`` or ``(n, 3)``)."""

    point: torch.Tensor      # (..., 3) crossing point (NaN-free; zeros where never crossed)
    time: torch.Tensor       # (...,) crossing time (inf where never crossed)
    crossed: torch.Tensor    # (...,) bool: the flight reaches the plane within the samples
    reachable: torch.Tensor  # (...,) bool: crossed and inside the annulus r_min <= r <= r_max
    velocity: torch.Tensor | None = None  # (..., 3) velocity at the crossing (zeros if none)


def _plane(base, normal, r_min, r_max, like: torch.Tensor
           ) -> tuple[torch.Tensor, torch.Tensor, float, float]:
    """Checked catch plane of :func:`catch_point`: ``base (3,)``, unit ``normal (3,)``, radii."""
    base_t = _point3(base, "base", like)
    n = _point3(normal, "normal", like)
    if float(n.norm()) == 0:
        raise ValueError(f"normal: expected a non-zero vector, got {normal!r}")
    r_min = check_positive(r_min, "r_min", allow_zero=True)
    r_max = check_positive(r_max, "r_max", allow_zero=True)
    if not r_min <= r_max:
        raise ValueError(f"r_max: expected r_min <= r_max, got r_min={r_min}, r_max={r_max}")
    return base_t, n / n.norm(), r_min, r_max


def catch_point(t, pos, mask=None, *, base: Sequence[float] = (0.0, 0.0, 0.0),
                normal: Sequence[float] = (0.0, 1.0, 0.0), r_min: float = 0.2,
                r_max: float = 1.8) -> CatchPoint:
    """First crossing of the plane through ``base`` with ``normal``, and whether it is reachable.

    The crossing is located between consecutive samples where the signed distance
    ``d = (p - base) . n`` changes sign (or hits 0) and linearly interpolated; it is reachable when
    its distance to ``base`` lies in ``[r_min, r_max]`` (the planar arm's annulus
    ``|l1 - l2| <= r <= l1 + l2``; defaults: the plane ``y = 0`` and links (1.0, 0.8)).

    Args:
        t: times ``(T,)`` or ``(..., T)``.
        pos: predicted or observed flights ``(..., T, 3)``.
        mask: optional ``(..., T)`` valid samples (a crossing needs two valid neighbours).

    Returns:
        :class:`CatchPoint` batched over ``...``.
    """
    pos = check_finite(as_tensor(pos, "pos"), "pos")
    check_last_dim(pos, "pos", 3, "x, y, z")
    t = check_finite(as_tensor(t, "t", dtype=pos.dtype, device=pos.device), "t")
    t = _times_like(t, pos, "t")
    base_t, n, r_min, r_max = _plane(base, normal, r_min, r_max, pos)
    d = (pos - base_t) @ n
    valid = torch.ones_like(d, dtype=torch.bool) if mask is None else \
        check_mask(mask, d.shape, "mask").to(pos.device)
    if bool((valid[..., :-1] & valid[..., 1:] & (t[..., 1:] <= t[..., :-1])).any()):
        raise ValueError("t: sample times must increase along the last dimension")
    d0, d1 = d[..., :-1], d[..., 1:]
    seg = valid[..., :-1] & valid[..., 1:] & ((d0 > 0) != (d1 > 0)) | (d0 == 0) & valid[..., :-1]
    crossed = seg.any(-1)
    k = seg.to(torch.int8).argmax(-1, keepdim=True)  # first crossing segment
    a, b = d0.gather(-1, k), d1.gather(-1, k)
    denom = a - b
    u = torch.where(denom != 0, a / torch.where(denom != 0, denom, torch.ones_like(denom)),
                    torch.zeros_like(a))
    t0, t1 = t[..., :-1].gather(-1, k), t[..., 1:].gather(-1, k)
    kk = k[..., None].expand(*k.shape, 3)
    p0, p1 = pos[..., :-1, :].gather(-2, kk)[..., 0, :], pos[..., 1:, :].gather(-2, kk)[..., 0, :]
    point = p0 + u * (p1 - p0)
    time = (t0 + u * (t1 - t0))[..., 0]
    # the crossing segment's secant velocity (the velocity at its midpoint for a parabola)
    span = torch.where(t1 > t0, t1 - t0, torch.ones_like(t1))
    velocity = torch.where(crossed[..., None], (p1 - p0) / span, torch.zeros_like(point))
    point = torch.where(crossed[..., None], point, torch.zeros_like(point))
    time = torch.where(crossed, time, torch.full_like(time, float("inf")))
    r = (point - base_t).norm(dim=-1)
    reachable = crossed & (r >= r_min) & (r <= r_max)
    return CatchPoint(point, time, crossed, reachable, velocity)
