"""Cartesian DMP: position plus unit-quaternion orientation (Ude et al. 2014).

Position: a 3-D :class:`torchmi.DMP` (closed-form rollout; stepped only for coupling or goal
switching). Orientation, with ``eta = tau omega`` (``omega`` the angular velocity, rad/s):

    tau d(eta)/dt = alpha_z (beta_z 2 log(g_q * conj(q)) - eta) + f(x),
    tau dq/dt     = 1/2 eta * q,
    f(x)          = gate(x) phi(x) . w_q                                     (Ude et al. 2014)

``2 log(g_q * conj(q))`` is the rotation vector from ``q`` to the goal orientation (the quaternion
logarithm error); the forcing is not scaled by the start-goal rotation, so the orientation part is
defined for any goal and converges to it once the gate has decayed. The rollout integrates the
orientation with a 4th-order geometric Runge-Kutta scheme (Munthe-Kaas): each step moves ``q``
by ``q <- exp(sigma / 2) * q``, so ``q`` never leaves the unit sphere (renormalised each step
against round-off).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from math import ceil as math_ceil

import torch
from torch import nn

from .._validation import as_tensor, check_finite, check_int, check_positive
from ..errors import ShapeError
from . import quaternion as quat
from .coupling import Coupling, integrate, rk4, substeps
from .dmp import DMP, REST_WEIGHT


@dataclass(frozen=True)
class PoseTrajectory:
    """A sampled Cartesian movement.

    Attributes:
        t: (T,) sample times in seconds.
        y, yd, ydd: (..., T, 3) positions, velocities, accelerations.
        q: (..., T, 4) unit quaternions ``(w, x, y, z)``.
        omega, omegad: (..., T, 3) angular velocities (rad/s) and accelerations.
    """

    t: torch.Tensor
    y: torch.Tensor
    yd: torch.Tensor
    ydd: torch.Tensor
    q: torch.Tensor
    omega: torch.Tensor
    omegad: torch.Tensor

    @property
    def pose(self) -> torch.Tensor:
        """(..., T, 7) positions and quaternions, ``[x, y, z, qw, qx, qy, qz]``."""
        return torch.cat([self.y, self.q], dim=-1)


def _split_pose(value, name: str, ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A pose (..., 7) or a pair ``(position (..., 3), quaternion (..., 4))``."""
    if isinstance(value, tuple) and len(value) == 2:
        pos = as_tensor(value[0], f"{name}[0]", dtype=ref.dtype, device=ref.device)
        q = value[1]
    else:
        v = as_tensor(value, name, dtype=ref.dtype, device=ref.device)
        if v.ndim == 0 or v.shape[-1] != 7:
            raise ShapeError(f"{name}: expected poses (..., 7) = [x, y, z, qw, qx, qy, qz] or a "
                             f"pair (positions (..., 3), quaternions (..., 4)), got shape "
                             f"{tuple(v.shape)}")
        pos, q = v[..., :3], v[..., 3:]
    check_finite(pos, name)
    if pos.ndim == 0 or pos.shape[-1] != 3:
        raise ShapeError(f"{name}: expected positions (..., 3), got shape {tuple(pos.shape)}")
    return pos, quat.check_unit(q, f"{name} (quaternion part)", dtype=ref.dtype,
                                device=ref.device)


