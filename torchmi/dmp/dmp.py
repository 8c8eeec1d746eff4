"""Discrete dynamic movement primitives (Ijspeert et al. 2013; Hoffmann et al. 2009)."""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch

from .._validation import as_tensor, check_finite, check_int, check_positive
from ..errors import ShapeError
from ._primitive import LinearPrimitive
from .basis import GaussianBasis
from .phase import make_phase
from .trajectory import Trajectory

FORMULATIONS = ("ijspeert", "hoffmann")
#: weight of the resting tail's residuals in the closed-form fits (see ``DMP.imitate(rest=)``)
REST_WEIGHT = 10.0


def similarity(u: torch.Tensor, v: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """The rotation-and-scaling ``S`` with ``S u = v``: (..., D), (..., D) -> (..., D, D).

    ``S = (|v| / |u|) R`` with ``R = I - (a + b)(a + b)^T / (1 + a.b) + 2 b a^T`` for the unit
    vectors ``a = u/|u|``, ``b = v/|v|``: the rotation in the plane of ``a`` and ``b`` (a
    reflection when they are opposite). In one dimension ``S = v / u``. Applied to a demonstration
    around its start, ``S`` maps it onto a new start-goal pair without distorting its shape.
    """
    u = check_finite(as_tensor(u, "u"), "u")
    v = check_finite(as_tensor(v, "v", dtype=u.dtype, device=u.device), "v")
    if u.ndim == 0 or v.ndim == 0 or u.shape[-1] != v.shape[-1]:
        raise ShapeError(f"v: expected the same last dimension as u {tuple(u.shape)}, got "
                         f"{tuple(v.shape)}")
    eps = check_positive(eps, "eps")
    if u.shape[-1] == 1:
        return (v / _nonzero(u, eps))[..., None]
    nu = torch.linalg.vector_norm(u, dim=-1, keepdim=True)
    nv = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    a = u / nu.clamp_min(eps)
    b = v / nv.clamp_min(eps)
    ab = a + b
    cos = (a * b).sum(-1)[..., None, None]
    eye = torch.eye(u.shape[-1], dtype=u.dtype, device=u.device)
    rot = (eye - ab[..., :, None] * ab[..., None, :] / (1.0 + cos).clamp_min(eps)
           + 2.0 * b[..., :, None] * a[..., None, :])
    return (nv / nu.clamp_min(eps))[..., None] * rot


def _nonzero(x: torch.Tensor, eps: float) -> torch.Tensor:
    """``x`` with entries of magnitude below ``eps`` moved to ``+-eps`` (sign kept, 0 -> +eps)."""
    sign = torch.where(x < 0, -torch.ones_like(x), torch.ones_like(x))
    return torch.where(x.abs() < eps, sign * eps, x)


class DMP(LinearPrimitive):
    """Discrete dynamic movement primitive as an ``nn.Module``.

    Transformation system (seed eqs. 2.6-2.7, standard signs)
    ``tau dz = alpha_z (beta_z (g - y) - z) + F``, ``tau dy = z``, with the phase ``x`` of
    :class:`ExponentialPhase` (eq. 2.54) or :class:`SchaalPhase` (eq. 2.2), the normalised Gaussian
    basis ``phi(x)`` of :class:`GaussianBasis` and the weights ``w`` (``self.weights``,
    ``(*batch_shape, D, N)``). The forcing term ``F`` depends on the formulation:

    * ``"ijspeert"`` (Ijspeert et al. 2013): ``F = gate(x) (g - y0) * (phi(x) . w)``.
    * ``"hoffmann"`` (Hoffmann et al. 2009): ``F = K gate(x) (phi(x) . w - (g - y0))`` with
      ``K = alpha_z beta_z``; it keeps its shape when ``g ~ y0`` or when the goal moves to the
      other side of the start.

    ``feature_scaling=True`` is the seed's feature scaling (section 5.3.1): the learned part of
    the forcing is mapped by :func:`similarity` from the demonstrated start-goal vector onto the
    new one, so a rollout to any goal is the demonstration rotated and scaled uniformly (exactly,
    for a start at rest) instead of stretched per dimension, which distorts the shape and blows
    up for goals far from the demonstrated one (seed Fig. 5.8-5.9).

    Batch semantics: ``batch_shape=(K,)`` holds K primitives (weights ``(K, D, N)``); they share
    one clock (``tau``, ``dt``) and each has its own demonstrated start and goal
    (``demo_y0``/``demo_goal``, ``(K, D)``). ``imitate`` of a ``(K, T, D)`` demo fills primitive k
    from demo k; a DMP made with ``batch_shape=()`` adopts the batch shape of the first batched
    demo it imitates. ``rollout`` broadcasts ``y0``/``yd0``/``goal`` ``(..., K, D)`` and
    ``tau`` ``(..., K)`` against the batch shape: e.g. goals ``(B, K, D)`` give ``(B, K, T, D)``.

    The demo's duration, sampling step, start, goal and sample count are buffers, so
    ``DMP(**m.config())`` plus ``load_state_dict`` reproduces ``m`` exactly.
    """

    def __init__(self, n_dims: int, n_basis: int, alpha_z: float = 25.0,
                 beta_z: float | None = None, alpha_x: float | None = None,
                 phase: str = "exponential", formulation: str = "ijspeert",
                 feature_scaling: bool = False, batch_shape: Sequence[int] = (),
                 overlap: float = 0.5) -> None:
        check_int(n_basis, "n_basis")
        if formulation not in FORMULATIONS:
            raise ValueError(f"formulation: expected one of {FORMULATIONS}, got {formulation!r}")
        if not isinstance(feature_scaling, bool):
            raise TypeError(f"feature_scaling: expected a bool, got {feature_scaling!r}")
        super().__init__(n_dims, n_basis, alpha_z, beta_z, batch_shape, overlap)
        self.phase = make_phase(phase, alpha_x)
        self.basis = GaussianBasis(n_basis, self.phase, overlap)
        self.formulation = formulation
        self.feature_scaling = feature_scaling

    def config(self) -> dict:
        """Constructor arguments (JSON-serialisable); see :meth:`LinearPrimitive.config`."""
        return {**super().config(), "alpha_x": self.phase.alpha_x, "phase": self.phase.name,
                "formulation": self.formulation, "feature_scaling": self.feature_scaling}

    def _forcing(self, s: torch.Tensor) -> torch.Tensor:
        gate = self.phase.gate(s)[..., None]
        return torch.cat([self.basis(self.phase.value(s)) * gate, gate], dim=-1)

    def _learned_factor(self, y0: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The matrix ``A`` (..., D, D) in front of ``phi . w`` in the forcing term."""
        amp = goal - y0
        eye = torch.eye(self.n_dims, dtype=amp.dtype, device=amp.device)
        demo_amp = self.demo_goal - self.demo_y0
        if self.formulation == "ijspeert":
            if self.feature_scaling:
                return similarity(demo_amp, amp) * demo_amp[..., None, :]
            return amp[..., :, None] * eye
        k = self.alpha_z * self.beta_z
        if self.feature_scaling:
            return k * similarity(demo_amp, amp)
        return k * eye

    def _coefficients(self, y0, yd0, goal, tau):
        a = self._learned_factor(y0, goal)
        if self.formulation == "hoffmann":
            b = -self.alpha_z * self.beta_z * (goal - y0)
        else:
            b = torch.zeros_like(goal - y0)
        return self._stack_coefficients(goal, y0, yd0, tau, a, b)

    def imitate(self, demo, dt: float, method: str = "lstsq", *, yd=None, ydd=None,
                regularization: float | None = None, n_iter: int = 500,
                lr: float = 0.02, rest: float = 0.25) -> DMP:
        """Learn the weights from demonstrations (learning from demonstration, seed section 2.2.1).

        Args:
            demo: (T, D) or (*batch_shape, T, D) positions sampled every ``dt`` seconds from
                rest or not; its first/last samples become the start ``y0`` and goal ``g``, and
                ``tau = (T - 1) dt``.
            dt: sampling step in seconds (> 0).
            method: ``"lstsq"`` (global least squares on the forcing target of eq. 2.8),
                ``"lwr"`` (locally weighted regression, eqs. 2.9-2.10), ``"ridge"`` (least
                squares with ``regularization`` times the mean diagonal of ``X^T X``, default
                1e-6) or ``"gradient"`` (Adam on the rollout's squared error, ``n_iter`` steps of
                size ``lr`` in units of each weight's scale; its :class:`FitHistory` is left in
                ``self.history``).
            yd, ydd: optional velocities/accelerations of the demo (same shape); central
                differences otherwise.
            rest: the closed-form fits also see a tail of ``rest * tau`` after the demo's end
                where the learned term ``phi . w`` is held at its final value (in a dimension
                that ends at rest, ``tau |yd(T)|`` below 1 % of its range: forcing 0, the goal
                held at rest), residuals weighted by
                ``REST_WEIGHT``. The last kernels are barely excited by the decayed gate and
                their weights are otherwise ill-determined; pinning the extrapolated forcing
                lets the primitive settle on its goal (rest-to-rest demo, 50 kernels: goal
                error at ``1.5 tau`` 3e-5 per unit of ``g - y0`` instead of 7e-3; reproduction
                unchanged).
                ``rest=0`` fits the demo alone.

        Returns ``self``. All demos are fitted in one batched solve (no loop over demos or
        basis functions). With ``"ijspeert"`` a dimension whose goal equals its start cannot be
        scaled; its amplitude is regularised to 1e-6 of the demo's range and a warning is issued.
        """
        y, yd, ydd, dt = self._check_demo(demo, dt, method, yd, ydd, periodic=False)
        self._check_fit_options(regularization, n_iter, lr)
        rest = check_positive(rest, "rest", allow_zero=True)
        n_t = y.shape[-2]
        tau = (n_t - 1) * dt
        y0, goal = y[..., 0, :], y[..., -1, :]
        with torch.no_grad():
            self._store_demo(y0, goal, tau, dt, n_t)
            n_rest = int(round(rest * (n_t - 1)))
            s = torch.arange(n_t + n_rest, dtype=y.dtype, device=y.device) / (n_t - 1)
            x, gate = self.phase.value(s), self.phase.gate(s)
            # forcing target, eq. 2.8 (z = tau * yd)
            f_target = tau ** 2 * ydd - self.alpha_z * (self.beta_z * (goal[..., None, :] - y)
                                                        - tau * yd)
            # tail: the learned term held at its final value (F ~ gate there), or F = 0 (the
            # goal held at rest) where the demo ends at rest, whose numerically differentiated
            # end value is noise amplified by 1 / gate
            span = y.amax(-2, keepdim=True) - y.amin(-2, keepdim=True)
            moving = (tau * yd[..., -1:, :]).abs() > 1e-2 * span
            ratio = (gate[n_t:] / gate[n_t - 1])[:, None]
            f_target = torch.cat([f_target, torch.where(moving, f_target[..., -1:, :], 0.0)
                                  * ratio], dim=-2)
            amp = goal - y0
            if self.formulation == "ijspeert":
                eps = 1e-6 * span[..., 0, :].clamp_min(1.0)
                if bool((amp.abs() < eps).any()):
                    warnings.warn("imitate: goal == start in some dimension; the 'ijspeert' "
                                  "forcing term scales with (g - y0), so its amplitude was "
                                  "regularised (use formulation='hoffmann' for such demos)",
                                  RuntimeWarning, stacklevel=2)
                scale = torch.where(amp.abs() < eps, torch.where(amp < 0, -eps, eps), amp)
                rhs = f_target
            else:
                k = self.alpha_z * self.beta_z
                scale = torch.full_like(amp, k)
                rhs = f_target + k * gate[:, None] * amp[..., None, :]
            row_weight = torch.ones_like(s)
            row_weight[n_t:] = REST_WEIGHT
        self._fit(method, self.basis(x) * gate[:, None], self.basis.unnormalised(x), gate, rhs,
                  scale, regularization, row_weight, y, yd[..., 0, :], n_iter, lr)
        return self

    def rollout(self, y0=None, yd0=None, goal=None, tau=None, n_steps: int | None = None,
                dt: float | None = None, coupling=None) -> Trajectory:
        """Integrate the primitive exactly (no time stepping; see :mod:`torchmi.dmp._response`).

        Args:
            y0: (..., D) start; default the demo's start ``demo_y0``.
            yd0: (..., D) initial velocity in units/s; default 0.
            goal: (..., D) goal; default the demo's goal ``demo_goal``.
            tau: duration in seconds, a number or (...,) tensor; default the demo's.
            n_steps: number of samples, ``t_k = k dt``; default ``round(max(tau) / dt) + 1``.
            dt: sampling step in seconds; default the demo's.
            coupling: optional coupling term ``C(t, y, yd) -> (..., D)``, an acceleration added
                to the transformation system (e.g. :class:`torchmi.ObstacleAvoidance`); the
                rollout is then integrated numerically (:func:`torchmi.dmp.coupling.integrate`).

        All of ``y0``, ``yd0``, ``goal``, ``tau`` broadcast against each other and against
        ``batch_shape``; the result is a :class:`Trajectory` with ``y``, ``yd``, ``ydd`` of shape
        ``(*broadcast, T, D)``, differentiable w.r.t. the weights, ``y0``, ``yd0``, ``goal`` and
        ``tau``.
        """
        if coupling is not None:
            from .coupling import coupled_rollout
            return coupled_rollout(self, y0, yd0, goal, tau, n_steps, dt, coupling)
        return self._rollout(y0, yd0, goal, tau, n_steps, dt)


__all__ = ["DMP", "similarity"]
