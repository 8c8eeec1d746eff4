"""A MuJoCo physical world for a 3-D serial arm (the shipped KUKA iiwa MJCF) with a thrown ball.

:class:`SerialMujocoWorld` loads the arm's MJCF (default: the shipped mesh-free
``kuka_iiwa.xml``), adds what a real arm has and the MJCF lacks -- the drives' reflected inertia
(``armature``), one position servo per joint with gravity compensation routed through it and the
joint torque limits -- and runs it with MuJoCo's own integrator (``implicitfast``), many
trajectories per call (``mujoco.rollout``). Throws fly a separate free ball with MuJoCo's fluid
drag. The servo law is torchmi's :class:`~torchmi.JointServo` (delayed, speed-limited set-points,
saturated PD + gravity), so :class:`~torchmi.SerialDynamics` is the same body in torch; the robot
never reads the engine's parameters.

``import mujoco`` happens only in the constructor.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from .._validation import check_int, check_positive
from ..robot import JointServo, SerialArm, robot_path
from ..robot.serial_dynamics import IIWA_ARMATURE, iiwa_servo
from ..world import AimedRelease, BallTrajectories
from .mujoco import ServoDrivenArm, _import_mujoco, _Rollouts, ball_mjcf


def servo_mjcf(mjcf: str, servo: JointServo, armature: Sequence[float], timestep: float,
               gravity: float) -> str:
    """The arm's MJCF with the servo: ``timestep``, ``implicitfast``, gravity along -z, joint
    ``armature``, and per hinge one affine actuator ``force = K_p ctrl - K_p q - K_d q'`` (so
    ``ctrl = r + (K_d / K_p) r'`` is the PD law) with gravity compensation through the actuator
    (``actuatorgravcomp``) and ``actuatorfrcrange`` = the torque limit, which then clips PD plus
    gravity as :class:`JointServo` does. Contacts are disabled (the catch is judged by geometry).
    """
    root = ET.fromstring(mjcf)
    option = root.find("option")
    if option is None:
        option = ET.Element("option")
        root.insert(0, option)
    option.set("timestep", repr(float(timestep)))
    option.set("integrator", "implicitfast")
    option.set("gravity", f"0 0 {-gravity!r}")
    flag = option.find("flag")
    if flag is None:
        flag = ET.SubElement(option, "flag")
    flag.set("contact", "disable")
    joints = [j for j in root.iter("joint") if j.get("type", "hinge") == "hinge"]
    if len(joints) != servo.n_joints:
        raise ValueError(f"mjcf: has {len(joints)} hinge joints, the servo drives "
                         f"{servo.n_joints}")
    kp, kd = servo.kp.tolist(), servo.kd.tolist()
    lim = servo.torque_limit.tolist()
    for body in root.iter("body"):
        body.set("gravcomp", "1")
    actuators = root.find("actuator")
    if actuators is None:
        actuators = ET.SubElement(root, "actuator")
    for i, joint in enumerate(joints):
        joint.set("armature", repr(float(armature[i])))
        joint.set("actuatorfrclimited", "true")
        joint.set("actuatorfrcrange", f"{-lim[i]!r} {lim[i]!r}")
        joint.set("actuatorgravcomp", "true")
        ET.SubElement(actuators, "general", joint=joint.get("name"), gaintype="fixed",
                      gainprm=repr(kp[i]), biastype="affine",
                      biasprm=f"0 {-kp[i]!r} {-kd[i]!r}")
    return ET.tostring(root, encoding="unicode")


class MujocoSerialArm(ServoDrivenArm):
    """The serial arm of an MJCF ``xml`` (with its servos, :func:`servo_mjcf`) in MuJoCo,
    executing joint references like :meth:`SerialDynamics.simulate`; PD, gravity compensation,
    torque limits, damping and the rigid-body dynamics are MuJoCo's."""


def iiwa_release() -> AimedRelease:
    """Throws towards the iiwa: released 2.5-3.5 m away at 0.8-1.6 m height, aimed (drag-free)
    at points of the plane ``y = 0`` 0.45-0.8 m from the base at 30-100 deg elevation, in
    0.6-1.0 s; the flights pass through the arm's workspace (reach ~0.9 m from the shoulder)."""
    return AimedRelease(radius_range=(0.45, 0.8), angle_range_deg=(30.0, 100.0))


