"""Fixed-step RK4 for second-order dynamics p'' = a(p, v), shared by physics and world models."""

from __future__ import annotations

from collections.abc import Callable

import torch

Accel = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def rk4_rollout(accel: Accel, state0: torch.Tensor, n_steps: int, dt: float,
                substeps: int = 1) -> torch.Tensor:
    """Integrate ``state = (p, v)`` with classical RK4 and return every sample.

    Args:
        accel: ``a(p, v) -> (..., 3)`` for ``p, v`` of shape ``(..., 3)``.
        state0: ``(..., 6)`` position and velocity at ``t = 0``.
        n_steps: number of returned samples ``T`` (``t_k = k * dt``, ``k = 0..T-1``).
        dt: sample spacing in seconds; each interval is split into ``substeps`` RK4 steps.

    Returns:
        ``(..., T, 6)`` states. RK4 is exact for polynomial flights up to degree 4, so the
        drag-free parabola is reproduced to rounding error.
    """
    h = dt / substeps
    p, v = state0[..., :3], state0[..., 3:]
    out = [state0]
    for _ in range((n_steps - 1) * substeps):
        k1p, k1v = v, accel(p, v)
        k2p, k2v = v + 0.5 * h * k1v, accel(p + 0.5 * h * k1p, v + 0.5 * h * k1v)
        k3p, k3v = v + 0.5 * h * k2v, accel(p + 0.5 * h * k2p, v + 0.5 * h * k2v)
        k4p, k4v = v + h * k3v, accel(p + h * k3p, v + h * k3v)
        p = p + h / 6.0 * (k1p + 2 * k2p + 2 * k3p + k4p)
        v = v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        out.append(torch.cat([p, v], -1))
    return torch.stack(out[::substeps] if substeps > 1 else out, -2)


def hermite(states: torch.Tensor, dt: float, t_query: torch.Tensor) -> torch.Tensor:
    """Cubic Hermite interpolation of sampled ``(p, v)`` at arbitrary times.

    Args:
        states: ``(..., T, 6)`` samples at ``t_k = k * dt``.
        t_query: ``(..., Tq)`` times relative to the first sample, clamped to ``[0, (T-1) dt]``.

    Returns:
        ``(..., Tq, 3)`` positions (error O(dt^4), uses the sampled velocities as slopes).
    """
    T = states.shape[-2]
    s = (t_query / dt).clamp(0, T - 1)
    i = s.floor().clamp(max=max(T - 2, 0)).long()
    u = (s - i)[..., None]
    if T == 1:
        return states[..., :1, :3].expand(*t_query.shape, 3)
    idx = i[..., None].expand(*i.shape, 6)
    a = states.gather(-2, idx)
    b = states.gather(-2, idx + 1)
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * a[..., :3] + h10 * dt * a[..., 3:] + h01 * b[..., :3] + h11 * dt * b[..., 3:]
