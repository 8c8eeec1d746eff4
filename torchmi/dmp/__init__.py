"""torchmi.dmp: dynamic movement primitives (discrete and rhythmic), batched and differentiable.

Depends only on torch and torchmi's shared files (never on Lightning).
"""

from . import examples, quaternion
from .basis import GaussianBasis, VonMisesBasis
from .cartesian import CartesianDMP, PoseTrajectory
from .coupling import ArmObstacleAvoidance, ObstacleAvoidance
from .dmp import DMP, similarity
from .final_velocity import FinalVelocityDMP
from .phase import ExponentialPhase, SchaalPhase
from .prodmp import ProDMP
from .promp import ProMP, blend
from .rhythmic import RhythmicDMP
from .trajectory import Trajectory

__all__ = ["DMP", "RhythmicDMP", "Trajectory", "ExponentialPhase", "SchaalPhase",
           "GaussianBasis", "VonMisesBasis", "similarity",
           "CartesianDMP",
           "PoseTrajectory",
           "ObstacleAvoidance",
           "ArmObstacleAvoidance",
           "ProMP",
           "ProDMP",
           "FinalVelocityDMP",
           "blend"]
