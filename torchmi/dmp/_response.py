"""Exact response of the linear transformation system to a known forcing, without time stepping.

In normalised time ``s = t / tau`` the transformation system (seed eqs. 2.6-2.7) with the error
``e = y - g`` and the scaled velocity ``z = tau * dy/dt`` is the linear time-invariant system

    d/ds [e, z] = M [e, z] + [0, F(s)],      M = [[0, 1], [-alpha_z beta_z, -alpha_z]].

Its solution is ``[e, z](s) = exp(M s) [e0, z0] + int_0^s exp(M (s - r)) [0, 1] F(r) dr``. The
forcing is a linear combination of known functions ``u_j(s)`` (basis x gate), so the response to
each ``u_j`` is computed once per time grid (a convolution with the impulse response, evaluated by
composite Simpson quadrature on a grid finer than the output grid, by FFT) and a rollout of any
number of primitives/goals is a small matrix product.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

#: largest quadrature step in normalised time, as a fraction of the basis spacing 1 / n_basis
QUAD_FRACTION = 0.05


def oversampling(ds_max: float | torch.Tensor, n_basis: int) -> int | torch.Tensor:
    """Even number ``r`` of Simpson sub-steps per output step ``ds_max`` (normalised time);
    elementwise (an integer tensor) for a tensor of steps."""
    step = QUAD_FRACTION / max(n_basis, 1)
    if isinstance(ds_max, torch.Tensor):
        return (2 * torch.ceil(ds_max / (2.0 * step))).clamp_min(2).long()
    return max(2, 2 * math.ceil(ds_max / (2.0 * step)))


def transition(alpha_z: float, beta_z: float, s: torch.Tensor) -> torch.Tensor:
    """State-transition matrices ``exp(M s)``: ``s`` (...) -> (..., 2, 2), in closed form.

    ``exp(M s) = exp(-alpha_z s / 2) (c(s) I + q(s) (M + alpha_z / 2 I))`` with
    ``mu^2 = alpha_z^2 / 4 - alpha_z beta_z`` and ``(c, q) = (cosh(mu s), sinh(mu s) / mu)``;
    trigonometric for ``mu^2 < 0`` (under-damped) and ``(1, s)`` when critically damped.
    """
    half = 0.5 * alpha_z
    mu2 = half * half - alpha_z * beta_z
    if abs(mu2) <= 1e-12 * half * half:
        c, q = torch.ones_like(s), s
    elif mu2 > 0:
        mu = math.sqrt(mu2)
        c, q = torch.cosh(mu * s), torch.sinh(mu * s) / mu
    else:
        mu = math.sqrt(-mu2)
        c, q = torch.cos(mu * s), torch.sin(mu * s) / mu
    decay = torch.exp(-half * s)
    c, q = c * decay, q * decay
    row_e = torch.stack([c + half * q, q], dim=-1)
    row_z = torch.stack([-alpha_z * beta_z * q, c - half * q], dim=-1)
    return torch.stack([row_e, row_z], dim=-2)


def responses(alpha_z: float, beta_z: float, s_fine: torch.Tensor, r: int | torch.Tensor,
              forcing: Callable[[torch.Tensor], torch.Tensor]
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Homogeneous and forced responses on the output grid ``s_fine[..., ::r]``.

    Args:
        alpha_z, beta_z: gains of the transformation system.
        s_fine: (..., M) uniform fine grid of normalised times starting at 0, ``M = r (T - 1) + 1``.
        r: even number of fine steps per output step; or a (...,) integer tensor, one per grid
            (each grid then has its own step, ``M = max(r) (T - 1) + 1``): primitives of
            different durations keep the quadrature they would have alone.
        forcing: maps normalised times (..., M) to the forcing functions ``u_j`` (..., M, J).

    Returns:
        ``phi`` (..., T, 2, 2) the transition matrices, ``ge`` and ``gz`` (..., T, J) the responses
        of ``e`` and ``z`` to each ``u_j`` from rest, and ``u`` (..., T, J) the forcing functions
        on the output grid.
    """
    n_fine = s_fine.shape[-1]
    phi_fine = transition(alpha_z, beta_z, s_fine)
    u_fine = forcing(s_fine)
    # composite Simpson weights 1,4,2,...,4,1: the start's weight on u, the end's on the kernel
    weights = torch.full((n_fine,), 2.0, dtype=s_fine.dtype, device=s_fine.device)
    weights[1::2] = 4.0
    weights[0] = 1.0
    u_hat = u_fine * weights[:, None]
    kernels = phi_fine[..., 1].clone()  # (..., M, 2): impulse responses of e and z to F
    kernels[..., 0, :] = kernels[..., 0, :] * 0.5
    n_fft = 1 << (2 * n_fine - 2).bit_length()
    spec_u = torch.fft.rfft(u_hat, n=n_fft, dim=-2)
    spec_k = torch.fft.rfft(kernels, n=n_fft, dim=-2)
    step = (s_fine[..., 1:2] - s_fine[..., 0:1])[..., None] / 3.0  # (..., 1, 1)
    if isinstance(r, int):
        def out(v: torch.Tensor) -> torch.Tensor:
            return v[..., :n_fine:r, :]
    else:  # every grid's own samples 0, r, 2r, ... (r even: Simpson ends on each of them)
        n_out = (n_fine - 1) // int(r.max()) + 1
        index = torch.arange(n_out, device=r.device) * r[..., None]

        def out(v: torch.Tensor) -> torch.Tensor:
            idx = index.reshape(*index.shape, *([1] * (v.ndim - index.ndim)))
            return v.gather(index.ndim - 1, idx.expand(*index.shape, *v.shape[index.ndim:]))
    ge = out(torch.fft.irfft(spec_u * spec_k[..., 0:1], n=n_fft, dim=-2)) * step
    gz = out(torch.fft.irfft(spec_u * spec_k[..., 1:2], n=n_fft, dim=-2)) * step
    # the integral over [0, 0] is zero; the convolution's first term is not
    ge = torch.cat([torch.zeros_like(ge[..., :1, :]), ge[..., 1:, :]], dim=-2)
    gz = torch.cat([torch.zeros_like(gz[..., :1, :]), gz[..., 1:, :]], dim=-2)
    return out(phi_fine.flatten(-2)).unflatten(-1, (2, 2)), ge, gz, out(u_fine)
