"""torchmi.robot: arms, inverse kinematics, obstacles, collision checking and path length."""

from .collision import clearance, collides, collision_penalty, path_length
from .control import JointServo, track
from .dynamics import ArmDynamics, nominal_body
from .obstacles import Box, Circle, Obstacle
from .planar import PlanarArm
from .serial import SerialArm

__all__ = ["Box", "Circle", "Obstacle", "PlanarArm", "SerialArm", "clearance", "collides",
           "collision_penalty", "path_length",
           "ArmDynamics",
           "JointServo",
           "track",
           "nominal_body"]
