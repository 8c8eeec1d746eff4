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


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product along the last dim, broadcasting (written out: faster than linalg.cross
    on large batches of 3-vectors)."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=-1)


def multiply(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``p * q``: (..., 4), (..., 4) -> (..., 4)."""
    p, q = torch.broadcast_tensors(p, q)
    pw, pv = p[..., :1], p[..., 1:]
    qw, qv = q[..., :1], q[..., 1:]
    w = pw * qw - (pv * qv).sum(-1, keepdim=True)
    v = pw * qv + qw * pv + _cross(pv, qv)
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


def rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``q v q^*``: the vectors ``v`` (..., 3) rotated by the unit quaternions ``q`` (..., 4),
    ``v + 2 w (u x v) + 2 u x (u x v)`` with ``q = (w, u)``."""
    w, u = q[..., :1], q[..., 1:]
    c = _cross(u, v)
    return v + 2.0 * (w * c + _cross(u, c))


def from_matrix(rot: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``(w, x, y, z)`` with ``w >= 0`` of rotation matrices ``(..., 3, 3)``.

    Shepperd's method (1978): of the four equivalent formulas ``4 w^2 = 1 + tr R``, ``4 x^2 = 1 +
    R_00 - R_11 - R_22`` etc., each rotation uses the one with the largest square (the best
    conditioned), so the result is accurate for every rotation, 180-degree turns included.
    """
    r = rot
    r00, r11, r22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    # the four candidates, each scaled by 4 times its leading component
    cand = torch.stack([
        torch.stack([1 + r00 + r11 + r22, r[..., 2, 1] - r[..., 1, 2],
                     r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
        torch.stack([r[..., 2, 1] - r[..., 1, 2], 1 + r00 - r11 - r22,
                     r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
        torch.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0],
                     1 - r00 + r11 - r22, r[..., 1, 2] + r[..., 2, 1]], -1),
        torch.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0],
                     r[..., 1, 2] + r[..., 2, 1], 1 - r00 - r11 + r22], -1)], -2)
    lead = torch.diagonal(cand, dim1=-2, dim2=-1)                       # (..., 4)
    best = lead.argmax(-1, keepdim=True)
    q = torch.take_along_dim(cand, best[..., None], dim=-2)[..., 0, :]
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The minimal rotation taking the unit vectors ``a`` onto ``b`` (..., 3): unit (..., 4).

    ``q = (1 + a.b, a x b) / |.|``, the rotation by ``acos(a.b)`` about ``a x b`` (no turn
    about ``a`` itself). For opposite vectors (``1 + a.b < 1e-12``) the half turn about an axis
    perpendicular to ``a`` (``a`` crossed with the coordinate axis least aligned with it).
    """
    a, b = torch.broadcast_tensors(a, b)
    w = 1.0 + (a * b).sum(-1, keepdim=True)
    v = _cross(a, b)
    eye = torch.eye(3, dtype=a.dtype, device=a.device)
    least = eye[a.abs().argmin(-1)]
    perp = _cross(a, least)
    perp = perp / torch.linalg.vector_norm(perp, dim=-1, keepdim=True)
    opposite = w < 1e-12
    q = torch.where(opposite, torch.cat([torch.zeros_like(w), perp], -1), torch.cat([w, v], -1))
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


def _jacobian_coefficients(xi: torch.Tensor):
    """``a = (1 - cos t) / t^2``, ``b = (t - sin t) / t^3`` of the SO(3) right Jacobian at the
    rotation vectors ``xi`` (..., 3), with ``da/dt``, ``db/dt`` and ``t = |xi|`` (series below
    1e-3 rad). Each returned as (..., 1)."""
    t2 = (xi * xi).sum(-1, keepdim=True)
    t = t2.sqrt()
    small = t < 1e-3
    ts = torch.where(small, torch.ones_like(t), t)
    a = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(ts)) / ts ** 2)
    b = torch.where(small, 1.0 / 6.0 - t2 / 120.0, (ts - torch.sin(ts)) / ts ** 3)
    da = torch.where(small, -t / 12.0, (ts * torch.sin(ts) - 2.0 * (1.0 - torch.cos(ts)))
                     / ts ** 3)
    db = torch.where(small, -t / 60.0, (3.0 * torch.sin(ts) - 2.0 * ts - ts * torch.cos(ts))
                     / ts ** 4)
    return t, a, b, da, db


def right_jacobian(xi: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``J_r(xi) v = v - a xi x v + b xi x (xi x v)``: (..., 3), (..., 3) -> (..., 3).

    The right Jacobian of SO(3): ``d/dt exp(xi) = exp(xi) [J_r(xi) dxi/dt]^`` (rotation vector
    ``xi``, ``a``, ``b`` as :func:`_jacobian_coefficients`)."""
    _, a, b, _, _ = _jacobian_coefficients(xi)
    c = _cross(xi, v)
    return v - a * c + b * _cross(xi, c)


def right_jacobian_rate(xi: torch.Tensor, xid: torch.Tensor, xidd: torch.Tensor
                        ) -> torch.Tensor:
    """``d/dt [J_r(xi) xid]`` for trajectories with ``xi``, ``xid``, ``xidd`` (..., 3)."""
    t, a, b, da, db = _jacobian_coefficients(xi)
    t_dot = (xi * xid).sum(-1, keepdim=True) / t.clamp_min(1e-12)
    c1 = _cross(xi, xid)
    c2 = _cross(xi, xidd)
    return (xidd - da * t_dot * c1 - a * c2 + db * t_dot * _cross(xi, c1)
            + b * (_cross(xid, c1) + _cross(xi, c2)))


def right_jacobian_inv(xi: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``J_r(xi)^-1 v = v + xi x v / 2 + (1/t^2 - (1 + cos t) / (2 t sin t)) xi x (xi x v)``
    (``t = |xi| < 2 pi``; series below 1e-3 rad): (..., 3), (..., 3) -> (..., 3)."""
    t2 = (xi * xi).sum(-1, keepdim=True)
    t = t2.sqrt()
    small = t < 1e-3
    ts = torch.where(small, torch.ones_like(t), t)
    k = torch.where(small, 1.0 / 12.0 + t2 / 720.0,
                    1.0 / ts ** 2 - (1.0 + torch.cos(ts)) / (2.0 * ts * torch.sin(ts)))
    c = _cross(xi, v)
    return v + 0.5 * c + k * _cross(xi, c)


__all__ = ["between", "check_unit", "conjugate", "exp", "from_matrix", "log", "multiply",
           "right_jacobian", "right_jacobian_inv", "right_jacobian_rate", "rotate",
           "rotation_error"]
