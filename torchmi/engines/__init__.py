"""torchmi.engines: adapters to independent physics engines (optional extras).

:class:`MujocoWorld` (extra ``mujoco``) imports MuJoCo only when it is constructed, so
``import torchmi`` never loads it.
"""

from .mujoco import MujocoArm, MujocoWorld, arm_mjcf, ball_mjcf

__all__ = ["MujocoArm", "MujocoWorld", "arm_mjcf", "ball_mjcf"]
