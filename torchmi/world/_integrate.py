"""Fixed-step RK4 for second-order dynamics p'' = a(p, v), shared by physics and world models."""

from __future__ import annotations

from collections.abc import Callable

import torch

Accel = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
Deriv = Callable[[torch.Tensor], torch.Tensor]


def rk4(deriv: Deriv, state0: torch.Tensor, n_steps: int, dt: float,
        substeps: int = 1) -> torch.Tensor:
    """Classical RK4 for ``x' = deriv(x)`` returning every sample, ``(..., T, D)``.

    ``state0 (..., D)`` is the state at ``t = 0``; samples at ``t_k = k * dt`` for
    ``k = 0..n_steps-1``, each interval split into ``substeps`` steps. Written with fused
    ``add(..., alpha=)`` on the whole state so that a backward pass through it stays short.
    """
    h = dt / substeps
    x = state0
    out = [state0]
    for i in range((n_steps - 1) * substeps):
        k1 = deriv(x)
        k2 = deriv(torch.add(x, k1, alpha=0.5 * h))
        k3 = deriv(torch.add(x, k2, alpha=0.5 * h))
        k4 = deriv(torch.add(x, k3, alpha=h))
        x = torch.add(x, torch.add(torch.add(k1, torch.add(k2, k3), alpha=2.0), k4),
                      alpha=h / 6.0)
        if (i + 1) % substeps == 0:
            out.append(x)
    return torch.stack(out, -2)


def rk4_into(make_deriv: Callable[[torch.Tensor, torch.Tensor], Callable[[], None]],
             state0: torch.Tensor, n_steps: int, dt: float) -> torch.Tensor:
    """The RK4 of :func:`rk4` (no substeps) in preallocated buffers, without autograd:
    ``(T, *state0.shape)`` samples at ``t_k = k dt``.

    ``make_deriv(src, dst)`` returns a callable that writes ``deriv(src)`` into ``dst`` (both
    fixed buffers of ``state0``'s shape), so that a derivative made of many small kernels
    builds its views of the buffers once, not at each of the ``4 (T - 1)`` stages; the stages
    are ``x + c k`` into one buffer and ``k1 + 2 k2 + 2 k3 + k4`` accumulated in another.
    """
    h = dt
    x, xs, k, acc = state0.clone(), torch.empty_like(state0), torch.empty_like(state0), \
        torch.empty_like(state0)
    out = state0.new_empty(n_steps, *state0.shape)
    out[0] = x
    first, later = make_deriv(x, acc), make_deriv(xs, k)
    for i in range(n_steps - 1):
        first()
        torch.add(x, acc, alpha=0.5 * h, out=xs)
        later()
        acc.add_(k, alpha=2.0)
        torch.add(x, k, alpha=0.5 * h, out=xs)
        later()
        acc.add_(k, alpha=2.0)
        torch.add(x, k, alpha=h, out=xs)
        later()
        x.add_(acc.add_(k), alpha=h / 6.0)
        out[i + 1] = x
    return out


def second_order(accel: Accel) -> Deriv:
    """``x = (p, v)`` -> ``x' = (v, a(p, v))`` for ``p, v (..., 3)``."""
    return lambda x: torch.cat([x[..., 3:], accel(x[..., :3], x[..., 3:])], -1)


def rk4_rollout(accel: Accel, state0: torch.Tensor, n_steps: int, dt: float,
                substeps: int = 1) -> torch.Tensor:
    """Integrate ``state = (p, v)`` of ``p'' = accel(p, v)`` with RK4 and return every sample.

    Args:
        accel: ``a(p, v) -> (..., 3)`` for ``p, v`` of shape ``(..., 3)``.
        state0: ``(..., 6)`` position and velocity at ``t = 0``.
        n_steps: number of returned samples ``T`` (``t_k = k * dt``, ``k = 0..T-1``).
        dt: sample spacing in seconds; each interval is split into ``substeps`` RK4 steps.

    Returns:
        ``(..., T, 6)`` states. RK4 is exact for polynomial flights up to degree 4, so the
        drag-free parabola is reproduced to rounding error.
    """
    return rk4(second_order(accel), state0, n_steps, dt, substeps)


def hermite(states: torch.Tensor, dt: float, t_query: torch.Tensor, dim: int = 3
            ) -> torch.Tensor:
    """Cubic Hermite interpolation of sampled ``(p, v)`` at arbitrary times.

    Args:
        states: ``(..., T, D)`` samples at ``t_k = k * dt``, position ``[..., :dim]`` and
            velocity ``[..., dim:2 dim]`` first (further columns, e.g. a latent spin, are
            ignored); ``dim`` 3 (a flight) or e.g. 1 (a distance to a plane and its rate).
        t_query: ``(..., Tq)`` times relative to the first sample, clamped to ``[0, (T-1) dt]``.

    Returns:
        ``(..., Tq, dim)`` positions (error O(dt^4), uses the sampled velocities as slopes).
    """
    T = states.shape[-2]
    if T == 1:
        return states[..., :1, :dim].expand(*t_query.shape, dim)
    states = states[..., :2 * dim]
    flat = t_query.reshape(-1, t_query.shape[-1])
    shared = flat.shape[0] > 1 and bool((flat == flat[:1]).all())
    # one clock for every flight (the common case): index the samples once, not per flight
    s = ((flat[0] if shared else t_query) / dt).clamp(0, T - 1)
    i = s.floor().clamp(max=T - 2).long()
    u = (s - i)[..., None]
    if shared:
        a, b = states.index_select(-2, i), states.index_select(-2, i + 1)
    else:
        idx = i[..., None].expand(*i.shape, 2 * dim)
        a, b = states.gather(-2, idx), states.gather(-2, idx + 1)
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    out = (h00 * a[..., :dim] + h10 * dt * a[..., dim:] + h01 * b[..., :dim]
           + h11 * dt * b[..., dim:])
    return out.expand(*t_query.shape, dim) if shared else out


def hermite_matrix(dt: float, n_samples: int, t_query: torch.Tensor) -> torch.Tensor:
    """The weights of :func:`hermite` as a matrix: ``M (..., Tq, 2 T)`` with
    ``hermite(states, dt, t_query)[..., q, :] = sum_k M[..., q, k] p_k + M[..., q, T + k] v_k``
    for samples ``(p_k, v_k)``, ``k < T = n_samples`` (``T >= 2``).

    Interpolating many sampled signals at the same times (a flight and its sensitivities) is
    then one matrix product instead of four scaled gathers per signal.
    """
    T = n_samples
    s = (t_query / dt).clamp(0, T - 1)
    i = s.floor().clamp(max=T - 2).long()
    u = s - i
    u2, u3 = u * u, u * u * u
    weights = torch.stack([2 * u3 - 3 * u2 + 1, -2 * u3 + 3 * u2,
                           dt * (u3 - 2 * u2 + u), dt * (u3 - u2)], -1)       # (..., Tq, 4)
    cols = torch.stack([i, i + 1, T + i, T + i + 1], -1)
    return weights.new_zeros(*t_query.shape, 2 * T).scatter_(-1, cols, weights)
