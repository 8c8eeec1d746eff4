"""An independent physical world: the ball and the arm simulated by MuJoCo.

:class:`MujocoWorld` builds two MJCF models from torchmi's description of the scene -- a free
ball with MuJoCo's fluid drag (ellipsoid model, air density and viscosity) and the planar arm
with its link masses, inertias, joint damping and dry friction, gravity-compensated position
actuators and joint torque limits -- and runs them with MuJoCo's own integrators, many
trajectories per call (``mujoco.rollout``). The robot never reads the engine's parameters: it
learns its world model from the flights and its body model from the executions.

``import mujoco`` happens only in the constructor, so torchmi never needs the package otherwise.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from .._validation import as_tensor, check_finite, check_int, check_positive
from ..robot import ArmDynamics, JointServo, PlanarArm
from ..robot.control import check_reference
from ..world import AimedRelease, BallTrajectories


def _import_mujoco():
    try:
        import mujoco
        import mujoco.rollout  # noqa: F401  (the batched rollouts)
    except ImportError as exc:  # pragma: no cover - exercised where mujoco is missing
        raise ImportError("tm.MujocoWorld and tm.SerialMujocoWorld need MuJoCo: install the "
                          "extra with `pip install torchmi[mujoco]` (or `pip install "
                          "'mujoco>=4.0,<4.1'`)"
                          ) from exc
    return mujoco


def arm_mjcf(dynamics: ArmDynamics, timestep: float) -> str:
    """MJCF of the planar arm of ``dynamics`` (same frames as :func:`torchmi.robot.planar_urdf`).

    Hinges about world -y, links along their local x axis; each link's inertial has the mass,
    the centre of mass and (about the hinge axis) the inertia of ``dynamics``; joint damping =
    viscous friction, ``frictionloss`` = Coulomb friction (MuJoCo's dry-friction constraint);
    one affine actuator per joint, ``force = K_p ctrl - K_p q - K_d q'``, so that
    ``ctrl = r + (K_d / K_p) r'`` gives the servo law; gravity compensation is routed through the
    actuators (``actuatorgravcomp``) so that the joint torque limit (``actuatorfrcrange``) clips
    PD plus gravity, as :class:`torchmi.JointServo` does.
    """
    arm = dynamics.arm
    def values(t: Tensor) -> list[float]:
        return t.detach().double().cpu().tolist()

    lengths, base = values(arm.link_lengths), values(arm.base)
    masses, com, inertia = values(dynamics.masses), values(dynamics.com), values(dynamics.inertias)
    visc, coul = values(dynamics.viscous), values(dynamics.coulomb)
    servo = dynamics.servo
    kp, kd, lim = values(servo.kp), values(servo.kd), values(servo.torque_limit)
    n = len(lengths)
    parts = [f'<mujoco model="planar_arm"><option timestep="{timestep!r}" '
             f'gravity="0 0 {-dynamics.gravity!r}" integrator="Euler">'
             '<flag contact="disable" warmstart="disable"/></option>',
             '<default><geom contype="0" conaffinity="0" mass="0"/></default><worldbody>']
    for i in range(n):
        pos = f"{base[0]!r} 0 {base[1]!r}" if i == 0 else f"{lengths[i - 1]!r} 0 0"
        parts.append(
            f'<body name="link_{i + 1}" pos="{pos}" gravcomp="1">'
            f'<joint name="joint_{i + 1}" type="hinge" axis="0 -1 0" damping="{visc[i]!r}" '
            f'frictionloss="{coul[i]!r}" actuatorfrclimited="true" '
            f'actuatorfrcrange="{-lim[i]!r} {lim[i]!r}" actuatorgravcomp="true"/>'
            f'<inertial pos="{com[i]!r} 0 0" mass="{masses[i]!r}" '
            f'diaginertia="{inertia[i]!r} {inertia[i]!r} {inertia[i]!r}"/>'
            f'<geom type="capsule" fromto="0 0 0 {lengths[i]!r} 0 0" size="0.03"/>')
    parts.append("</body>" * n + "</worldbody><actuator>")
    for i in range(n):
        parts.append(f'<general joint="joint_{i + 1}" gaintype="fixed" gainprm="{kp[i]!r}" '
                     f'biastype="affine" biasprm="0 {-kp[i]!r} {-kd[i]!r}"/>')
    parts.append("</actuator></mujoco>")
    return "".join(parts)


def ball_mjcf(timestep: float, mass: float, radius: float, density: float, viscosity: float,
              gravity: float) -> str:
    """MJCF of a free ball with MuJoCo's ellipsoid fluid model (quadratic and viscous drag)."""
    return (f'<mujoco model="ball"><option timestep="{timestep!r}" density="{density!r}" '
            f'viscosity="{viscosity!r}" gravity="0 0 {-gravity!r}" integrator="RK4">'
            '<flag contact="disable" constraint="disable" actuation="disable"/></option>'
            '<worldbody><body name="ball"><freejoint/>'
            f'<geom type="sphere" size="{radius!r}" mass="{mass!r}" fluidshape="ellipsoid" '
            'contype="0" conaffinity="0"/></body></worldbody></mujoco>')


class _Rollouts:
    """One MuJoCo model run open-loop over a batch: states ``(B, S, nq + nv)`` after each step."""

    def __init__(self, mujoco, xml: str):
        self.mujoco = mujoco
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        size = mujoco.mj_stateSize(self.model, self.spec)
        # where qpos and qvel sit in a full-physics state vector (probed once)
        nq, nv = self.model.nq, self.model.nv
        self.data.qpos[:] = np.arange(1, nq + 1) * 1e3 + 0.5
        self.data.qvel[:] = -np.arange(1, nv + 1) * 1e3 - 0.5
        probe = np.empty(size)
        mujoco.mj_getState(self.model, self.data, probe, self.spec)
        self.iq = np.array([int(np.flatnonzero(probe == v)[0]) for v in self.data.qpos])
        self.iv = np.array([int(np.flatnonzero(probe == v)[0]) for v in self.data.qvel])
        mujoco.mj_resetData(self.model, self.data)
        self.template = np.empty(size)
        mujoco.mj_getState(self.model, self.data, self.template, self.spec)

    def run(self, qpos: np.ndarray, qvel: np.ndarray, nstep: int,
            control: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Roll out from ``qpos (B, nq)``, ``qvel (B, nv)`` for ``nstep`` steps.

        Returns ``qpos (B, nstep, nq)`` and ``qvel (B, nstep, nv)`` after each step."""
        state0 = np.repeat(self.template[None], qpos.shape[0], 0)
        state0[:, self.iq], state0[:, self.iv] = qpos, qvel
        state, _ = self.mujoco.rollout.rollout(self.model, self.data, state0, control,
                                               nstep=nstep)
        return state[..., self.iq], state[..., self.iv]


class ServoDrivenArm:
    """An arm in MuJoCo (its MJCF ``xml``, one position servo per joint), executing joint
    references like :meth:`ArmDynamics.simulate` / :meth:`SerialDynamics.simulate`.

    The servo's set-point stream (delayed reference, speed limit, ``ctrl = r + (K_d/K_p) r'``) is
    computed here in torch on MuJoCo's fixed control ticks (``timestep``); PD, gravity
    compensation, torque limits, friction and the rigid-body dynamics are MuJoCo's. Not
    differentiable (a physical arm).
    """

    def __init__(self, mujoco, xml: str, servo: JointServo, timestep: float) -> None:
        self.servo = servo
        self.timestep = float(timestep)
        self.xml = xml
        self._sim = _Rollouts(mujoco, xml)
        self.n_joints = servo.n_joints

    def simulate(self, q_ref: Tensor, dt: float | Tensor, q0: Tensor | None = None,
                 qd0: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Executed ``q, qd (..., T, n)`` for a reference ``q_ref (..., T, n)`` sampled every
        ``dt`` (a float or per trajectory), from ``q0`` (default ``q_ref[..., 0, :]``) and
        ``qd0`` (default rest); MuJoCo's ticks are interpolated linearly onto the reference
        samples."""
        n = self.n_joints
        q_ref, dt, batch = check_reference(q_ref, dt, n)
        T = q_ref.shape[-2]
        ref = q_ref.detach().expand(*batch, T, n).reshape(-1, T, n)
        dt = dt.detach().expand(batch).reshape(-1)
        h = self.timestep
        nstep = max(1, math.ceil(float(dt.max()) * (T - 1) / h - 1e-9))
        with torch.no_grad():
            ticks = torch.arange(nstep, dtype=ref.dtype, device=ref.device) * h
            target = _interp(ref, (ticks - self.servo.delay.to(ref)) / dt[:, None])
            hv = torch.full_like(dt, h)
            r = target[:, 0]
            gain = (self.servo.kd / self.servo.kp).to(ref)
            ctrl = []
            for j in range(nstep):  # the drive's set-point recurrence, sequential in time
                r_new = self.servo.slew(r, target[:, j], hv)
                ctrl.append(r_new + gain * (r_new - r) / h)
                r = r_new
            ctrl = torch.stack(ctrl, 1)
        first = ref[:, 0] if q0 is None else as_tensor(q0, "q0").to(ref).expand(*batch, n)
        first = first.reshape(-1, n)
        vel = (torch.zeros_like(first) if qd0 is None
               else as_tensor(qd0, "qd0").to(ref).expand(*batch, n).reshape(-1, n))
        check_finite(first, "q0")
        check_finite(vel, "qd0")
        qpos, qvel = self._sim.run(first.cpu().double().numpy(), vel.cpu().double().numpy(),
                                   nstep, ctrl.cpu().double().numpy())
        like = {"dtype": ref.dtype, "device": ref.device}
        qs = torch.cat([first[:, None], torch.as_tensor(qpos, **like)], 1)     # (B, nstep+1, n)
        qds = torch.cat([vel[:, None], torch.as_tensor(qvel, **like)], 1)
        at = torch.arange(T, **like) * dt[:, None] / h                        # (B, T) in ticks
        return _interp(qs, at).reshape(*batch, T, n), _interp(qds, at).reshape(*batch, T, n)


class MujocoArm(ServoDrivenArm):
    """The planar arm ``dynamics`` (its links, masses, friction and servo) built in MuJoCo."""

    def __init__(self, mujoco, dynamics: ArmDynamics, timestep: float):
        self.dynamics = dynamics
        super().__init__(mujoco, arm_mjcf(dynamics, float(timestep)), dynamics.servo, timestep)


def _interp(y: Tensor, index: Tensor) -> Tensor:
    """``y (B, S, D)`` at fractional indices ``index (B, K)`` (clamped), linear: ``(B, K, D)``."""
    S = y.shape[1]
    u = index.clamp(0, S - 1)
    lo = u.floor().long().clamp(max=max(S - 2, 0))
    frac = (u - lo.to(u))[..., None]
    idx = lo[..., None].expand(*lo.shape, y.shape[-1])
    a = y.gather(1, idx)
    if S == 1:
        return a
    return a + frac * (y.gather(1, idx + 1) - a)


class MujocoWorld:
    """The physical world in MuJoCo: ``throw(n)`` flies balls, ``body`` executes the arm.

    Throws use :class:`torchmi.AimedRelease` (the same release distribution as
    :class:`torchmi.BallPhysics`); the flight is MuJoCo's: a 57 g, 3.3 cm ball in air (density
    1.2 kg/m^3, viscosity 1.8e-5 Pa s, ellipsoid fluid model), RK4 at ``ball_timestep``, sampled
    every ``dt`` with Gaussian capture noise ``noise_std``. ``body`` is the arm in MuJoCo
    (:class:`MujocoArm`), built from ``dynamics`` (default: ``tm.ArmDynamics(arm)``), so a
    ``tm.CatchingTask(arm, world)`` executes through it without being told.

    Args:
        arm: the planar arm (default: :func:`torchmi.default_arm`).
        dynamics: the physical arm's masses, friction and servo (an :class:`ArmDynamics`).
        release: release distribution (default :class:`AimedRelease`).
        dt, duration, noise_std: sampling, length and capture noise of the flights.
        ball_mass, ball_radius, air_density, air_viscosity, gravity: the ball and the air.
        ball_timestep: MuJoCo step of the flights; arm_timestep: of the arm (its control tick;
            default the servo's ``control_dt``).
        dtype, device: of the returned tensors.

    Raises:
        ImportError: MuJoCo is not installed (names the ``mujoco`` extra).
    """

    def __init__(self, arm: PlanarArm | None = None, dynamics: ArmDynamics | None = None,
                 release: AimedRelease | None = None, dt: float = 0.01,
                 duration: float = 1.5, noise_std: float = 0.001, ball_mass: float = 0.057,
                 ball_radius: float = 0.033, air_density: float = 1.2,
                 air_viscosity: float = 1.8e-5, gravity: float = 9.81,
                 ball_timestep: float = 0.01, arm_timestep: float | None = None,
                 dtype: torch.dtype | None = None, device: torch.device | str | None = None):
        mujoco = _import_mujoco()
        if arm is None:
            from ..tasks import default_arm  # the tasks layer: only when defaulting
            arm = default_arm()
        if dynamics is None:
            dynamics = ArmDynamics(arm, gravity=gravity)
        elif not isinstance(dynamics, ArmDynamics):
            raise TypeError(f"dynamics: expected a tm.ArmDynamics, got {type(dynamics).__name__}")
        self.arm, self.dynamics = arm, dynamics
        self.release = AimedRelease() if release is None else release
        self.dt = check_positive(dt, "dt")
        self.duration = check_positive(duration, "duration")
        self.noise_std = check_positive(noise_std, "noise_std", allow_zero=True)
        self.ball_timestep = check_positive(ball_timestep, "ball_timestep")
        self.substeps = check_int(round(self.dt / self.ball_timestep), "dt / ball_timestep")
        if abs(self.substeps * self.ball_timestep - self.dt) > 1e-9:
            raise ValueError(f"dt: expected a multiple of ball_timestep {self.ball_timestep}, "
                             f"got {dt}")
        self.gravity = torch.tensor([0.0, 0.0, -check_positive(gravity, "gravity")],
                                    dtype=dtype, device=device)
        self.ball_xml = ball_mjcf(self.ball_timestep, check_positive(ball_mass, "ball_mass"),
                                  check_positive(ball_radius, "ball_radius"),
                                  check_positive(air_density, "air_density", allow_zero=True),
                                  check_positive(air_viscosity, "air_viscosity",
                                                 allow_zero=True), gravity)
        self._ball = _Rollouts(mujoco, self.ball_xml)
        self.body = MujocoArm(mujoco, dynamics, dynamics.servo.control_dt if arm_timestep is None
                              else check_positive(arm_timestep, "arm_timestep"))

    @property
    def n_steps(self) -> int:
        """Samples per flight: ``round(duration / dt) + 1``."""
        return int(round(self.duration / self.dt)) + 1

    def throw(self, n: int, generator: torch.Generator | None = None) -> BallTrajectories:
        """Throw ``n`` balls in MuJoCo: ``t (T,)``, noisy ``pos (n, T, 3)``, true ``vel``."""
        check_int(n, "n")
        state0 = self.release.sample(n, self.gravity, generator=generator)      # (n, 6)
        s = state0.detach().cpu().double().numpy()
        quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        qpos0 = np.concatenate([s[:, :3], quat], 1)
        qvel0 = np.concatenate([s[:, 3:], np.zeros((n, 3))], 1)
        steps = (self.n_steps - 1) * self.substeps
        qpos, qvel = self._ball.run(qpos0, qvel0, steps)
        like = {"dtype": state0.dtype, "device": state0.device}
        pos = torch.cat([state0[:, None, :3], torch.as_tensor(
            qpos[:, self.substeps - 1::self.substeps, :3], **like)], 1)
        vel = torch.cat([state0[:, None, 3:], torch.as_tensor(
            qvel[:, self.substeps - 1::self.substeps, :3], **like)], 1)
        if self.noise_std > 0:
            pos = pos + self.noise_std * torch.randn(pos.shape, generator=generator, **like)
        t = torch.arange(self.n_steps, **like) * self.dt
        return BallTrajectories(t, pos, vel=vel)
