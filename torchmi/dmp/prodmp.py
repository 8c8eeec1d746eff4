"""Probabilistic dynamic movement primitives (ProDMP; Li, Celik, Neumann et al. 2023).

The DMP ``tau^2 ydd = alpha_z (beta_z (g - y) - tau yd) + F``, ``F(s) = alpha_z beta_z gate(s)
phi(x(s)) . w`` is linear, so its solution is linear in ``theta = [w_1..w_N, g]`` per dimension
plus the response to the initial state. In normalised time ``s = t / tau`` with ``e = y - g``,
``z = tau yd`` and the closed-form transition ``Phi(s) = exp(M s)`` of
:func:`torchmi.dmp._response.transition`, a movement that starts at ``(s0, y_r, yd_r)`` is

    y(s)  = [G_e(s) - Phi_ee(d) G_e(s0) - Phi_ez(d) G_z(s0)] w + (1 - Phi_ee(d)) g
            + Phi_ee(d) y_r + Phi_ez(d) tau yd_r,                        d = s - s0,

with ``G_e``, ``G_z`` the responses of ``e`` and ``z`` to each forcing function from rest at
``s = 0`` (the same Simpson quadrature as :class:`torchmi.DMP`'s exact rollout). ``s0 = 0`` is
the ordinary start; any other ``s0`` replans from the current state with the same weights, and
position and velocity stay continuous there. The weights get a ProMP-style Gaussian
(:class:`torchmi.dmp.promp.WeightDistribution`): mean, covariance, samples and conditioning of
whole trajectory distributions are matrix products with the rows above.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from .._validation import as_tensor, check_finite, check_int, check_positive
from ..errors import ShapeError
from ._response import QUAD_FRACTION, oversampling, responses, transition
from .basis import GaussianBasis
from .phase import ExponentialPhase
from .promp import WeightDistribution


class ProDMP(WeightDistribution):
    """ProDMP as an ``nn.Module`` (module docstring for the equations).

    Args:
        n_dims: dimensions D.
        n_basis: forcing basis functions N per dimension (``n_params = N + 1`` with the goal).
        alpha_z, beta_z: gains (``beta_z`` defaults to ``alpha_z / 4``, critically damped).
        alpha_x: exponential phase rate (default: 1 % gate left at ``s = 1``).
        overlap: basis overlap as :class:`torchmi.dmp.GaussianBasis`.
        batch_shape: leading batch of weight distributions.

    ``imitate(demos (M, T, D), dt)`` fits each demo's ``theta`` by ridge regression on the
    positions themselves (they are linear in ``theta``), then the Gaussian over them (or EM).
    ``mean``/``cov``/``std``/``sample``/``condition`` take the start state as keywords
    ``y0=`` (..., D) (default the demos' mean start), ``yd0=`` (..., D) (default 0) and the
    replanning time ``t0=`` seconds (default 0); ``rollout(theta, t, tau, y0=, yd0=, t0=)`` maps
    given weights (..., D (N + 1)) to movements (a :class:`torchmi.Trajectory`).
    """

    def __init__(self, n_dims: int, n_basis: int = 10, alpha_z: float = 25.0,
                 beta_z: float | None = None, alpha_x: float | None = None,
                 overlap: float = 0.5, batch_shape: Sequence[int] = ()) -> None:
        self.n_basis = check_int(n_basis, "n_basis")
        self.n_params = self.n_basis + 1
        self.alpha_z = check_positive(alpha_z, "alpha_z")
        self.beta_z = self.alpha_z / 4.0 if beta_z is None else check_positive(beta_z, "beta_z")
        self.phase = ExponentialPhase(alpha_x)
        self.overlap = float(overlap)
        self.basis = GaussianBasis(self.n_basis, self.phase, overlap)
        super().__init__(n_dims, batch_shape)

    def _allocate(self, batch_shape, like=None) -> None:
        super()._allocate(batch_shape, like)
        self.register_buffer("demo_y0", torch.zeros(self.n_dims, dtype=self.weight_mean.dtype,
                                                    device=self.weight_mean.device))

    def config(self) -> dict:
        """JSON-serialisable constructor arguments."""
        return {**super().config(), "n_basis": self.n_basis, "alpha_z": self.alpha_z,
                "beta_z": self.beta_z, "alpha_x": self.phase.alpha_x, "overlap": self.overlap}

    # ------------------------------------------------------------- basis responses
    def _forcing(self, s: torch.Tensor) -> torch.Tensor:
        """Forcing functions ``alpha_z beta_z gate(s) phi(x(s))``: (...) -> (..., N)."""
        k = self.alpha_z * self.beta_z
        return k * self.basis(self.phase.value(s)) * self.phase.gate(s)[..., None]

    def _responses(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``G_e``, ``G_z`` (..., N): responses to each forcing function from rest at 0, and the
        forcing functions ``u`` (..., N), at normalised times ``s`` (...) >= 0.

        A uniform grid ``s_k = k ds`` goes through :func:`torchmi.dmp._response.responses` (FFT
        convolution); other times by composite Simpson quadrature of
        ``int_0^s Phi(s - r) [0, 1]^T u(r) dr`` on a grid of the same fineness.
        """
        flat = s.reshape(-1)
        if flat.numel() >= 2 and _uniform_from_zero(flat):
            ds = float(flat[1])
            r = oversampling(ds, self.n_basis)
            fine = torch.arange(r * (flat.numel() - 1) + 1, dtype=s.dtype,
                                device=s.device) * (ds / r)
            _, ge, gz, u = responses(self.alpha_z, self.beta_z, fine, r, self._forcing)
            return ge.reshape(*s.shape, -1), gz.reshape(*s.shape, -1), u.reshape(*s.shape, -1)
        step = QUAD_FRACTION / self.n_basis
        m = 2 * max(1, math.ceil(float(s.detach().max()) / (2.0 * step))) + 1
        frac = torch.linspace(0.0, 1.0, m, dtype=s.dtype, device=s.device)
        r = s[..., None] * frac  # (..., M) quadrature nodes in [0, s]
        simpson = torch.full((m,), 2.0, dtype=s.dtype, device=s.device)
        simpson[1::2] = 4.0
        simpson[0] = simpson[-1] = 1.0
        kern = transition(self.alpha_z, self.beta_z, s[..., None] - r)[..., :, 1]  # (..., M, 2)
        weight = simpson * (s[..., None] / (3.0 * (m - 1)))  # (..., M)
        u = self._forcing(r)  # (..., M, N)
        ge = torch.einsum("...m,...m,...mn->...n", weight, kern[..., 0], u)
        gz = torch.einsum("...m,...m,...mn->...n", weight, kern[..., 1], u)
        return ge, gz, self._forcing(s)

    def features(self, t, tau, derivative=0, *, y0=None, yd0=None, t0: float = 0.0):
        """Rows (..., T, N + 1) and offsets (..., T, D) of position (0), velocity (1) or
        acceleration (2) at times ``t`` seconds, for a movement through ``(t0, y0, yd0)``."""
        if derivative not in (0, 1, 2):
            raise ValueError(f"derivative: expected 0, 1 or 2, got {derivative!r}")
        return self.all_features(t, tau, y0=y0, yd0=yd0, t0=t0)[derivative]

    def all_features(self, t, tau, *, y0=None, yd0=None, t0: float = 0.0):
        """``[(rows, offset)]`` of positions, velocities and accelerations from one set of
        basis responses (see :meth:`features`)."""
        ref = self.weight_mean
        y0 = self.demo_y0 if y0 is None else _vec(y0, "y0", self.n_dims, ref)
        yd0 = torch.zeros_like(y0) if yd0 is None else _vec(yd0, "yd0", self.n_dims, ref)
        t0 = check_positive(t0, "t0", allow_zero=True)
        s = t / tau
        s0 = torch.full((), t0, dtype=ref.dtype, device=ref.device) / tau
        ge, gz, u = self._responses(s.clamp_min(0.0))
        if t0 > 0:
            ge0, gz0, _ = self._responses(s0.reshape(1))
            ge0, gz0 = ge0[0], gz0[0]
        else:
            ge0 = gz0 = torch.zeros(self.n_basis, dtype=ref.dtype, device=ref.device)
        phi = transition(self.alpha_z, self.beta_z, s - s0)  # (..., T, 2, 2)
        # e = y - g and z = tau yd, each as rows over [w, g] plus the state's response
        e_w = ge - phi[..., 0, 0, None] * ge0 - phi[..., 0, 1, None] * gz0
        z_w = gz - phi[..., 1, 0, None] * ge0 - phi[..., 1, 1, None] * gz0
        e_rows = torch.cat([e_w, -phi[..., 0, 0, None]], -1)
        z_rows = torch.cat([z_w, -phi[..., 1, 0, None]], -1)
        z0 = tau * yd0
        e_off = phi[..., 0, 0, None] * y0[..., None, :] + phi[..., 0, 1, None] * z0[..., None, :]
        z_off = phi[..., 1, 0, None] * y0[..., None, :] + phi[..., 1, 1, None] * z0[..., None, :]
        goal = torch.zeros_like(e_rows)
        goal[..., -1] = 1.0
        f_rows = torch.cat([u, torch.zeros_like(u[..., :1])], -1)
        az, k = self.alpha_z, self.alpha_z * self.beta_z
        return [(e_rows + goal, e_off), (z_rows / tau, z_off / tau),
                ((f_rows - k * e_rows - az * z_rows) / tau ** 2,
                 (-k * e_off - az * z_off) / tau ** 2)]

    # ------------------------------------------------------------------------- fitting
    def imitate(self, demos, dt: float, method: str = "ridge", *,
                regularization: float | None = None, n_iter: int = 100, tol: float = 1e-8,
                min_noise: float = 1e-12, yd0=None) -> ProDMP:
        """Fit the weight distribution to demonstrations (same arguments as
        :meth:`torchmi.ProMP.imitate`). Each demo's start ``y0`` and start velocity ``yd0``
        (M, D) (units/s; default a second-order one-sided difference) enter its offset, so
        ``theta`` describes the shape and goal only; ``demo_y0`` becomes the demos' mean start."""
        self._fit_demos(demos, dt, method, regularization, n_iter, tol, min_noise,
                        start_from_demo=True, yd0=yd0)
        return self

    def _demo_features(self, t_m, tau, start):
        self.demo_y0.copy_(start["y0"].mean(0))
        return super()._demo_features(t_m, tau, start)


def _uniform_from_zero(s: torch.Tensor) -> bool:
    """``s_k = k ds`` up to the round-off of computing it (a few eps of ``max s``)."""
    if float(s[0]) != 0.0:
        return False
    diff = s[1:] - s[:-1]
    tol = 8.0 * torch.finfo(s.dtype).eps * float(s.abs().max())
    return bool(float(diff[0]) > 0 and (diff - diff[0]).abs().max() <= tol)


def _vec(value, name: str, n_dims: int, ref: torch.Tensor) -> torch.Tensor:
    v = as_tensor(value, name, dtype=ref.dtype, device=ref.device)
    check_finite(v, name)
    if v.ndim == 0 or v.shape[-1] != n_dims:
        raise ShapeError(f"{name}: expected (..., {n_dims}), got {tuple(v.shape)}")
    return v


__all__ = ["ProDMP"]
