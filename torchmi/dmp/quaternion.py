"""Unit quaternions ``(w, x, y, z)`` (scalar first), batched over leading dims.

The logarithm and exponential map between unit quaternions and rotation vectors that the
Cartesian DMP (Ude et al. 2014) needs. ``log(q)`` returns *half* the rotation vector (the
quaternion logarithm's vector part), so ``2 log(g * conj(q))`` is the rotation vector that takes
``q`` to ``g``.
"""

from __future__ import annotations

import torch

from .._validation import as_tensor, check_finite, check_last_dim

#: allowed deviation of ``|q|`` from 1 for quaternions given by the user
UNIT_TOL = 1e-6


def check_unit(q, name: str, *, dtype=None, device=None, tol: float = UNIT_TOL) -> torch.Tensor:
    """``q`` (..., 4) as a tensor, checked finite and unit-norm within ``tol``; renormalised."""
    q = as_tensor(q, name, dtype=dtype, device=device)
    check_finite(q, name)
    check_last_dim(q, name, 4, "a quaternion (w, x, y, z)")
    norm = torch.linalg.vector_norm(q, dim=-1)
    bad = (norm - 1.0).abs() > tol
    if bool(bad.any()):
        worst = float(norm[bad].flatten()[0])
        raise ValueError(f"{name}: expected unit quaternions (|q| = 1 within {tol:g}), got "
                         f"{int(bad.sum())} with another norm (e.g. |q| = {worst:.6g})")
    return q / norm[..., None]


def multiply(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``p * q``: (..., 4), (..., 4) -> (..., 4)."""
    p, q = torch.broadcast_tensors(p, q)
    pw, pv = p[..., :1], p[..., 1:]
    qw, qv = q[..., :1], q[..., 1:]
    w = pw * qw - (pv * qv).sum(-1, keepdim=True)
    v = pw * qv + qw * pv + torch.linalg.cross(pv, qv, dim=-1)
    return torch.cat([w, v], dim=-1)


def conjugate(q: torch.Tensor) -> torch.Tensor:
    """``conj(q) = (w, -x, -y, -z)``, the inverse of a unit quaternion: (..., 4) -> (..., 4)."""
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def log(q: torch.Tensor) -> torch.Tensor:
    """Logarithm of unit quaternions on the short way: (..., 4) -> (..., 3).

    ``log(w, v) = atan2(|v|, w) v / |v|`` with ``q`` first flipped to ``w >= 0`` (``q`` and ``-q``
    are the same rotation), so ``|log q| <= pi / 2``; smooth at the identity (``v -> 0``).
    """
    q = torch.where(q[..., :1] < 0, -q, q)
    w, v = q[..., :1], q[..., 1:]
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    small = n < 1e-8
    n_safe = torch.where(small, torch.ones_like(n), n)
    # atan2(n, w) / n -> 1 / w near the identity (second order: (1 - n^2 / (3 w^2)) / w)
    factor = torch.where(small, (1.0 - n * n / (3.0 * w * w)) / w, torch.atan2(n, w) / n_safe)
    return v * factor


def exp(r: torch.Tensor) -> torch.Tensor:
    """Exponential of pure quaternions ``(0, r)``: (..., 3) -> unit (..., 4), ``(cos|r|, sinc)``."""
    n = torch.linalg.vector_norm(r, dim=-1, keepdim=True)
    small = n < 1e-8
    n_safe = torch.where(small, torch.ones_like(n), n)
    sinc = torch.where(small, 1.0 - n * n / 6.0, torch.sin(n) / n_safe)
    return torch.cat([torch.cos(n), r * sinc], dim=-1)


def rotation_error(goal: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Rotation vector ``2 log(goal * conj(q))`` (..., 3) that rotates ``q`` onto ``goal``."""
    return 2.0 * log(multiply(goal, conjugate(q)))


__all__ = ["check_unit", "conjugate", "exp", "log", "multiply", "rotation_error"]
