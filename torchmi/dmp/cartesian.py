"""Cartesian DMP: position plus unit-quaternion orientation.

Position: a 3-D :class:`torchmi.DMP`. Orientation: the quaternion-logarithm error to the goal,

    xi(t) = 2 log(g_q * conj(q(t)))   (the rotation vector from q to the goal g_q),

follows a second 3-D DMP with goal ``xi = 0`` (Koutras & Doulgeri 2020, "A correct formulation
for the orientation dynamic movement primitives"; the log error of Ude et al. 2014), and the
orientation is read back on the unit sphere, ``q(t) = exp(-xi(t) / 2) * g_q``: unit by
construction, equal to the goal when ``xi = 0``. Both parts are linear, so both use the exact
closed-form rollout of :mod:`torchmi.dmp._response` (one matrix product for any number of goals);
the angular velocity is ``omega = -J_r(xi) dxi/dt`` with the right Jacobian of SO(3) (from
``d/dt (g q^*) = -1/2 (g q^*) omega``), its derivative in closed form as well.

Goal switching to ``g2`` at ``t_s`` keeps the chart of ``g_q``: the orientation DMP's goal jumps
from 0 to ``2 log(g_q * conj(g2))``, whose point on the sphere is ``g2``; the state (and hence
``q`` and ``omega``) stays continuous. Switching and coupling terms step the linear systems with
:func:`torchmi.dmp.coupling.integrate`. Rotations between a demo sample and the demo's final
orientation must stay below pi (the logarithm takes the short way).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import torch
from torch import nn

from .._validation import as_tensor, check_finite, check_int, check_positive
from ..errors import ShapeError
from . import quaternion as quat
from .coupling import Coupling, integrate
from .dmp import DMP
from .trajectory import Trajectory


@dataclass
class PoseTrajectory:
    """A sampled Cartesian movement.

    Attributes:
        t: (T,) sample times in seconds.
        y, yd, ydd: (..., T, 3) positions, velocities, accelerations.
        xi, xid, xidd: (..., T, 3) the orientation's log error ``2 log(goal_q q^*)`` to the goal
            orientation ``goal_q`` (..., 4) and its time derivatives (the orientation DMP's
            state).
        q: (..., T, 4) unit quaternions ``(w, x, y, z)``, ``exp(-xi / 2) * goal_q``.
        omega, omegad: (..., T, 3) angular velocities (rad/s) and accelerations (rad/s^2),
            ``omega = -J_r(xi) xid``.

    ``q``, ``omega`` and ``omegad`` are computed on first access (then cached).
    """

    t: torch.Tensor
    y: torch.Tensor
    yd: torch.Tensor
    ydd: torch.Tensor
    xi: torch.Tensor
    xid: torch.Tensor
    xidd: torch.Tensor
    goal_q: torch.Tensor

    def _full(self, v: torch.Tensor) -> torch.Tensor:
        shape = torch.broadcast_shapes(self.y.shape[:-1], self.xi.shape[:-1])
        return v.expand(*shape, v.shape[-1])

    @cached_property
    def q(self) -> torch.Tensor:
        """(..., T, 4) unit quaternions."""
        return self._full(quat.multiply(quat.exp(-0.5 * self.xi), self.goal_q[..., None, :]))

    @cached_property
    def omega(self) -> torch.Tensor:
        """(..., T, 3) angular velocity in rad/s (world frame)."""
        return self._full(-quat.right_jacobian(self.xi, self.xid))

    @cached_property
    def omegad(self) -> torch.Tensor:
        """(..., T, 3) angular acceleration in rad/s^2."""
        return self._full(-quat.right_jacobian_rate(self.xi, self.xid, self.xidd))

    @property
    def pose(self) -> torch.Tensor:
        """(..., T, 7) positions and quaternions, ``[x, y, z, qw, qx, qy, qz]``."""
        q = self.q
        return torch.cat([self.y.expand(*q.shape[:-1], 3), q], dim=-1)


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

    Submodules: ``position`` and ``orientation``, two 3-D :class:`torchmi.DMP` with the
    ``"hoffmann"`` forcing (defined for any start-goal pair, also ``g = y0``); weights
    (*batch, 3, N) each. Buffers ``demo_q0`` / ``demo_qgoal`` (*batch, 4).
    """

    def __init__(self, n_basis: int = 50, alpha_z: float = 25.0, beta_z: float | None = None,
                 alpha_x: float | None = None, phase: str = "exponential",
                 batch_shape: Sequence[int] = (), overlap: float = 0.5) -> None:
        super().__init__()
        kw = {"alpha_x": alpha_x, "phase": phase, "formulation": "hoffmann",
              "batch_shape": batch_shape, "overlap": overlap}
        self.position = DMP(3, n_basis, alpha_z, beta_z, **kw)
        self.orientation = DMP(3, n_basis, alpha_z, beta_z, **kw)
        self.n_basis = self.position.n_basis
        self.alpha_z, self.beta_z = self.position.alpha_z, self.position.beta_z
        self._allocate(self.position.batch_shape)

    def _allocate(self, batch_shape: tuple[int, ...]) -> None:
        ref = self.position.weights
        unit = torch.zeros(*batch_shape, 4, dtype=ref.dtype, device=ref.device)
        unit[..., 0] = 1.0
        self.batch_shape = tuple(batch_shape)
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
    def imitate(self, demo, dt: float, method: str = "lstsq", *,
                regularization: float | None = None, rest: float = 0.25) -> CartesianDMP:
        """Learn position and orientation from pose demonstrations.

        Args:
            demo: (T, 7) or (*batch, T, 7) poses ``[x, y, z, qw, qx, qy, qz]`` sampled every
                ``dt`` seconds, or a pair ``(positions (*batch, T, 3), quaternions (*batch, T,
                4))``. Quaternions must be unit (within 1e-6); sign flips between samples are
                allowed (``q`` and ``-q`` are one rotation).
            dt: sampling step in seconds.
            method, regularization, rest: as :meth:`torchmi.DMP.imitate`, for both parts.

        The orientation DMP imitates ``xi(t) = 2 log(g_q q(t)^*)`` (module docstring), which
        ends at 0. Returns ``self``.
        """
        pos, q = _split_pose(demo, "demo", self.position.weights)
        if pos.ndim < 2 or pos.shape[-2] < 3:
            raise ShapeError(f"demo: expected (T, 7) or (*batch, T, 7) with T >= 3, got "
                             f"positions of shape {tuple(pos.shape)}")
        kw = {"method": method, "regularization": regularization, "rest": rest}
        self.position.imitate(pos, dt, **kw)
        goal = q[..., -1, :]
        xi = quat.rotation_error(goal[..., None, :], q)
        self.orientation.imitate(xi, dt, **kw)
        if tuple(pos.shape[:-2]) != self.batch_shape:
            self._allocate(tuple(pos.shape[:-2]))
        with torch.no_grad():
            self.demo_q0.copy_(q[..., 0, :])
            self.demo_qgoal.copy_(goal)
        return self

    # ----------------------------------------------------------------------------- rollout
    def rollout(self, y0=None, goal=None, tau=None, n_steps: int | None = None,
                dt: float | None = None, *, yd0=None, omega0=None, new_goal=None,
                switch_time: float | None = None, coupling: Coupling | None = None,
                orientation_offset=None) -> PoseTrajectory:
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
            orientation_offset: (..., 3) rotation vector ``delta`` (rad) turning the goal
                orientation to ``exp(delta / 2) * goal_q`` (and a ``new_goal``'s likewise).
                The log error stays in the chart of ``goal_q``: the orientation DMP runs to
                ``xi = -delta`` instead of 0 (``exp(delta / 2) goal_q = exp(-xi / 2) goal_q``),
                so rollouts with different offsets share one chart (a MoMP mixes them there).

        Returns a :class:`PoseTrajectory` ``(..., T, ·)``; quaternions unit to round-off (the
        leading dims of positions and orientations broadcast; ``q``/``omega`` have the full
        batch shape).
        Differentiable w.r.t. both weight sets, start, goal and ``tau``.
        """
        ref = self.position.weights
        p_dmp, o_dmp = self.position, self.orientation
        p0, q0 = ((p_dmp.demo_y0, self.demo_q0) if y0 is None else _split_pose(y0, "y0", ref))
        pg, qg = ((p_dmp.demo_goal, self.demo_qgoal) if goal is None
                  else _split_pose(goal, "goal", ref))
        tau = p_dmp._as_tau(tau)
        dt = float(p_dmp.dt) if dt is None else check_positive(dt, "dt")
        if n_steps is None:
            n_steps = int(round(float(tau.detach().max()) / dt)) + 1
        n_steps = check_int(n_steps, "n_steps", minimum=2)
        yd0 = torch.zeros_like(p0) if yd0 is None else p_dmp._as_vec(yd0, "yd0", None)
        omega0 = (torch.zeros_like(p0) if omega0 is None
                  else p_dmp._as_vec(omega0, "omega0", None))
        xi0 = quat.rotation_error(qg, q0)
        xid0 = -quat.right_jacobian_inv(xi0, omega0)
        if orientation_offset is None:
            zero = torch.zeros_like(xi0)
        else:  # the goal exp(delta / 2) g in g's chart: xi = 2 log(g (exp(delta / 2) g)^*)
            delta = check_finite(as_tensor(orientation_offset, "orientation_offset",
                                           dtype=ref.dtype, device=ref.device),
                                 "orientation_offset")
            if delta.ndim == 0 or delta.shape[-1] != 3:
                raise ShapeError(f"orientation_offset: expected rotation vectors (..., 3), got "
                                 f"shape {tuple(delta.shape)}")
            zero = -delta
        if new_goal is None and coupling is None:
            grid = p_dmp._grid(tau, n_steps, dt)  # both parts share gains, basis and clock
            lin = _closed_form(p_dmp, grid, p0, yd0, pg, tau, dt)
            ang = _closed_form(o_dmp, grid, xi0, xid0, zero, tau, dt)
        else:
            pg2 = xig2 = None
            if new_goal is not None:
                if switch_time is None:
                    raise ValueError("switch_time: required (seconds) when new_goal is given")
                switch_time = check_positive(switch_time, "switch_time", allow_zero=True)
                pg2, qg2 = _split_pose(new_goal, "new_goal", ref)
                if orientation_offset is not None:
                    qg2 = quat.multiply(quat.exp(0.5 * delta), qg2)
                xig2 = quat.rotation_error(qg, qg2)  # g2 in the chart of g: exp(-xi/2) g = g2
            lin = _stepped(p_dmp, p0, yd0, pg, tau, n_steps, dt, coupling, pg2, switch_time)
            ang = _stepped(o_dmp, xi0, xid0, zero, tau, n_steps, dt, None, xig2, switch_time)
        return PoseTrajectory(t=lin.t, y=lin.y, yd=lin.yd, ydd=lin.ydd, xi=ang.y, xid=ang.yd,
                              xidd=ang.ydd, goal_q=qg)

    def forward(self, *args, **kwargs) -> PoseTrajectory:
        """Calling the module runs :meth:`rollout`."""
        return self.rollout(*args, **kwargs)


def _closed_form(dmp: DMP, grid, y0, yd0, goal, tau, dt) -> Trajectory:
    """Exact rollout of a ``"hoffmann"`` DMP from its response grid, as rank-one updates.

    With ``F = K gate (phi . w - (g - y0))`` the solution of :mod:`torchmi.dmp._response` is
    ``e = (y0 - g) (Phi_ee + K G_e^gate) + tau yd0 Phi_ez + K G_e^phi w``, and ``z``, ``F``
    likewise: every output is ``(y0 - g) A(t) + tau yd0 B(t) + C(t)`` with ``C`` independent of
    start and goal. A batch of B goals then costs O(B T D) instead of the O(B T D (D + 4)) of
    the general :meth:`torchmi.DMP.rollout` (same numbers, checked in the tests).
    """
    phi, ge, gz, u = grid
    n, k, az = dmp.n_basis, dmp.alpha_z * dmp.beta_z, dmp.alpha_z
    wt = dmp.weights.transpose(-1, -2)
    tau_ = tau[..., None, None]
    a_e = phi[..., 0, 0, None] + k * ge[..., n:]
    a_z = phi[..., 1, 0, None] + k * gz[..., n:]
    b_e, b_z = phi[..., 0, 1, None], phi[..., 1, 1, None]
    c_e, c_z = k * (ge[..., :n] @ wt), k * (gz[..., :n] @ wt)
    # tau^2 ydd = F - K e - alpha_z z
    a_f = k * u[..., n:] - k * a_e - az * a_z
    b_f = -k * b_e - az * b_z
    c_f = k * (u[..., :n] @ wt) - k * c_e - az * c_z
    amp = (y0 - goal)[..., None, :]
    z0 = (tau[..., None] * yd0)[..., None, :]
    y = goal[..., None, :] + amp * a_e + z0 * b_e + c_e
    yd = (amp * a_z + z0 * b_z + c_z) / tau_
    ydd = (amp * a_f + z0 * b_f + c_f) / tau_ ** 2
    t = torch.arange(y.shape[-2], dtype=y.dtype, device=y.device) * dt
    return Trajectory(t=t, y=y, yd=yd, ydd=ydd)


def _stepped(dmp: DMP, y0, yd0, goal, tau, n_steps, dt, coupling, new_goal, switch_time
             ) -> Trajectory:
    """Numerical rollout of one linear part (coupling and/or goal switch)."""
    shape = torch.broadcast_shapes(y0.shape, yd0.shape, goal.shape, (*tau.shape, 3),
                                   (*dmp.batch_shape, 3))
    if new_goal is not None:
        shape = torch.broadcast_shapes(shape, new_goal.shape)
        new_goal = new_goal.expand(shape)
    y0, yd0, goal = (v.expand(shape) for v in (y0, yd0, goal))
    return integrate(dmp, y0, yd0, goal, tau.expand(shape[:-1]), n_steps, dt,
                     coupling=coupling, new_goal=new_goal, switch_time=switch_time)


__all__ = ["CartesianDMP", "PoseTrajectory"]