class CartesianDMP(nn.Module):
    """Discrete DMP in task space: 3-D position and unit-quaternion orientation.

    Args:
        n_basis: basis functions per dimension (position and orientation alike).
        alpha_z, beta_z, alpha_x, phase, overlap: as :class:`torchmi.DMP` (shared by both parts).
        batch_shape: leading batch of primitives, e.g. ``(K,)`` for a mixture's K primitives.

    Parameters: ``position.weights`` (*batch, 3, N) (a 3-D :class:`torchmi.DMP` with the
    ``"hoffmann"`` forcing, which is defined for any start-goal pair), ``weights`` (*batch, 3, N)
    of the orientation forcing. Buffers ``demo_q0`` / ``demo_qgoal`` (*batch, 4).
    """

    def __init__(self, n_basis: int = 50, alpha_z: float = 25.0, beta_z: float | None = None,
                 alpha_x: float | None = None, phase: str = "exponential",
                 batch_shape: Sequence[int] = (), overlap: float = 0.5) -> None:
        super().__init__()
        self.position = DMP(3, n_basis, alpha_z, beta_z, alpha_x, phase=phase,
                            formulation="hoffmann", batch_shape=batch_shape, overlap=overlap)
        self.n_basis = self.position.n_basis
        self.alpha_z, self.beta_z = self.position.alpha_z, self.position.beta_z
        self._allocate(self.position.batch_shape)

    def _allocate(self, batch_shape: tuple[int, ...]) -> None:
        ref = self.position.weights
        kw = {"dtype": ref.dtype, "device": ref.device}
        self.batch_shape = tuple(batch_shape)
        self.weights = nn.Parameter(torch.zeros(*batch_shape, 3, self.n_basis, **kw))
        unit = torch.zeros(*batch_shape, 4, **kw)
        unit[..., 0] = 1.0
        self.register_buffer("demo_q0", unit.clone())
        self.register_buffer("demo_qgoal", unit.clone())

    def config(self) -> dict:
        """JSON-serialisable constructor arguments."""
        p = self.position.config()
        return {"n_basis": self.n_basis, "alpha_z": self.alpha_z, "beta_z": self.beta_z,
                "alpha_x": p["alpha_x"], "phase": p["phase"],
                "batch_shape": list(self.batch_shape), "overlap": p["overlap"]}

    @property
    def tau(self) -> torch.Tensor:
        """Demonstrated duration in seconds (a scalar tensor)."""
        return self.position.tau

    @property
    def dt(self) -> torch.Tensor:
        """Demonstrated sampling step in seconds."""
        return self.position.dt

    # --------------------------------------------------------------------------- imitation
    def imitate(self, demo, dt: float, *, regularization: float | None = None,
                rest: float = 0.25) -> CartesianDMP:
        """Learn position and orientation forcing from pose demonstrations.

        Args:
            demo: (T, 7) or (*batch, T, 7) poses ``[x, y, z, qw, qx, qy, qz]`` sampled every
                ``dt`` seconds, or a pair ``(positions (*batch, T, 3), quaternions (*batch, T,
                4))``. Quaternions must be unit (within 1e-6); sign flips between samples are
                allowed (``q`` and ``-q`` are one rotation).
            dt: sampling step in seconds.
            regularization: ridge factor (relative to the mean diagonal of ``X^T X``); default
                plain least squares.
            rest: as :meth:`torchmi.DMP.imitate`: a resting tail of ``rest * tau`` pins the
                last kernels' weights.

        The orientation target is ``f = tau^2 domega/dt - alpha_z (beta_z 2 log(g q^*) -
        tau omega)`` with ``omega_k = 2 log(q_{k+1} q_{k-1}^*) / (2 dt)`` (central differences on
        the sphere), solved by least squares in one batched solve. Returns ``self``.
        """
        ref = self.weights
        pos, q = _split_pose(demo, "demo", ref)
        if pos.ndim < 2 or pos.shape[-2] < 3:
            raise ShapeError(f"demo: expected (T, 7) or (*batch, T, 7) with T >= 3, got "
                             f"positions of shape {tuple(pos.shape)}")
        dt = check_positive(dt, "dt")
        method = "lstsq" if regularization is None else "ridge"
        self.position.imitate(pos, dt, method=method, regularization=regularization, rest=rest)
        if tuple(pos.shape[:-2]) != self.batch_shape:
            self._allocate(tuple(pos.shape[:-2]))
        with torch.no_grad():
            n_t = q.shape[-2]
            tau = (n_t - 1) * dt
            # central differences on the sphere: omega = 2 log(q_{k+1} q_{k-1}^*) / (2 dt)
            pad = torch.cat([q[..., :1, :], q, q[..., -1:, :]], dim=-2)
            steps = torch.full((n_t,), 2.0 * dt, dtype=q.dtype, device=q.device)
            steps[0] = steps[-1] = dt
            omega = quat.rotation_error(pad[..., 2:, :], pad[..., :-2, :]) / steps[:, None]
            omegad = torch.gradient(omega, spacing=dt, dim=-2, edge_order=2)[0]
            goal = q[..., -1, :]
            err = quat.rotation_error(goal[..., None, :], q)
            target = tau ** 2 * omegad - self.alpha_z * (self.beta_z * err - tau * omega)
            n_rest = int(round(rest * (n_t - 1)))
            s = torch.arange(n_t + n_rest, dtype=q.dtype, device=q.device) / (n_t - 1)
            design = self.position._forcing(s)[..., :-1]  # gate * phi, (T + rest, N)
            target = torch.cat([target, torch.zeros_like(target[..., :1, :]).expand(
                *target.shape[:-2], n_rest, 3)], dim=-2)
            row = torch.ones_like(s)
            row[n_t:] = REST_WEIGHT
            w = self.position._solve(design, design, torch.ones_like(s), target,
                                     torch.ones_like(goal[..., :3]), method, regularization,
                                     row)
            self.weights.copy_(w)
            self.demo_q0.copy_(q[..., 0, :])
            self.demo_qgoal.copy_(goal)
        return self

    # ----------------------------------------------------------------------------- rollout
    def rollout(self, y0=None, goal=None, tau=None, n_steps: int | None = None,
                dt: float | None = None, *, yd0=None, omega0=None, new_goal=None,
                switch_time: float | None = None, coupling: Coupling | None = None
                ) -> PoseTrajectory:
        """Roll out poses from a start pose to a goal pose.

        Args:
            y0: (..., 7) start pose ``[x, y, z, qw, qx, qy, qz]`` (or a pair position,
                quaternion); default the demo's.
            goal: (..., 7) goal pose; default the demo's. Batched goals broadcast against
                ``batch_shape`` and ``y0``.
            tau: duration in seconds, a number or (...,) tensor; default the demo's.
            n_steps, dt: output samples ``t_k = k dt``; defaults as :meth:`torchmi.DMP.rollout`.
            yd0, omega0: (..., 3) initial linear (m/s) and angular (rad/s) velocity; default 0.
            new_goal, switch_time: goal switching: the goal pose jumps to ``new_goal`` (..., 7)
                at ``switch_time`` seconds; the movement stays continuous and converges to it.
            coupling: additive acceleration ``C(t, y, yd)`` of the *position* (see
                :mod:`torchmi.dmp.coupling`).

        Returns a :class:`PoseTrajectory` ``(..., T, ·)``; quaternions unit to round-off.
        Differentiable w.r.t. both weight sets, start, goal and ``tau``.
        """
        ref = self.weights
        p_dmp = self.position
        if y0 is None:
            p0, q0 = p_dmp.demo_y0, self.demo_q0
        else:
            p0, q0 = _split_pose(y0, "y0", ref)
        if goal is None:
            pg, qg = p_dmp.demo_goal, self.demo_qgoal
        else:
            pg, qg = _split_pose(goal, "goal", ref)
        tau = p_dmp._as_tau(tau)
        dt = float(p_dmp.dt) if dt is None else check_positive(dt, "dt")
        if n_steps is None:
            n_steps = int(round(float(tau.detach().max()) / dt)) + 1
        n_steps = check_int(n_steps, "n_steps", minimum=2)
        yd0 = torch.zeros_like(p0) if yd0 is None else p_dmp._as_vec(yd0, "yd0", None)
        omega0 = torch.zeros_like(p0) if omega0 is None else p_dmp._as_vec(omega0, "omega0",
                                                                           None)
        pg2 = qg2 = None
        if new_goal is not None:
            if switch_time is None:
                raise ValueError("switch_time: required (seconds) when new_goal is given")
            switch_time = check_positive(switch_time, "switch_time", allow_zero=True)
            pg2, qg2 = _split_pose(new_goal, "new_goal", ref)
        if coupling is None and new_goal is None:
            lin = p_dmp.rollout(y0=p0, yd0=yd0, goal=pg, tau=tau, n_steps=n_steps, dt=dt)
        else:
            lin = integrate(p_dmp, *torch.broadcast_tensors(p0, yd0, pg), tau, n_steps, dt,
                            coupling=coupling, new_goal=pg2, switch_time=switch_time)
        q, omega, omegad = self._orientation(q0, omega0, qg, tau, n_steps, dt, qg2, switch_time)
        shape = torch.broadcast_shapes(lin.y.shape[:-1], q.shape[:-1])
        return PoseTrajectory(t=lin.t, y=lin.y.expand(*shape, 3), yd=lin.yd.expand(*shape, 3),
                              ydd=lin.ydd.expand(*shape, 3), q=q.expand(*shape, 4),
                              omega=omega.expand(*shape, 3), omegad=omegad.expand(*shape, 3))

    def forward(self, *args, **kwargs) -> PoseTrajectory:
        """Calling the module runs :meth:`rollout`."""
        return self.rollout(*args, **kwargs)

    def _orientation(self, q0: torch.Tensor, omega0: torch.Tensor, qg: torch.Tensor,
                     tau: torch.Tensor, n_steps: int, dt: float, qg2: torch.Tensor | None,
                     switch_time: float | None
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """RK4 of the orientation system in the goal's chart ``xi = 2 log(g * conj(q))``.

        With ``E = g q^* = exp(xi / 2)``, ``dE/dt = -1/2 E omega``, so ``xi`` obeys
        ``dxi/dt = -J_r^-1(xi) omega`` with the inverse right Jacobian of SO(3)
        ``J_r^-1(xi) = I + [xi]x / 2 + (1 / theta^2 - (1 + cos theta) / (2 theta sin theta))
        [xi]x^2`` (``theta = |xi| < 2 pi``). The state ``(xi, eta)`` lives in R^6, so the
        classical RK4 applies unchanged; ``q = exp(-xi / 2) * g`` is unit by construction.
        A goal switch re-charts ``xi`` at the switch (the orientation itself is continuous).
        """
        az, bz = self.alpha_z, self.beta_z
        r = substeps(dt, tau, self.n_basis, self.alpha_z)
        h = dt / r
        n_half = 2 * r * (n_steps - 1) + 1
        t_fine = torch.arange(n_half, dtype=q0.dtype, device=q0.device) * (0.5 * h)
        design = self.position._forcing(t_fine / tau[..., None])[..., :-1]
        force = design @ self.weights.transpose(-1, -2)  # (..., M, 3)
        tau_ = tau[..., None]
        shape = torch.broadcast_shapes(q0.shape[:-1], omega0.shape[:-1], qg.shape[:-1],
                                       force.shape[:-2], tau.shape)

        def deriv(j: int, state: tuple[torch.Tensor, torch.Tensor]):
            xi, eta = state
            omega = eta / tau_
            theta2 = (xi * xi).sum(-1, keepdim=True)
            theta = theta2.sqrt()
            small = theta < 1e-4
            safe = torch.where(small, torch.ones_like(theta), theta)
            coef = torch.where(small, 1.0 / 12.0 + theta2 / 720.0,
                               1.0 / safe ** 2 - (1.0 + torch.cos(safe))
                               / (2.0 * safe * torch.sin(safe)))
            c1 = torch.linalg.cross(xi, omega, dim=-1)
            dxi = -(omega + 0.5 * c1 + coef * torch.linalg.cross(xi, c1, dim=-1))
            return dxi, (az * (bz * xi - eta) + force[..., j, :]) / tau_

        def run(q_start, eta_start, goal, j0: int, steps: int):
            xi = quat.rotation_error(goal, q_start).expand(*shape, 3)
            sub = lambda j, x: deriv(j + j0, x)  # noqa: E731 - the grid offset of this segment
            (xi, eta), (_, deta) = rk4(sub, (xi, eta_start.expand(*shape, 3)), steps, r, h)
            q = quat.multiply(quat.exp(-0.5 * xi), goal[..., None, :])
            return q, eta, deta

        eta0 = tau_ * omega0
        if qg2 is None:
            q, eta, deta = run(q0, eta0, qg, 0, n_steps)
        else:
            k_sw = min(max(int(math_ceil(switch_time / dt)), 0), n_steps - 1)
            parts = []
            if k_sw > 0:
                parts.append(run(q0, eta0, qg, 0, k_sw + 1))
                q_sw, eta_sw = parts[0][0][..., -1, :], parts[0][1][..., -1, :]
                parts[0] = tuple(p[..., :-1, :] for p in parts[0])
            else:
                q_sw, eta_sw = q0, eta0
            parts.append(run(q_sw, eta_sw, qg2, 2 * r * k_sw, n_steps - k_sw))
            q, eta, deta = (torch.cat([p[i] for p in parts], -2) for i in range(3))
        return q, eta / tau_[..., None], deta / tau_[..., None]


__all__ = ["CartesianDMP", "PoseTrajectory"]
