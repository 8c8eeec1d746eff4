"""torchmi.tasks: the ball-catching task and its scenes."""

from .catching import CatchInfo, CatchingTask, catch_reward
from .scene import catching_momp, default_arm, obstacle_scene

__all__ = ["CatchInfo", "CatchingTask", "catching_momp", "default_arm", "obstacle_scene",
           "catch_reward"]
