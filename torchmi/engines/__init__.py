"""torchmi.engines: adapters to independent physics engines (optional extras).

:class:`SerialMujocoWorld` (MuJoCo) imports MuJoCo only when it is constructed, so
``import torchmi`` never loads it.
"""

from .mujoco_serial import MujocoSerialArm, SerialMujocoWorld, iiwa_release, servo_mjcf

__all__ = ["MujocoSerialArm", "SerialMujocoWorld", "iiwa_release", "servo_mjcf"]
