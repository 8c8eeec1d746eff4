"""DMP that reaches its goal with a prescribed velocity (Muelling et al. 2013; Kober et al. 2010).

The goal moves with the final velocity ``gd``, ``g_m(t) = g + gd (t - tau)``, so that it sits at
``g`` at ``t = tau``, and the transformation system follows it:

    tau^2 ydd = alpha_z (beta_z (g_m - y) + tau (gd - yd)) + F.

With ``e = y - g_m`` and ``v = tau (yd - gd)`` this is the ordinary transformation system in
``(e, v)`` (``g_m`` has no acceleration): ``tau de/dt = v``, ``tau dv/dt = alpha_z (-beta_z e - v)
+ F``. So a final-velocity DMP is a :class:`torchmi.DMP` run in the moving frame: its exact
closed-form rollout from ``y0 - g_m(0)`` with start velocity ``yd0 - gd``, shifted back by
``g_m(t)``; imitation fits the DMP to the demo seen from that frame, ``y(t) - gd t``, which ends
at rest at ``g - gd tau``.

Like every DMP it only converges to its (moving) goal, so at ``t = tau`` a residual of the
homogeneous response is left (a few per cent for a new goal). With ``exact_end=True`` (default)
a terminal correction removes it exactly: two smooth forcing functions that vanish outside
``0 < s < 1``, ``c_1 = K s^6 (1 - s)`` and ``c_2 = K s^6 (1 - s)^2`` (``K = alpha_z beta_z``),
are added with the amplitudes that null ``e`` and ``v`` at ``s = 1``. Their responses at
``s = 1`` form a fixed 2 x 2 matrix (time-normalised, independent of ``tau``), so the
amplitudes are one small solve per rollout, and the movement stays linear in the weights.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..errors import ShapeError
from ._response import oversampling, responses
from .dmp import DMP
from .trajectory import Trajectory


def _correction(s: torch.Tensor, k: float) -> torch.Tensor:
    """Terminal-correction forcing functions ``K s^6 (1 - s)^{1, 2}`` on ``0 < s < 1``: (..., 2)."""
    inside = ((s > 0) & (s < 1)).to(s.dtype)
    base = k * s ** 6 * (1.0 - s) * inside
    return torch.stack([base, base * (1.0 - s)], dim=-1)


class FinalVelocityDMP(DMP):
    """Discrete DMP with a goal velocity (module docstring for the equations).

    Same arguments as :class:`torchmi.DMP` (``feature_scaling`` is not supported). Adds the
    buffer ``demo_goal_velocity`` (*batch, D) (the demo's final velocity); ``demo_goal`` is the
    demo's final position. :meth:`rollout` takes ``goal_velocity`` (..., D) units/s.
    """

    def __init__(self, n_dims: int, n_basis: int, alpha_z: float = 25.0,
                 beta_z: float | None = None, alpha_x: float | None = None,
                 phase: str = "exponential", formulation: str = "hoffmann",
                 feature_scaling: bool = False, batch_shape: Sequence[int] = (),
                 overlap: float = 0.5, exact_end: bool = True) -> None:
        if feature_scaling:
            raise ValueError("feature_scaling: not supported by FinalVelocityDMP")
        if not isinstance(exact_end, bool):
            raise TypeError(f"exact_end: expected a bool, got {exact_end!r}")
        super().__init__(n_dims, n_basis, alpha_z, beta_z, alpha_x, phase, formulation,
                         False, batch_shape, overlap)
        self.exact_end = exact_end

    def _allocate(self, batch_shape: tuple[int, ...]) -> None:
        super()._allocate(batch_shape)
        ref = self.weights
        self.register_buffer("demo_goal_velocity", torch.zeros(*batch_shape, self.n_dims,
                                                               dtype=ref.dtype,
                                                               device=ref.device))

    def config(self) -> dict:
        """Constructor arguments (JSON-serialisable)."""
        cfg = super().config()
        cfg.pop("feature_scaling")
        return {**cfg, "exact_end": self.exact_end}

    def imitate(self, demo, dt: float, method: str = "lstsq", *, goal_velocity=None,
                **kwargs) -> FinalVelocityDMP:
        """Learn from demonstrations that end moving.

        Args:
            demo: (T, D) or (*batch, T, D) positions every ``dt`` seconds.
            dt: sampling step in seconds.
            method, **kwargs: as :meth:`torchmi.DMP.imitate` (``yd``/``ydd`` if given are of the
                original demo).
            goal_velocity: (*batch, D) final velocity; default the demo's (second-order one-sided
                difference at its end).
        """
        ref = self.weights
        y = torch.as_tensor(demo, dtype=ref.dtype, device=ref.device)
        if y.ndim < 2 or y.shape[-2] < 3:
            raise ShapeError(f"demo: expected (T, D) or (*batch, T, D) with T >= 3, got "
                             f"{tuple(y.shape)}")
        t = torch.arange(y.shape[-2], dtype=y.dtype, device=y.device) * dt
        if goal_velocity is None:
            if kwargs.get("yd") is not None:
                gd = torch.as_tensor(kwargs["yd"], dtype=y.dtype)[..., -1, :]
            else:
                gd = (3.0 * y[..., -1, :] - 4.0 * y[..., -2, :] + y[..., -3, :]) / (2.0 * dt)
        else:
            gd = self._as_vec(goal_velocity, "goal_velocity", None).expand(y[..., 0, :].shape)
        if kwargs.get("yd") is not None:
            kwargs["yd"] = torch.as_tensor(kwargs["yd"], dtype=y.dtype) - gd[..., None, :]
        super().imitate(y - gd[..., None, :] * t[:, None], dt, method, **kwargs)
        with torch.no_grad():
            self.demo_goal.copy_(y[..., -1, :])  # the moving frame's goal g - gd tau, back
            self.demo_goal_velocity.copy_(gd)
        return self

    def rollout(self, y0=None, yd0=None, goal=None, tau=None, n_steps: int | None = None,
                dt: float | None = None, goal_velocity=None) -> Trajectory:
        """Exact rollout that passes ``goal`` with ``goal_velocity`` at ``t = tau``.

        Arguments as :meth:`torchmi.DMP.rollout`, plus ``goal_velocity`` (..., D) in units/s
        (default the demo's). After ``tau`` the goal keeps moving with ``goal_velocity``.
        """
        y0 = self._as_vec(y0, "y0", self.demo_y0)
        yd0 = self._as_vec(yd0, "yd0", torch.zeros_like(self.demo_y0))
        goal = self._as_vec(goal, "goal", self.demo_goal)
        gd = self._as_vec(goal_velocity, "goal_velocity", self.demo_goal_velocity)
        tau_t = self._as_tau(tau)
        start_goal = goal - gd * tau_t[..., None]  # g_m(0)
        moving = self._rollout(y0, yd0 - gd, start_goal, tau_t, n_steps, dt)
        y, yd, ydd = moving.y, moving.yd, moving.ydd
        if self.exact_end:
            dy, dyd, dydd = self._terminal_correction(y0, yd0 - gd, start_goal, tau_t,
                                                      moving.t)
            y, yd, ydd = y + dy, yd + dyd, ydd + dydd
        shift = gd[..., None, :] * moving.t[:, None]
        return Trajectory(t=moving.t, y=y + shift, yd=yd + gd[..., None, :], ydd=ydd)

    def _terminal_correction(self, y0, v0, goal, tau, t):
        """Position/velocity/acceleration (..., T, D) of the correction that nulls the
        moving-frame state at ``s = 1`` (module docstring)."""
        k = self.alpha_z * self.beta_z
        forcing = lambda s: _correction(s, k)  # noqa: E731
        unit = torch.ones((), dtype=tau.dtype, device=tau.device)
        # the uncorrected state at s = 1, from the primitive's own response machinery
        coef = self._coefficients(y0, v0, goal, tau)
        end = self._combine(self._grid(unit.expand(tau.shape), 2, 1.0), self.weights, coef,
                            tau)[..., 1, :]
        state = torch.stack([end[..., 0, :] - goal, tau[..., None] * end[..., 1, :]], -1)
        # responses of the two correction functions at s = 1, and on the output grid
        r1 = oversampling(1.0, self.n_basis)
        s1 = torch.arange(r1 + 1, dtype=tau.dtype, device=tau.device) / r1
        _, ge1, gz1, _ = responses(self.alpha_z, self.beta_z, s1, r1, forcing)
        mat = torch.stack([ge1[-1], gz1[-1]])  # (2 [e, z], 2 [c1, c2])
        amp = -torch.linalg.solve(mat, state.transpose(-1, -2)).transpose(-1, -2)  # (..., D, 2)
        dt = float(t[1] - t[0])
        r = oversampling(dt / float(tau.detach().min()), self.n_basis)
        fine = torch.arange(r * (t.numel() - 1) + 1, dtype=tau.dtype, device=tau.device)
        s_fine = fine * (dt / r) / tau[..., None]
        _, ge, gz, u = responses(self.alpha_z, self.beta_z, s_fine, r, forcing)
        amp_t = amp.transpose(-1, -2)  # (..., 2, D)
        de, dz, du = ge @ amp_t, gz @ amp_t, u @ amp_t
        tau_ = tau[..., None, None]
        return de, dz / tau_, (du - k * de - self.alpha_z * dz) / tau_ ** 2


__all__ = ["FinalVelocityDMP"]
