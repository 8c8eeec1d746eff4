"""The body of a serial URDF arm: rigid-body dynamics from the URDF inertials, joint friction,
drive inertia, and the joint servo of :mod:`torchmi.robot.control` executing joint references.

Equations of motion ``tau = (M(q) + diag(armature)) q'' + c(q, q') + g(q) + f(q')`` with the rigid
terms from recursive Newton-Euler (:func:`torchmi.robot.rnea.rnea_terms`), the reflected rotor
inertia of the drives ``armature`` and joint friction ``f(q') = b q' + f_c tanh(q' / v_c)``
(viscous from the URDF's ``<dynamics damping>``, Coulomb from its ``friction``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from .._validation import as_tensor, check_finite, check_last_dim, check_positive
from ..errors import ShapeError
from ..history import FitHistory
from ._checks import finite
from .control import (
    JointServo,
    _positive,
    check_reference,
    fit_execution,
    register_positive,
    sample_steps,
)
from .rnea import (
    Chain,
    DynamicsBuffers,
    Elimination,
    Frames,
    axis_moments,
    chain_constants,
    chain_frames,
    chain_inertials,
    composite,
    gravity_torque,
    mass_matrix_terms,
    rnea_terms,
    world_inertia,
)
from .serial import SerialArm

_LEARNABLE = ("masses", "com", "inertias", "friction", "armature", "gains", "delay")


def iiwa_servo(**overrides) -> dict:
    """Servo settings for the 7-DoF iiwa: PD gains scaled to each joint's load, the URDF's
    effort (300 N m) and velocity (10 rad/s) limits, 10 ms latency, a 5 ms servo step (a 2 ms
    step executes the same references within 0.1 mm at the flange)."""
    settings = {"kp": (1500.0, 1500.0, 800.0, 800.0, 300.0, 200.0, 100.0),
                "kd": (100.0, 100.0, 50.0, 50.0, 20.0, 12.0, 6.0),
                "torque_limit": 300.0, "velocity_limit": 10.0, "delay": 0.01,
                "control_dt": 0.005}
    return settings | overrides


class _Constants(NamedTuple):
    """A :class:`SerialDynamics`' parameters, batch-last (:mod:`torchmi.robot.rnea`)."""

    chain: Chain
    inertia: Tensor          # (3, 3, n, 1) about the COM, link frames
    mass: Tensor             # (n, 1)
    gravity: Tensor          # (3, 1, 1)
    armature: Tensor         # (n, n, 1) diagonal
    viscous: Tensor          # (n, 1)
    coulomb: Tensor | None   # (n, 1); None where exactly zero (the untracked loop leaves it out)


class _State(NamedTuple):
    """The terms of one batch-last joint configuration ``(n, B)`` shared by ``g``, ``c``, ``M``."""

    frames: Frames
    inertia: Tensor          # (3, 3, n, B) world inertias J_i
    mr: Tensor               # (3, n, B) composite mass moments (rnea.composite)
    moment: Tensor
    gravity: Tensor          # (n, B) g(q)
    u: Tensor                # (3, n, B) o_i x z_i (rnea.axis_moments)
    buffers: DynamicsBuffers | None = None    # the views' owner, when they are buffers


# reflected rotor inertia of the iiwa's drives (kg m^2): the links alone give the wrist joints
# ~1e-3 kg m^2, far below what a geared drive adds (and what a 5 ms servo step can stabilise)
IIWA_ARMATURE = (0.4, 0.4, 0.2, 0.2, 0.1, 0.05, 0.05)


