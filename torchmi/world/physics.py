"""Ground-truth ball physics: gravity, quadratic air drag, Magnus force, capture noise."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .._validation import check_int, check_positive
from ._integrate import rk4, rk4_rollout
from .trajectories import BallTrajectories


def _vec3(value: float | Sequence[float], name: str, scalar_axis: int | None) -> list[float]:
    if isinstance(value, (int, float)):
        if scalar_axis is None:
            raise TypeError(f"{name}: expected 3 numbers, got {value!r}")
        if not math.isfinite(float(value)):
            raise ValueError(f"{name}: expected a finite number, got {value!r}")
        out = [0.0, 0.0, 0.0]
        out[scalar_axis] = float(value)
        return out
    out = [float(v) for v in value]
    if len(out) != 3 or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name}: expected 3 finite numbers, got {value!r}")
    return out


def _uniform(lo: float, hi: float, n: int, generator, dtype, device) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=generator, dtype=dtype, device=device)


@dataclass
class AimedRelease:
    """Release distribution of throws aimed at the robot's catch plane ``y = 0``.

    A release point is drawn uniformly in the box ``x_range x y_range x z_range``; an aim point in
    the plane ``y = 0`` is drawn in the annulus sector around the arm base (origin) with radius in
    ``radius_range`` and elevation angle (from the +x axis, in the x-z plane) in
    ``angle_range_deg``; the flight time to the plane in ``time_range``. The release velocity is
    the drag-free ballistic one, ``v0 = (aim - p0 - g T^2 / 2) / T``, so with small drag the
    ball crosses the plane close to the aim point, well inside the reach 0.2-1.8 m of the default
    planar arm.
    """

    x_range: tuple[float, float] = (-0.5, 0.5)
    y_range: tuple[float, float] = (2.5, 3.5)
    z_range: tuple[float, float] = (0.8, 1.6)
    radius_range: tuple[float, float] = (0.6, 1.5)
    angle_range_deg: tuple[float, float] = (20.0, 160.0)
    time_range: tuple[float, float] = (0.6, 1.0)

    def sample(self, n: int, gravity: torch.Tensor, generator: torch.Generator | None = None
               ) -> torch.Tensor:
        """Release states ``(n, 6)`` (position, velocity) on ``gravity``'s dtype/device."""
        kw = {"generator": generator, "dtype": gravity.dtype, "device": gravity.device}
        p0 = torch.stack([_uniform(*self.x_range, n, **kw), _uniform(*self.y_range, n, **kw),
                          _uniform(*self.z_range, n, **kw)], -1)
        r = _uniform(*self.radius_range, n, **kw)
        ang = torch.deg2rad(_uniform(*self.angle_range_deg, n, **kw))
        aim = torch.stack([r * torch.cos(ang), torch.zeros_like(r), r * torch.sin(ang)], -1)
        T = _uniform(*self.time_range, n, **kw)[:, None]
        v0 = (aim - p0 - 0.5 * gravity * T**2) / T
        return torch.cat([p0, v0], -1)


