"""Rhythmic (limit-cycle) dynamic movement primitive (Ijspeert et al. 2013, section 2.1.2)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ._primitive import LinearPrimitive
from .basis import VonMisesBasis
from .trajectory import Trajectory


class RhythmicDMP(LinearPrimitive):
    """Limit-cycle primitive: ``tau dz = alpha_z (beta_z (g - y) - z) + F``, ``tau dy = z``.

    The phase is the angle ``theta = 2 pi t / tau`` (``tau``: the period in seconds), the basis
    :class:`VonMisesBasis` and ``F = r * (phi(theta) . w)`` with the amplitude ``r`` (per
    dimension, 1 = the demonstrated amplitude). ``g`` is the anchor (centre) of the oscillation.
    Amplitude modulation: ``rollout(amplitude=...)``; frequency modulation: ``rollout(tau=...)``;
    a new ``goal`` shifts the anchor. The periodic forcing makes the imitated period the
    system's limit cycle, reached from any start.

    Batch semantics and saved state as for :class:`DMP`; ``demo_yd0`` (the demo's initial
    velocity) is a further buffer, from which a rollout's default start is put on the cycle.
    """

    def __init__(self, n_dims: int, n_basis: int, alpha_z: float = 25.0,
                 beta_z: float | None = None, batch_shape: Sequence[int] = (),
                 overlap: float = 0.5) -> None:
        super().__init__(n_dims, n_basis, alpha_z, beta_z, batch_shape, overlap)
        self.basis = VonMisesBasis(n_basis, overlap)

    def _allocate(self, batch_shape: tuple[int, ...]) -> None:
        super()._allocate(batch_shape)
        self.register_buffer("demo_yd0", torch.zeros_like(self.demo_y0))

    def _forcing(self, s: torch.Tensor) -> torch.Tensor:
        psi = self.basis(2.0 * math.pi * s)
        return torch.cat([psi, torch.ones_like(psi[..., :1])], dim=-1)

    def _coefficients(self, y0, yd0, goal, tau, amplitude=None):
        amp = torch.ones_like(goal) if amplitude is None else amplitude
        eye = torch.eye(self.n_dims, dtype=amp.dtype, device=amp.device)
        b = torch.zeros_like(goal - y0)
        return self._stack_coefficients(goal, y0, yd0, tau, amp[..., :, None] * eye, b)

    def imitate(self, demo, dt: float, method: str = "lstsq", *, yd=None, ydd=None,
                regularization: float | None = None, n_iter: int = 500,
                lr: float = 0.02) -> RhythmicDMP:
        """Learn one period of a periodic demonstration.

        Args:
            demo: (T, D) or (*batch_shape, T, D), exactly one period sampled at ``t_k = k dt``,
                ``k = 0..T-1`` (the sample at ``t = T dt`` would repeat the first): the period is
                ``tau = T dt`` and the anchor ``g`` is the demo's mean.
            dt, method, yd, ydd, regularization, n_iter, lr: as in :meth:`DMP.imitate`; the
                derivatives default to wrapped (periodic) central differences.

        Returns ``self``; the forcing target is eq. 2.8 over the period.
        """
        y, yd, ydd, dt = self._check_demo(demo, dt, method, yd, ydd, periodic=True)
        self._check_fit_options(regularization, n_iter, lr)
        n_t = y.shape[-2]
        tau = n_t * dt
        goal = y.mean(-2)
        with torch.no_grad():
            self._store_demo(y[..., 0, :], goal, tau, dt, n_t)
            self.demo_yd0.copy_(yd[..., 0, :])
            theta = 2.0 * math.pi * torch.arange(n_t, dtype=y.dtype, device=y.device) / n_t
            f_target = tau ** 2 * ydd - self.alpha_z * (self.beta_z * (goal[..., None, :] - y)
                                                        - tau * yd)
        self._fit(method, self.basis(theta), self.basis.unnormalised(theta),
                  torch.ones_like(theta), f_target, torch.ones_like(goal), regularization, None,
                  y, yd[..., 0, :], n_iter, lr)
        return self

    def rollout(self, y0=None, yd0=None, goal=None, tau=None, n_steps: int | None = None,
                dt: float | None = None, amplitude=None) -> Trajectory:
        """Run the oscillator (exact integration, see :mod:`torchmi.dmp._response`).

        Args:
            y0, yd0: (..., D) start and initial velocity; default the demo's, mapped onto the
                modulated cycle (``g + r (y0_demo - g_demo)`` and ``r yd0_demo tau_demo / tau``),
                so the default rollout starts on the cycle.
            goal: (..., D) anchor; default the demo's mean.
            tau: period in seconds, number or (...,); default the demo's.
            n_steps, dt: samples and step; default one period (plus its end) at the demo's ``dt``.
            amplitude: (..., D) amplitude factor ``r``; default 1.

        Returns a :class:`Trajectory` ``(*broadcast, T, D)``, differentiable like
        :meth:`DMP.rollout`.
        """
        amp = self._as_vec(amplitude, "amplitude", torch.ones_like(self.demo_goal))
        goal = self._as_vec(goal, "goal", self.demo_goal)
        tau = self._as_tau(tau)
        if y0 is None:
            y0 = goal + amp * (self.demo_y0 - self.demo_goal)
        if yd0 is None:
            yd0 = amp * self.demo_yd0 * (self.tau / tau)[..., None]
        return self._rollout(y0, yd0, goal, tau, n_steps, dt, amplitude=amp)
