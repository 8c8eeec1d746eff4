"""torchmi.tasks: the ball-catching task, its differentiable episode and its scenes."""

from .catching import CatchInfo, CatchingTask
from .episode import SmoothEpisode, catch_reward, reach_violation, smooth_episode
from .scene import catching_momp, default_arm, obstacle_scene

__all__ = ["CatchInfo", "CatchingTask", "SmoothEpisode", "catch_reward", "catching_momp",
           "default_arm", "obstacle_scene", "reach_violation", "smooth_episode"]
