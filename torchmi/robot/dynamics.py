"""Rigid-body dynamics of a planar arm in the vertical plane, and its tracking servo.

Lagrangian mechanics in absolute link angles ``phi = S q`` (``S`` lower-triangular ones,
``phi_i = q_1 + ... + q_i``). Link ``i`` has mass ``m_i``, its centre of mass ``c_i`` along the
link and inertia ``I_i`` about it. With ``a_ij = l_j`` (``j < i``), ``c_i`` (``j = i``), 0
otherwise, the kinetic energy is ``1/2 sum_jk D_jk cos(phi_j - phi_k) phi'_j phi'_k`` with
``D = a^T diag(m) a + diag(I)``, and the equations of motion are (Spong, Hutchinson & Vidyasagar,
*Robot Modeling and Control*, ch. 7, in absolute coordinates)::

    sum_k D_jk [cos(phi_j - phi_k) phi''_k + sin(phi_j - phi_k) phi'_k^2] + g w_j cos phi_j = Q_j

with ``w = a^T m`` and generalised forces ``Q = S^-T tau``. In joint coordinates
``M(q) = S^T (D o cos(phi_j - phi_k)) S`` and ``tau = M q'' + c(q, q') + g(q) + f(q')`` with joint
friction ``f(q') = b q' + f_c tanh(q' / v_c)`` (viscous and smoothed Coulomb).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .._validation import as_tensor, check_int, check_last_dim, check_positive
from ..history import FitHistory
from . import two_link
from ._checks import finite
from .control import JointServo, _positive, fit_execution, register_positive, track
from .planar import PlanarArm

_LEARNABLE = ("masses", "com", "inertias", "friction", "gains", "delay", "residual")


class JointResidual(nn.Module):
    """A small learned joint torque ``r(q, q', tau)`` that a rigid-body model lacks (the
    self-model's unmodelled effects: nonlinear friction, stiction, actuator quirks).

    One tanh hidden layer on scaled inputs, scaled back to torques::

        r = c s_tau o (W_2 tanh(W_1 [q, q' / s_v, tau / s_tau] + b_1) + b_2)

    with ``s_tau`` the servo's torque limit and ``s_v`` its velocity limit, so every input is
    of order one whatever the arm, and ``c`` (``scale``) the residual's torque unit as a share
    of the limit: a small correction. With ``c = 0.1`` the fit of an unmodelled joint spring
    (15 L-BFGS iterations, one run) reached a held-out hand error of 0.7 cm, against 1.2 cm with
    ``c = 1`` and 2.3 cm with ``c = 0.01`` (L-BFGS' first steps are not scale-invariant, and
    the residual's weights share them with the physical parameters).
    ``W_2, b_2`` start at zero: an untrained residual is exactly zero and the model starts as
    its rigid body (``W_1, b_1``: PyTorch's default uniform init from a generator seeded with
    ``seed``, so a body model is reproducible).

    Args:
        n_joints: joints ``n``; hidden: width of the hidden layer (> 0).
        torque_scale, velocity_scale: ``(n,)`` ``s_tau`` (N m) and ``s_v`` (rad/s), > 0.
        scale: ``c`` above, > 0.
        learn: whether the weights are ``nn.Parameter``s (else buffers); seed: of the hidden
            layer's init.
    """

    def __init__(self, n_joints: int, hidden: int, torque_scale: Tensor, velocity_scale: Tensor,
                 scale: float = 0.1, learn: bool = True, seed: int = 0) -> None:
        super().__init__()
        self.hidden = check_int(hidden, "residual", minimum=1)
        self.scale = check_positive(scale, "scale")
        dtype = torque_scale.dtype
        self.register_buffer("torque_scale", torque_scale.detach().clone())
        self.register_buffer("velocity_scale", velocity_scale.detach().clone())
        g = torch.Generator().manual_seed(seed)
        bound = 1.0 / math.sqrt(3 * n_joints)   # nn.Linear's default init, seeded
        init = {"w1": (torch.rand(self.hidden, 3 * n_joints, generator=g, dtype=dtype) * 2 - 1)
                * bound,
                "b1": (torch.rand(self.hidden, generator=g, dtype=dtype) * 2 - 1) * bound,
                "w2": torch.zeros(n_joints, self.hidden, dtype=dtype),
                "b2": torch.zeros(n_joints, dtype=dtype)}
        for name, value in init.items():  # a fixed residual holds buffers, like ArmDynamics
            if learn:
                self.register_parameter(name, nn.Parameter(value))
            else:
                self.register_buffer(name, value)

    def forward(self, q: Tensor, qd: Tensor, tau: Tensor) -> Tensor:
        """``(..., n)`` state and drive torque -> ``(..., n)`` residual torque (N m)."""
        s_tau, s_v = self.torque_scale.to(q), self.velocity_scale.to(q)
        x = torch.cat((q, qd / s_v, tau / s_tau), -1)
        h = torch.tanh(x @ self.w1.to(q).mT + self.b1.to(q))
        return self.scale * s_tau * (h @ self.w2.to(q).mT + self.b2.to(q))


class ArmDynamics(nn.Module):
    """Dynamics of a :class:`PlanarArm` driven by a :class:`JointServo` (the robot's body).

    Gravity acts along the arm plane's second coordinate (world -z). Every physical quantity
    is positive by construction (stored as a logarithm), so a fit can never make a mass
    negative.

    Args:
        arm: the kinematics (link lengths, base); held, not copied. The parameters take the
            dtype of its link lengths.
        masses: ``(n,)`` link masses (kg), > 0.
        com: ``(n,)`` centre of mass of each link, metres from its joint (default: mid-link).
        inertias: ``(n,)`` link inertia about its centre of mass (kg m^2; default: uniform rods
            ``m l^2 / 12``).
        viscous: ``(n,)`` viscous joint friction ``b`` (N m s/rad), >= 0.
        coulomb: ``(n,)`` Coulomb joint friction ``f_c`` (N m), >= 0.
        coulomb_velocity: velocity scale ``v_c`` of the smoothed Coulomb friction (rad/s).
        gravity: gravitational acceleration (m/s^2), >= 0.
        servo: the joint drive (default: :class:`JointServo` with its defaults), or a dict of
            its keyword arguments.
        learn: which quantities are learnable ``nn.Parameter``s (for a self-model): any of
            ``"masses", "com", "inertias", "friction", "gains", "delay", "residual"``.
        residual: ``None`` (default: the rigid body only) or the hidden width of a
            :class:`JointResidual` torque ``r(q, q', tau)`` added to the friction, so that
            ``tau = M q'' + c + g + f(q') + r(q, q', tau)``; it starts at zero and is learnable
            with ``"residual"`` in ``learn`` (fitted with the physical parameters by
            :meth:`fit`). ``residual_seed``: its init.
    """

    def __init__(self, arm: PlanarArm, masses: float | Sequence[float] = (4.0, 2.5),
                 com: float | Sequence[float] | None = None,
                 inertias: float | Sequence[float] | None = None,
                 viscous: float | Sequence[float] = 1.0, coulomb: float | Sequence[float] = 0.5,
                 coulomb_velocity: float = 0.05, gravity: float = 9.81,
                 servo: JointServo | dict | None = None, learn: Sequence[str] = (),
                 residual: int | None = None, residual_seed: int = 0) -> None:
        super().__init__()
        if not isinstance(arm, PlanarArm):
            raise TypeError(f"arm: expected a tm.PlanarArm, got {type(arm).__name__}")
        unknown = set(learn) - set(_LEARNABLE)
        if unknown:
            raise ValueError(f"learn: unknown quantities {sorted(unknown)}; expected some of "
                             f"{list(_LEARNABLE)}")
        self.arm = arm
        n = arm.n_joints
        lengths = arm.link_lengths.detach()
        kw = {"n": n, "dtype": lengths.dtype}
        register_positive(self, "masses", masses, learn="masses" in learn, **kw)
        m = _positive(self, "masses").detach()
        register_positive(self, "com", lengths / 2 if com is None else com,
                          learn="com" in learn, **kw)
        register_positive(self, "inertias", m * lengths ** 2 / 12 if inertias is None
                          else inertias, learn="inertias" in learn, **kw)
        register_positive(self, "viscous", viscous, learn="friction" in learn, allow_zero=True,
                          **kw)
        register_positive(self, "coulomb", coulomb, learn="friction" in learn, allow_zero=True,
                          **kw)
        self.coulomb_velocity = check_positive(coulomb_velocity, "coulomb_velocity")
        self.gravity = check_positive(gravity, "gravity", allow_zero=True)
        servo_learn = [k for k in ("gains", "delay") if k in learn]
        if servo is None or isinstance(servo, dict):
            servo = JointServo(n, **{"learn": servo_learn, "dtype": lengths.dtype,
                                     **(servo or {})})
        elif not isinstance(servo, JointServo):
            raise TypeError(f"servo: expected a tm.JointServo or a dict, got "
                            f"{type(servo).__name__}")
        if servo.n_joints != n:
            raise ValueError(f"servo: drives {servo.n_joints} joints, the arm has {n}")
        self.servo = servo
        if residual is None and "residual" in learn:
            raise ValueError("learn: 'residual' needs a residual (residual=<hidden width>)")
        self.residual = None if residual is None else JointResidual(
            n, residual, servo.torque_limit.detach().to(lengths.dtype),
            servo.velocity_limit.detach().to(lengths.dtype), learn="residual" in learn,
            seed=residual_seed)
        self.residual_seed = int(residual_seed)
        self.learn = tuple(learn)
        self._cache: tuple[Tensor, Tensor] | None = None

    masses = property(lambda self: _positive(self, "masses"), doc="``(n,)`` link masses (kg).")
    com = property(lambda self: _positive(self, "com"), doc="``(n,)`` COM distances (m).")
    inertias = property(lambda self: _positive(self, "inertias"), doc="``(n,)`` kg m^2.")
    viscous = property(lambda self: _positive(self, "viscous"), doc="``(n,)`` N m s/rad.")
    coulomb = property(lambda self: _positive(self, "coulomb"), doc="``(n,)`` N m.")

    @property
    def n_joints(self) -> int:
        return self.arm.n_joints

    def config(self) -> dict:
        """Constructor kwargs as plain numbers (current values; the arm is not included)."""
        return {"masses": self.masses.tolist(), "com": self.com.tolist(),
                "inertias": self.inertias.tolist(), "viscous": self.viscous.tolist(),
                "coulomb": self.coulomb.tolist(), "coulomb_velocity": self.coulomb_velocity,
                "gravity": self.gravity, "servo": {k: v for k, v in self.servo.config().items()
                                                   if k != "n_joints"},
                "learn": list(self.learn),
                "residual": None if self.residual is None else self.residual.hidden,
                "residual_seed": self.residual_seed}

    # ------------------------------------------------------------------------------ terms
    def _coefficients(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """``D (n, n)`` and ``w (n,)`` of the module docstring, in ``like``'s dtype/device
        (computed once per :meth:`simulate`, not at every step)."""
        if self._cache is not None and self._cache[0].dtype == like.dtype:
            return self._cache
        lengths = self.arm.link_lengths.to(like)
        m, c, inertia = self.masses.to(like), self.com.to(like), self.inertias.to(like)
        n = self.n_joints
        below = torch.tril(torch.ones(n, n, dtype=like.dtype, device=like.device), -1)
        a = below * lengths + torch.diag(c)                                  # a_ij
        d = a.mT @ (m[:, None] * a) + torch.diag(inertia)
        return d, a.mT @ m

    def _state(self, q: Tensor, name: str = "q") -> Tensor:
        q = as_tensor(q, name)
        check_last_dim(q, name, self.n_joints, "one value per joint")
        return finite(q, name)

    def mass_matrix(self, q: Tensor) -> Tensor:
        """Joint-space inertia ``M(q) = S^T (D o cos(phi_j - phi_k)) S``: ``(..., n)`` to
        ``(..., n, n)``."""
        q = self._state(q)
        d, _ = self._coefficients(q)
        phi = q.cumsum(-1)
        m_abs = d * torch.cos(phi[..., :, None] - phi[..., None, :])
        # S^T X S: reverse cumulative sums over both indices
        return m_abs.flip(-1).cumsum(-1).flip(-1).flip(-2).cumsum(-2).flip(-2)

    def gravity_torque(self, q: Tensor) -> Tensor:
        """``g(q) = S^T (g w o cos phi)``: ``(..., n) -> (..., n)``."""
        _, w = self._coefficients(q)
        return _upper_sum(self.gravity * w * torch.cos(q.cumsum(-1)))

    def friction(self, qd: Tensor) -> Tensor:
        """``f(q') = b q' + f_c tanh(q' / v_c)``: ``(..., n) -> (..., n)``."""
        return (self.viscous.to(qd) * qd
                + self.coulomb.to(qd) * torch.tanh(qd / self.coulomb_velocity))

    def _bias(self, q: Tensor, qd: Tensor) -> tuple[Tensor, Tensor]:
        """Absolute-coordinate inertia ``D o cos`` and everything but it: Coriolis/centrifugal
        ``sum_k D_jk sin(phi_j - phi_k) phi'_k^2`` plus gravity ``g w_j cos phi_j``."""
        d, w = self._coefficients(q)
        phi, phid = q.cumsum(-1), qd.cumsum(-1)
        diff = phi[..., :, None] - phi[..., None, :]
        m_abs = d * torch.cos(diff)
        centrifugal = ((d * torch.sin(diff)) @ (phid * phid)[..., None])[..., 0]
        return m_abs, centrifugal + self.gravity * w * torch.cos(phi)

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """Joint torques ``tau = M(q) q'' + c(q, q') + g(q) + f(q')``, all ``(..., n)``
        (without a residual: a residual depending on ``tau`` makes it implicit)."""
        if self.residual is not None:
            raise ValueError("inverse_dynamics: not defined with a residual (r(q, q', tau) "
                             "depends on the torque it would return); use residual=None")
        q, qd, qdd = self._state(q), self._state(qd, "qd"), self._state(qdd, "qdd")
        m_abs, bias = self._bias(q, qd)
        phidd = qdd.cumsum(-1)
        generalised = (m_abs @ phidd[..., None])[..., 0] + bias
        return _upper_sum(generalised) + self.friction(qd)

    def forward_dynamics(self, q: Tensor, qd: Tensor, tau: Tensor) -> Tensor:
        """Joint accelerations ``q'' = M(q)^-1 (tau - c - g - f - r)``, all ``(..., n)``
        (``r``: the residual torque, 0 without one).

        Solved in absolute coordinates: ``(D o cos) phi'' = S^-T (tau - f) - bias``, then
        ``q'' = S^-1 phi''`` (differences of consecutive absolute accelerations).
        """
        m_abs, bias = self._bias(q, qd)
        rhs = tau - self.friction(qd)
        if self.residual is not None:
            rhs = rhs - self.residual(q, qd, tau)
        # S^-T x: x_j - x_{j+1}
        rhs = rhs - torch.cat((rhs[..., 1:], torch.zeros_like(rhs[..., :1])), -1) - bias
        phidd = _solve(m_abs, rhs)
        return torch.cat((phidd[..., :1], phidd.diff(dim=-1)), -1)

    def energy(self, q: Tensor, qd: Tensor) -> Tensor:
        """Kinetic plus potential energy ``1/2 q'^T M q' + g sum_i m_i z_ci``: ``(...,)``."""
        q, qd = self._state(q), self._state(qd, "qd")
        kinetic = 0.5 * (qd[..., None, :] @ self.mass_matrix(q) @ qd[..., :, None])[..., 0, 0]
        _, w = self._coefficients(q)
        base_z = self.arm.base.to(q)[1]
        potential = self.gravity * ((w * torch.sin(q.cumsum(-1))).sum(-1)
                                    + self.masses.to(q).sum() * base_z)
        return kinetic + potential

    # ------------------------------------------------------------------------- execution
    def simulate(self, q_ref: Tensor, dt: float | Tensor, q0: Tensor | None = None,
                 qd0: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Execute a joint reference through the servo and the rigid body (:func:`track`).

        A two-link body without a residual runs the same loop fused, with a hand-derived
        adjoint (:mod:`torchmi.robot.two_link`, 4-5x faster with its backward pass), unless
        autograd needs a gradient w.r.t. its parameters or ``dt`` (fitting a self-model), or a
        subclass changes the dynamics; otherwise :func:`track`, differentiated by autograd.

        Args:
            q_ref: ``(..., T, n)`` joint reference sampled every ``dt``.
            dt: a float, or a tensor broadcastable to ``q_ref.shape[:-2]`` (per-trajectory
                sample intervals).
            q0, qd0: ``(..., n)`` initial state (default: ``q_ref[..., 0, :]`` at rest).

        Returns:
            executed ``q, qd`` ``(..., T, n)`` on the same samples, differentiable w.r.t.
            ``q_ref`` and all parameters.
        """
        like = as_tensor(q_ref, "q_ref")
        self._cache = None
        self._cache = self._coefficients(like)
        try:
            fused = two_link.constants(self, like, dt) if self._rigid_body_as_is() else None
            if fused is not None:  # the same loop, fused, with its adjoint by hand
                return two_link.track_two_link(self.servo, fused, q_ref, dt, q0, qd0)
            return track(self, self.servo, q_ref, dt, q0, qd0)
        finally:
            self._cache = None

    forward = simulate

    def _rigid_body_as_is(self) -> bool:
        """Whether this class and its servo compute the dynamics and the servo law as
        ArmDynamics and JointServo do (a subclass may override them, e.g. to add an effect;
        the fused two-link loop, which writes both out, would skip that)."""
        return all(getattr(type(self), name) is getattr(ArmDynamics, name)
                   for name in ("forward_dynamics", "gravity_torque", "friction", "_bias",
                                "_coefficients")) and \
            all(getattr(type(self.servo), name) is getattr(JointServo, name)
                for name in ("substeps", "delayed", "slew", "torque"))

    def fit(self, q_ref: Tensor, q: Tensor, dt: float | Tensor, n_iter: int = 20,
            lr: float = 1.0) -> FitHistory:
        """Fit the learnable parameters to observed executions (the self-model's capture).

        Minimises the mean squared joint error ``mean |simulate(q_ref, dt) - q|^2`` over the
        stored executions by L-BFGS (strong Wolfe line search) on the log-parameters. A step
        that makes the loss non-finite restores the best iterate.

        Args:
            q_ref: ``(N, T, n)`` joint references that were sent; ``q``: ``(N, T, n)`` what was
                executed (from the same initial state at rest); ``dt`` as in :meth:`simulate`.
            n_iter: L-BFGS iterations; lr: its step size.

        Returns:
            a :class:`FitHistory` with ``loss`` (mean squared joint error, rad^2) and ``rmse``
            (its root) per function evaluation, the last entry being the best iterate, which
            the module keeps; also kept as ``self.history``.
        """
        return fit_execution(self, q_ref, q, dt, n_iter, lr)


def nominal_body(arm, learn: Sequence[str] | None = None, residual: int | None = None,
                 **kwargs):
    """The robot's first guess of its own body, before any execution was observed.

    For a :class:`PlanarArm` an :class:`ArmDynamics`: 2 kg links, uniform-rod inertias, light
    friction, 20 ms latency, the servo's gains and limits the robot's own settings
    (:class:`JointServo` defaults); ``learn`` (default masses, inertias, friction, delay) names
    what :meth:`ArmDynamics.fit` may change; ``residual``: the hidden width of a learnable
    :class:`JointResidual` (zero at first, fitted with the parameters; default none). For a
    :class:`SerialArm` a :class:`SerialDynamics`
    (:func:`~torchmi.robot.serial_dynamics.nominal_serial_body`; no residual).
    ``kwargs`` override the guesses."""
    from .serial import SerialArm

    if isinstance(arm, SerialArm):
        if residual is not None:
            raise ValueError("residual: a joint residual exists for the planar ArmDynamics "
                             "only, not for a SerialArm's SerialDynamics")
        from .serial_dynamics import nominal_serial_body

        return nominal_serial_body(arm, **({} if learn is None else {"learn": learn}), **kwargs)
    if learn is None:
        learn = ("masses", "inertias", "friction", "delay")
    guess = {"masses": (2.0, 2.0), "viscous": 0.3, "coulomb": 0.1,
             "servo": {"delay": 0.02}} | kwargs
    if residual is not None:
        learn = (*learn, "residual")
    return ArmDynamics(arm, learn=learn, residual=residual, **guess)


def _upper_sum(x: Tensor) -> Tensor:
    """``S^T x``: ``y_i = sum_{j >= i} x_j``."""
    return x.flip(-1).cumsum(-1).flip(-1)


def _solve(a: Tensor, b: Tensor) -> Tensor:
    """``a^-1 b`` for ``a (..., n, n)``, ``b (..., n)``; closed form for ``n <= 2`` (the hot
    path of every simulation step)."""
    n = a.shape[-1]
    if n == 1:
        return b / a[..., 0]
    if n == 2:
        a11, a12, a21, a22 = a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1]
        det = a11 * a22 - a12 * a21
        return torch.stack((a22 * b[..., 0] - a12 * b[..., 1],
                            a11 * b[..., 1] - a21 * b[..., 0]), -1) / det[..., None]
    return torch.linalg.solve(a, b[..., None])[..., 0]


def check_body(body) -> None:
    """Raise ``TypeError`` unless ``body`` can execute joint references (``simulate``)."""
    if not callable(getattr(body, "simulate", None)):
        raise TypeError(f"body: expected an object with simulate(q_ref, dt), got "
                        f"{type(body).__name__}")


__all__ = ["ArmDynamics", "JointResidual", "check_body", "nominal_body"]
