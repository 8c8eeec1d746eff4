"""torchmi.tasks: the ball-catching task, its differentiable episode and its scenes."""

from .catching import CatchInfo, CatchingTask
from .catching3d import SerialCatchingTask, serial_catching_momp
from .episode import SmoothEpisode, catch_reward, reach_violation, smooth_episode
from .scene import catching_momp, default_arm, obstacle_scene

__all__ = ["CatchInfo", "CatchingTask", "SmoothEpisode", "catch_reward", "catching_momp",
           "default_arm", "obstacle_scene", "reach_violation", "smooth_episode",
           "SerialCatchingTask", "serial_catching_momp"]