class SerialDynamics(nn.Module):
    """Dynamics of a :class:`SerialArm` driven by a :class:`JointServo` (the robot's body).

    Same contract as the planar :class:`ArmDynamics`: ``q, qd = body.simulate(q_ref, dt)``.
    Every physical quantity that must be positive is stored as a logarithm (inertias as a
    Cholesky factor with a log diagonal), so a fit can never make them unphysical.

    Args:
        arm: the kinematics (its URDF supplies the inertials); held, not copied.
        masses: ``(n,)`` link masses (kg); default: the URDF's.
        com: ``(n, 3)`` centres of mass in the link frames (m); default: the URDF's.
        inertias: ``(n, 3, 3)`` inertia tensors about the COM (kg m^2); default: the URDF's.
        viscous: ``(n,)`` viscous joint friction (N m s/rad); default: URDF ``damping``.
        coulomb: ``(n,)`` Coulomb friction (N m); default: URDF ``friction``.
        coulomb_velocity: velocity scale of the smoothed Coulomb friction (rad/s).
        armature: ``(n,)`` or a number, reflected drive inertia added to ``M``'s diagonal.
        gravity: gravitational acceleration along world -z (m/s^2), >= 0.
        servo: a :class:`JointServo` or a dict of its keyword arguments (default for the iiwa:
            :func:`iiwa_servo`; other arms must pass one: the planar defaults are per 2 joints).
        learn: learnable quantities (a self-model): any of ``"masses", "com", "inertias",
            "friction", "armature", "gains", "delay"``.
    """

    def __init__(self, arm: SerialArm, masses: Sequence[float] | Tensor | None = None,
                 com: Sequence[Sequence[float]] | Tensor | None = None,
                 inertias: Tensor | Sequence | None = None,
                 viscous: float | Sequence[float] | None = None,
                 coulomb: float | Sequence[float] | None = None,
                 coulomb_velocity: float = 0.05, armature: float | Sequence[float] = 0.0,
                 gravity: float = 9.81, servo: JointServo | dict | None = None,
                 learn: Sequence[str] = ()) -> None:
        super().__init__()
        if not isinstance(arm, SerialArm):
            raise TypeError(f"arm: expected a tm.SerialArm, got {type(arm).__name__}")
        unknown = set(learn) - set(_LEARNABLE)
        if unknown:
            raise ValueError(f"learn: unknown quantities {sorted(unknown)}; expected some of "
                             f"{list(_LEARNABLE)}")
        self.arm = arm
        urdf = chain_inertials(arm.urdf, arm.end_link)
        n = arm.n_joints
        if urdf["axis"].shape[0] != n:
            raise ValueError(f"arm: its chain has {n} joints but {urdf['axis'].shape[0]} "
                             f"revolute joints carry inertials")
        for name in ("origin_rot", "origin_pos", "axis", "end_rot", "end_pos"):
            self.register_buffer(name, urdf[name])
        kw = {"n": n, "dtype": torch.float64}
        register_positive(self, "masses", urdf["mass"] if masses is None else masses,
                          learn="masses" in learn, allow_zero=True, **kw)
        com_t = urdf["com"] if com is None else as_tensor(com, "com", dtype=torch.float64)
        if com_t.shape != (n, 3):
            raise ShapeError(f"com: expected shape ({n}, 3), got {tuple(com_t.shape)}")
        check_finite(com_t, "com")
        com_t = com_t.detach().clone()
        if "com" in learn:
            self.com = nn.Parameter(com_t)
        else:
            self.register_buffer("com", com_t)
        inertia = (urdf["inertia"] if inertias is None
                   else as_tensor(inertias, "inertias", dtype=torch.float64))
        if inertia.shape != (n, 3, 3):
            raise ShapeError(f"inertias: expected shape ({n}, 3, 3), got {tuple(inertia.shape)}")
        check_finite(inertia, "inertias")
        # Cholesky factor (jittered so that a zero inertia has a factor), log diagonal
        eye = torch.eye(3, dtype=torch.float64)
        try:
            chol = torch.linalg.cholesky(inertia + 1e-12 * eye)
        except RuntimeError as exc:
            raise ValueError("inertias: expected symmetric positive semi-definite tensors") from exc
        raw = torch.tril(chol, -1) + torch.diag_embed(chol.diagonal(dim1=-2, dim2=-1).log())
        if "inertias" in learn:
            self.inertia_factor = nn.Parameter(raw)
        else:
            self.register_buffer("inertia_factor", raw)
        register_positive(self, "viscous", urdf["damping"] if viscous is None else viscous,
                          learn="friction" in learn, allow_zero=True, **kw)
        register_positive(self, "coulomb", urdf["friction"] if coulomb is None else coulomb,
                          learn="friction" in learn, allow_zero=True, **kw)
        register_positive(self, "armature", armature, learn="armature" in learn,
                          allow_zero=True, **kw)
        self.coulomb_velocity = check_positive(coulomb_velocity, "coulomb_velocity")
        self.gravity = check_positive(gravity, "gravity", allow_zero=True)
        servo_learn = [k for k in ("gains", "delay") if k in learn]
        if servo is None and n == 7:
            servo = iiwa_servo()
        if servo is None:
            raise ValueError(f"servo: pass a tm.JointServo or its keyword arguments for this "
                             f"{n}-joint arm (the defaults are for the 7-DoF iiwa)")
        if isinstance(servo, dict):
            servo = JointServo(n, **{"learn": servo_learn, "dtype": torch.float64, **servo})
        elif not isinstance(servo, JointServo):
            raise TypeError(f"servo: expected a tm.JointServo or a dict, got "
                            f"{type(servo).__name__}")
        if servo.n_joints != n:
            raise ValueError(f"servo: drives {servo.n_joints} joints, the arm has {n}")
        self.servo = servo
        self.learn = tuple(learn)

    @classmethod
    def iiwa(cls, arm: SerialArm | None = None, **kwargs) -> SerialDynamics:
        """The shipped iiwa's body: URDF inertials and damping, :data:`IIWA_ARMATURE`,
        :func:`iiwa_servo`; ``kwargs`` override any constructor argument."""
        return cls(SerialArm.iiwa() if arm is None else arm,
                   **({"armature": IIWA_ARMATURE, "servo": iiwa_servo()} | kwargs))

    masses = property(lambda self: _positive(self, "masses"), doc="``(n,)`` link masses (kg).")
    viscous = property(lambda self: _positive(self, "viscous"), doc="``(n,)`` N m s/rad.")
    coulomb = property(lambda self: _positive(self, "coulomb"), doc="``(n,)`` N m.")
    armature = property(lambda self: _positive(self, "armature"), doc="``(n,)`` kg m^2.")

    @property
    def inertias(self) -> Tensor:
        """``(n, 3, 3)`` link inertias about their COM, ``L L^T`` of the stored factor."""
        raw = self.inertia_factor
        chol = torch.tril(raw, -1) + torch.diag_embed(raw.diagonal(dim1=-2, dim2=-1).exp())
        return chol @ chol.transpose(-1, -2)

    @property
    def n_joints(self) -> int:
        return self.arm.n_joints

    def config(self) -> dict:
        """Constructor kwargs as plain numbers (current values; the arm is not included)."""
        return {"masses": self.masses.tolist(), "com": self.com.tolist(),
                "inertias": self.inertias.tolist(), "viscous": self.viscous.tolist(),
                "coulomb": self.coulomb.tolist(), "coulomb_velocity": self.coulomb_velocity,
                "armature": self.armature.tolist(), "gravity": self.gravity,
                "servo": {k: v for k, v in self.servo.config().items() if k != "n_joints"},
                "learn": list(self.learn)}

    # ------------------------------------------------------------------------------- terms
    def _state(self, x: Tensor, name: str) -> Tensor:
        x = as_tensor(x, name)
        check_last_dim(x, name, self.n_joints, "one value per joint")
        return finite(x, name)

    def _constants(self, like: Tensor) -> _Constants:
        """The chain's constants in ``like``'s dtype/device (computed once per :meth:`simulate`,
        not at every step; differentiable w.r.t. the parameters)."""
        kw = {"dtype": like.dtype, "device": like.device}
        chain = chain_constants(self.origin_rot.to(**kw), self.origin_pos.to(**kw),
                                self.axis.to(**kw), self.end_rot.to(**kw),
                                self.end_pos.to(**kw), self.com.to(**kw))
        n = self.n_joints
        return _Constants(chain, self.inertias.to(**kw).permute(1, 2, 0)[..., None],
                          self.masses.to(**kw)[:, None],
                          like.new_tensor([0.0, 0.0, -self.gravity]).reshape(3, 1, 1),
                          torch.diag_embed(self.armature.to(**kw)).reshape(n, n, 1),
                          self.viscous.to(**kw)[:, None], self.coulomb.to(**kw)[:, None])

    @staticmethod
    def _terms(q: Tensor, c: _Constants, kinematics: DynamicsBuffers | None = None) -> _State:
        """Kinematic terms of a batch-last ``q (n, B)``, shared by ``g``, ``c`` and ``M``
        (computed in ``kinematics``' buffers if given: views valid until its next call)."""
        if kinematics is not None:
            b = kinematics(q)
            return _State(b.frames, b.inertia_w, b.mr, b.moment, b.gravity, b.u, b)
        frames = chain_frames(q, c.chain)
        mr, moment = composite(frames, c.mass)
        return _State(frames, world_inertia(frames.rot, c.inertia), mr, moment,
                      gravity_torque(frames, moment, c.gravity), axis_moments(frames))

    def _kinematics(self, q: Tensor) -> tuple[_Constants, _State]:
        """Constants and :meth:`_terms` of ``q (..., n)``, flattened to a batch-last ``B``."""
        c = self._constants(q)
        return c, self._terms(q.reshape(-1, self.n_joints).t(), c)

    def _acceleration(self, c: _Constants, st: _State, qd: Tensor, tau: Tensor,
                      elimination: Elimination | None = None) -> Tensor:
        """``q'' = (M + diag(armature))^-1 (tau - c - g - f(q'))``, batch-last ``(n, B)``;
        with ``elimination`` (an ``(n, n + 1, B)`` :class:`~torchmi.robot.rnea.Elimination`,
        given together with an ``st`` from buffers, :meth:`_terms`) ``c`` and ``M`` come from
        those buffers, ``M`` written straight into the system, solved there; the result is its
        view, valid until its next solve."""
        friction = c.viscous * qd
        if c.coulomb is not None:
            friction = torch.addcmul(friction, c.coulomb, torch.tanh(qd / self.coulomb_velocity))
        if elimination is not None:          # simulate's untracked steps: st from buffers too
            system, n = elimination.system, self.n_joints
            st.buffers.mass_matrix(system[:, :n])
            torch.diagonal(system, 0, 0, 1).add_(c.armature.diagonal(0, 0, 1))
            torch.sub(tau, st.buffers.bias(qd).add_(st.gravity), out=elimination.x)
            elimination.x.sub_(friction)
            return elimination.solve()
        bias = rnea_terms(st.frames, st.inertia, c.mass, qd, u=st.u) + st.gravity
        mass = mass_matrix_terms(st.frames, st.inertia, c.mass, st.mr, st.moment,
                                 u=st.u) + c.armature
        rhs = tau - bias - friction
        return torch.linalg.solve(mass.permute(2, 0, 1), rhs.t()).t()

    def friction(self, qd: Tensor) -> Tensor:
        """``f(q') = b q' + f_c tanh(q' / v_c)``: ``(..., n) -> (..., n)``."""
        return (self.viscous.to(qd) * qd
                + self.coulomb.to(qd) * torch.tanh(qd / self.coulomb_velocity))

    def _batch(self, x: Tensor, shape: torch.Size) -> Tensor:
        """``x (..., n)`` broadcast to ``shape`` and batch-last, ``(n, B)``."""
        return x.expand(shape).reshape(-1, self.n_joints).t().contiguous()

    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """``tau = (M + diag(armature)) q'' + c + g + f(q')`` (RNEA), all ``(..., n)``."""
        q, qd, qdd = self._state(q, "q"), self._state(qd, "qd"), self._state(qdd, "qdd")
        shape = torch.broadcast_shapes(q.shape, qd.shape, qdd.shape)
        c, st = self._kinematics(q.expand(shape))
        tau = rnea_terms(st.frames, st.inertia, c.mass, self._batch(qd, shape),
                         self._batch(qdd, shape), c.gravity, u=st.u).t().reshape(shape)
        return tau + self.armature.to(q) * qdd + self.friction(qd)

    def gravity_torque(self, q: Tensor) -> Tensor:
        """``g(q)``, the static torques ``z_i . (m_i (r_i - o_i) x -g)`` of the composites
        (:func:`~torchmi.robot.rnea.gravity_torque`): ``(..., n) -> (..., n)``."""
        q = self._state(q, "q")
        return self._kinematics(q)[1].gravity.t().reshape(q.shape)

    def mass_matrix(self, q: Tensor) -> Tensor:
        """Joint-space inertia ``M(q) + diag(armature)``: ``(..., n) -> (..., n, n)``."""
        q = self._state(q, "q")
        c, st = self._kinematics(q)
        mass = mass_matrix_terms(st.frames, st.inertia, c.mass, st.mr, st.moment,
                                 u=st.u) + c.armature
        return mass.permute(2, 0, 1).reshape(*q.shape, self.n_joints)

    def forward_dynamics(self, q: Tensor, qd: Tensor, tau: Tensor) -> Tensor:
        """``q'' = (M + diag(armature))^-1 (tau - c - g - f(q'))``, all ``(..., n)``; ``c + g``
        by RNEA with ``q'' = 0``, ``M`` by composite bodies, on one forward kinematics."""
        q, qd, tau = self._state(q, "q"), self._state(qd, "qd"), self._state(tau, "tau")
        shape = torch.broadcast_shapes(q.shape, qd.shape, tau.shape)
        c, st = self._kinematics(q.expand(shape))
        return self._acceleration(c, st, self._batch(qd, shape),
                                  self._batch(tau, shape)).t().reshape(shape)

    # ---------------------------------------------------------------------------- execution
    def simulate(self, q_ref: Tensor, dt: float | Tensor, q0: Tensor | None = None,
                 qd0: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Execute a joint reference through the servo and the rigid chain.

        The closed loop of :func:`~torchmi.robot.control.track` (same steps, same equations),
        run batch-last: the state stays ``(n, B)`` for the whole loop, the servo's gains and
        limits and the chain's constants are laid out once, and each step computes one forward
        kinematics shared by the servo's gravity torque, the bias and the mass matrix.

        Args:
            q_ref: ``(..., T, n)`` joint reference sampled every ``dt``.
            dt: a float, or a tensor broadcastable to ``q_ref.shape[:-2]``.
            q0, qd0: ``(..., n)`` initial state (default: ``q_ref[..., 0, :]`` at rest).

        Returns:
            executed ``q, qd`` ``(..., T, n)`` on the same samples, differentiable w.r.t.
            ``q_ref`` and all parameters.
        """
        servo, n = self.servo, self.n_joints
        q_ref, dt, batch = check_reference(q_ref, dt, n)
        dt = dt.expand(batch)
        m = servo.substeps(dt)                                        # per trajectory
        h = (dt / m).reshape(-1)                                      # (B,)
        target = servo.delayed(q_ref, dt, m)                          # (..., S, n)
        record, index = sample_steps(m.reshape(-1), q_ref.shape[-2])  # (B, T)
        S = target.shape[-2]
        target = target.expand(*batch, S, n).reshape(-1, S, n).permute(1, 2, 0)  # (S, n, B)
        B = h.shape[0]

        def start(x, name, default):
            if x is None:
                return default
            x = as_tensor(x, name, dtype=q_ref.dtype, device=q_ref.device).expand(*batch, n)
            check_finite(x, name)
            return x.reshape(B, n).t()

        q = start(q0, "q0", target[0])
        qd = start(qd0, "qd0", torch.zeros_like(target[0]))
        c = self._constants(q_ref)
        kinematics = elimination = None
        if not (torch.is_grad_enabled() and any(
                t.requires_grad for t in (q_ref, dt, q, qd, *self.parameters()))):
            # nothing to differentiate: each step's kinematics, g, c, M and 7x7 solve in
            # buffers made once (the same equations, rounding-level equal)
            kinematics = DynamicsBuffers(c.chain, c.inertia, c.mass, c.gravity, B)
            if not bool(c.coulomb.any()):       # 0 * tanh(q' / v_c) is 0: skip its ops
                c = c._replace(coulomb=None)
            elimination = Elimination(q_ref.new_empty(n, n + 1, B))
        kp, kd = servo.kp.to(q_ref)[:, None], servo.kd.to(q_ref)[:, None]
        lim = servo.torque_limit.to(q_ref)[:, None]
        slew = servo.velocity_limit.to(q_ref)[:, None] * h            # (n, B) per step
        low_slew, low_lim = -slew, -lim
        r = target[0]
        qs, qds = [q], [qd]
        for j in range(S - 1):  # time integration: sequential by nature
            r_new = r + torch.maximum(torch.minimum(target[j] - r, slew), low_slew)
            st = self._terms(q, c, kinematics)
            tau = kp * (r_new - q) + kd * ((r_new - r) / h - qd) + st.gravity
            tau = torch.maximum(torch.minimum(tau, lim), low_lim)
            r = r_new
            qd = torch.addcmul(qd, h, self._acceleration(c, st, qd, tau, elimination))
            q = torch.addcmul(q, h, qd)
            if record[j + 1]:
                qs.append(q)
                qds.append(qd)
        index = index.t()[:, None, :].expand(-1, n, -1)               # (T, n, B)

        def out(xs):                        # recorded [(n, B)] -> each one's samples (..., T, n)
            xs = torch.stack(xs).gather(0, index)
            return xs.permute(2, 0, 1).reshape(*batch, xs.shape[0], n)

        return out(qs), out(qds)

    forward = simulate

    def fit(self, q_ref: Tensor, q: Tensor, dt: float | Tensor, n_iter: int = 20,
            lr: float = 1.0) -> FitHistory:
        """Fit the learnable parameters to observed executions (the self-model's capture).

        Minimises ``mean |simulate(q_ref, dt, q0=q[:, 0]) - q|^2`` over the stored executions by
        L-BFGS on the (log-)parameters (:func:`~torchmi.robot.control.fit_execution`, shared
        with :meth:`ArmDynamics.fit`).

        Args:
            q_ref: ``(N, T, n)`` joint references that were sent; ``q``: ``(N, T, n)`` what was
                executed (from rest); ``dt`` as in :meth:`simulate`.
            n_iter: L-BFGS iterations; lr: its step size.

        Returns:
            a :class:`FitHistory` (``loss`` in rad^2, ``rmse`` in rad per evaluation, the last
            entry the best iterate, which the module keeps); also ``self.history``.
        """
        return fit_execution(self, q_ref, q, dt, n_iter, lr)


def nominal_serial_body(arm: SerialArm, learn: Sequence[str] = ("masses", "friction",
                                                                "armature", "delay"),
                        **kwargs) -> SerialDynamics:
    """The robot's first guess of its own body before any execution was observed: the URDF's
    link inertials but every mass 20 % light (cables, drives and payload left out), light
    viscous friction (0.1 N m s/rad, no Coulomb), half the drives' reflected inertia and 20 ms
    latency; the servo's gains and limits are the robot's own settings. For a 7-joint arm
    these are :func:`iiwa_servo` and :data:`IIWA_ARMATURE`; other arms pass ``servo`` and
    ``armature``. ``learn`` names what :meth:`SerialDynamics.fit` may change; ``kwargs``
    override any guess (constructor arguments)."""
    if not isinstance(arm, SerialArm):
        raise TypeError(f"arm: expected a tm.SerialArm, got {type(arm).__name__}")
    masses = chain_inertials(arm.urdf, arm.end_link)["mass"] * 0.8
    guess: dict = {"masses": masses, "viscous": 0.1, "coulomb": 0.0}
    if arm.n_joints == 7:
        guess |= {"armature": [0.5 * a for a in IIWA_ARMATURE], "servo": iiwa_servo(delay=0.02)}
    return SerialDynamics(arm, learn=learn, **(guess | kwargs))


__all__ = ["IIWA_ARMATURE", "SerialDynamics", "iiwa_servo", "nominal_serial_body"]
