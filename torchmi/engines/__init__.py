"""torchmi.engines: adapters to independent physics engines (optional extras).

:class:`MujocoWorld` and :class:`SerialMujocoWorld` (extra ``mujoco``) import MuJoCo only when
they are constructed, so torchmi's own code never loads it on import.
"""

from .mujoco import MujocoArm, MujocoWorld, arm_mjcf, ball_mjcf
from .mujoco_serial import MujocoSerialArm, SerialMujocoWorld, iiwa_release, servo_mjcf

__all__ = ["MujocoArm", "MujocoWorld", "arm_mjcf", "ball_mjcf",
           "MujocoSerialArm", "SerialMujocoWorld", "iiwa_release", "servo_mjcf"]
