"""torchmi.robot: arms (planar, any URDF chain), inverse kinematics, obstacles, collision checking
and path length."""

from .collision import clearance, collides, collision_penalty, path_length
from .control import JointServo, track
from .dynamics import ArmDynamics, JointResidual, nominal_body
from .ik import dls_ik
from .obstacles import Box, Circle, Obstacle
from .obstacles3d import Cuboid, Sphere
from .planar import PlanarArm
from .serial import SerialArm, robot_path
from .serial_dynamics import IIWA_ARMATURE, SerialDynamics, iiwa_servo

__all__ = ["Box", "Circle", "Obstacle", "PlanarArm", "SerialArm", "clearance", "collides",
           "collision_penalty", "path_length",
           "ArmDynamics",
           "JointResidual",
           "JointServo",
           "track",
           "nominal_body",
           "Sphere", "Cuboid", "dls_ik", "robot_path",
           "SerialDynamics",
           "iiwa_servo",
           "IIWA_ARMATURE"]