class BallPhysics:
    """The physical world: a point ball under gravity, quadratic drag and Magnus force.

    Dynamics (standard ballistics with air resistance, e.g. Mueller et al. 2011; the seed's §5.1
    parabola is the ``drag = 0`` case)::

        p'' = g - k |v| v + s_i x v,        s_i = spin + spin_std * z_i,   z_i ~ N(0, I_3)

    integrated with RK4 (``substeps`` steps per sample); observed positions get i.i.d. Gaussian
    capture noise of std ``noise_std`` (the true velocities are returned noise-free).

    Args:
        gravity: magnitude along -z (float, m/s^2) or a full 3-vector.
        drag: quadratic drag coefficient ``k = rho C_d A / (2 m)`` in 1/m (tennis ball ~0.02).
        spin: Magnus vector ``s = C_M omega`` in 1/s (float: about the x axis), 0 for none;
            the mean over throws.
        spin_std: per-throw spin: every throw draws its own Magnus vector around ``spin`` with
            this std per axis (1/s), as real thrown balls each carry their own spin. 0 (the
            default) draws nothing, so throws stay bit-identical to a spin-free generator stream.
            The drawn vectors are returned in ``BallTrajectories.spin``.
        noise_std: capture noise in metres.
        dt: sample spacing in seconds.
        duration: flight duration in seconds (samples ``t_k = k dt`` up to ``duration``).
        release: release distribution with ``sample(n, gravity, generator) -> (n, 6)``;
            default :class:`AimedRelease` (most flights cross ``y = 0`` inside the arm's reach
            after 0.6-1 s, and fly on until ``duration``).
        floor: optional height below which samples are masked out (ball hit the ground).
        substeps: RK4 steps per sample interval.
        dtype, device: of the returned tensors (default: torch's default dtype, CPU).
    """

    def __init__(self, gravity: float | Sequence[float] = 9.81, drag: float = 0.02,
                 spin: float | Sequence[float] = 0.0, spin_std: float = 0.0,
                 noise_std: float = 0.001,
                 dt: float = 0.01, duration: float = 1.5, release: AimedRelease | None = None,
                 floor: float | None = None, substeps: int = 4,
                 dtype: torch.dtype | None = None, device: torch.device | str | None = None
                 ) -> None:
        g = [0.0, 0.0, -check_positive(gravity, "gravity", allow_zero=True)] \
            if isinstance(gravity, (int, float)) else _vec3(gravity, "gravity", None)
        self.gravity = torch.tensor(g, dtype=dtype, device=device)
        self.drag = check_positive(drag, "drag", allow_zero=True)
        self.spin = torch.tensor(_vec3(spin, "spin", 0), dtype=dtype, device=device)
        self.spin_std = check_positive(spin_std, "spin_std", allow_zero=True)
        self.noise_std = check_positive(noise_std, "noise_std", allow_zero=True)
        self.dt = check_positive(dt, "dt")
        self.duration = check_positive(duration, "duration")
        self.release = AimedRelease() if release is None else release
        if floor is not None and not math.isfinite(float(floor)):
            raise ValueError(f"floor: expected a finite height or None, got {floor!r}")
        self.floor = None if floor is None else float(floor)
        self.substeps = check_int(substeps, "substeps")

    def acceleration(self, p: torch.Tensor, v: torch.Tensor,
                     spin: torch.Tensor | None = None) -> torch.Tensor:
        """``g - k|v|v + s x v`` for ``p, v (..., 3)`` -> ``(..., 3)``.

        ``spin``: per-throw Magnus vectors ``(..., 3)`` (default: the fixed ``self.spin``).
        """
        a = self.gravity.to(v) - self.drag * v.norm(dim=-1, keepdim=True) * v
        s = self.spin.to(v) if spin is None else spin
        if spin is not None or bool(self.spin.any()):
            a = a + torch.linalg.cross(s.expand_as(v), v)
        return a

    def fly(self, state0: torch.Tensor, n_steps: int | None = None,
            spin: torch.Tensor | None = None) -> torch.Tensor:
        """Noise-free flights from release states ``(..., 6)`` -> ``(..., T, 6)`` (RK4).

        ``spin``: optional per-throw Magnus vectors ``(..., 3)`` (default: ``self.spin``).
        """
        n_steps = self.n_steps if n_steps is None else check_int(n_steps, "n_steps")
        if spin is None:
            return rk4_rollout(self.acceleration, state0, n_steps, self.dt, self.substeps)
        # the spin rides along as a constant part of the state, so RK4 sees one vector field
        x0 = torch.cat([state0, spin.to(state0).expand(*state0.shape[:-1], 3)], -1)

        def deriv(x: torch.Tensor) -> torch.Tensor:
            v = x[..., 3:6]
            return torch.cat([v, self.acceleration(x[..., :3], v, x[..., 6:]),
                              torch.zeros_like(v)], -1)

        return rk4(deriv, x0, n_steps, self.dt, self.substeps)[..., :6]

    @property
    def n_steps(self) -> int:
        """Samples per flight: ``round(duration / dt) + 1``."""
        return int(round(self.duration / self.dt)) + 1

    def throw(self, n: int, generator: torch.Generator | None = None) -> BallTrajectories:
        """Throw ``n`` balls: ``t (T,)``, noisy ``pos (n, T, 3)``, true ``vel``, ``mask (n, T)``."""
        check_int(n, "n")
        state0 = self.release.sample(n, self.gravity, generator=generator)
        spin = None
        if self.spin_std > 0:
            z = torch.randn(n, 3, generator=generator, dtype=state0.dtype, device=state0.device)
            spin = self.spin.to(state0) + self.spin_std * z
        states = self.fly(state0, spin=spin)
        pos, vel = states[..., :3], states[..., 3:]
        if self.noise_std > 0:
            noise = torch.randn(pos.shape, generator=generator, dtype=pos.dtype,
                                device=pos.device)
            pos = pos + self.noise_std * noise
        t = torch.arange(self.n_steps, dtype=pos.dtype, device=pos.device) * self.dt
        mask = None
        if self.floor is not None:
            # once below the floor the ball stays lost (the bounce is not simulated)
            mask = torch.cumprod((states[..., 2] >= self.floor).to(torch.int8), -1).bool()
        if spin is None:
            spin = self.spin.to(pos).expand(n, 3)
        return BallTrajectories(t, pos, mask=mask, vel=vel, spin=spin)