class SerialMujocoWorld:
    """The physical world in MuJoCo for a 3-D arm: ``throw(n)`` flies balls, ``body`` executes.

    Args:
        arm: the kinematics the task plans with (default :meth:`SerialArm.iiwa`).
        mjcf: the arm's MJCF (a path or XML text; default: the shipped ``kuka_iiwa.xml``), its
            hinge joints in the same order as ``arm``'s.
        servo: a :class:`JointServo` or its keyword arguments (default :func:`iiwa_servo`).
        armature: ``(n,)`` drive inertia added in MuJoCo (default :data:`IIWA_ARMATURE`).
        release: release distribution (default :func:`iiwa_release`).
        dt, duration, noise_std: sampling, length and capture noise of the flights.
        ball_mass, ball_radius, air_density, air_viscosity, gravity: the ball and the air.
        ball_timestep: MuJoCo step of the flights; arm_timestep: of the arm (default the servo's
            ``control_dt``).
        dtype, device: of the returned tensors.

    Raises:
        ImportError: MuJoCo is not installed.
    """

    def __init__(self, arm: SerialArm | None = None, mjcf: str | os.PathLike | None = None,
                 servo: JointServo | dict | None = None,
                 armature: Sequence[float] | None = None, release: AimedRelease | None = None,
                 dt: float = 0.01, duration: float = 1.5, noise_std: float = 0.001,
                 ball_mass: float = 0.057, ball_radius: float = 0.033,
                 air_density: float = 1.2, air_viscosity: float = 1.8e-5,
                 gravity: float = 9.81, ball_timestep: float = 0.005,
                 arm_timestep: float | None = None, dtype: torch.dtype | None = None,
                 device: torch.device | str | None = None) -> None:
        mujoco = _import_mujoco()
        self.arm = SerialArm.iiwa() if arm is None else arm
        if not isinstance(self.arm, SerialArm):
            raise TypeError(f"arm: expected a tm.SerialArm, got {type(self.arm).__name__}")
        n = self.arm.n_joints
        if mjcf is None:
            text = robot_path("kuka_iiwa.xml").read_text()
        elif isinstance(mjcf, str) and mjcf.lstrip().startswith("<"):
            text = mjcf
        else:
            path = Path(mjcf)
            if not path.is_file():
                raise FileNotFoundError(f"mjcf: {str(path)!r} is neither MJCF text nor a file")
            text = path.read_text()
        if servo is None:
            servo = iiwa_servo()
        if isinstance(servo, dict):
            servo = JointServo(n, **{"dtype": torch.float64, **servo})
        if not isinstance(servo, JointServo) or servo.n_joints != n:
            raise ValueError(f"servo: expected a tm.JointServo for {n} joints (or its kwargs)")
        armature = IIWA_ARMATURE if armature is None else tuple(float(a) for a in armature)
        if len(armature) != n:
            raise ValueError(f"armature: expected {n} values, got {len(armature)}")
        self.servo = servo
        self.release = iiwa_release() if release is None else release
        self.dt = check_positive(dt, "dt")
        self.duration = check_positive(duration, "duration")
        self.noise_std = check_positive(noise_std, "noise_std", allow_zero=True)
        self.ball_timestep = check_positive(ball_timestep, "ball_timestep")
        self.substeps = check_int(round(self.dt / self.ball_timestep), "dt / ball_timestep")
        if abs(self.substeps * self.ball_timestep - self.dt) > 1e-9:
            raise ValueError(f"dt: expected a multiple of ball_timestep {self.ball_timestep}, "
                             f"got {dt}")
        g = check_positive(gravity, "gravity")
        self.gravity = torch.tensor([0.0, 0.0, -g], dtype=dtype, device=device)
        self.ball_xml = ball_mjcf(self.ball_timestep, check_positive(ball_mass, "ball_mass"),
                                  check_positive(ball_radius, "ball_radius"),
                                  check_positive(air_density, "air_density", allow_zero=True),
                                  check_positive(air_viscosity, "air_viscosity",
                                                 allow_zero=True), g)
        self._ball = _Rollouts(mujoco, self.ball_xml)
        step = servo.control_dt if arm_timestep is None else check_positive(arm_timestep,
                                                                            "arm_timestep")
        self.body = MujocoSerialArm(mujoco, servo_mjcf(text, servo, armature, step, g), servo,
                                    step)

    @property
    def n_steps(self) -> int:
        """Samples per flight: ``round(duration / dt) + 1``."""
        return int(round(self.duration / self.dt)) + 1

    def throw(self, n: int, generator: torch.Generator | None = None) -> BallTrajectories:
        """Throw ``n`` balls in MuJoCo: ``t (T,)``, noisy ``pos (n, T, 3)``, true ``vel``."""
        check_int(n, "n")
        state0 = self.release.sample(n, self.gravity, generator=generator)      # (n, 6)
        s = state0.detach().cpu().double().numpy()
        qpos0 = np.concatenate([s[:, :3], np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))], 1)
        qvel0 = np.concatenate([s[:, 3:], np.zeros((n, 3))], 1)
        qpos, qvel = self._ball.run(qpos0, qvel0, (self.n_steps - 1) * self.substeps)
        like = {"dtype": state0.dtype, "device": state0.device}
        k = self.substeps
        pos = torch.cat([state0[:, None, :3], torch.as_tensor(qpos[:, k - 1::k, :3], **like)], 1)
        vel = torch.cat([state0[:, None, 3:], torch.as_tensor(qvel[:, k - 1::k, :3], **like)], 1)
        if self.noise_std > 0:
            pos = pos + self.noise_std * torch.randn(pos.shape, generator=generator, **like)
        t = torch.arange(self.n_steps, **like) * self.dt
        return BallTrajectories(t, pos, vel=vel)
