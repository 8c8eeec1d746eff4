"""torchmi.world: ball physics, recorded throws, ball regression, world models, imagination.

The physical world (:class:`BallPhysics`), recorded throws (:class:`BallTrajectories`,
:func:`load_throws`) and the imagined world (:class:`Imagination`) share one interface,
``throw(n, generator=None) -> BallTrajectories`` (DESIGN.md, thesis Fig. 4.5 vs 4.6).
"""

from .experiments import regression_curves
from .imagination import Imagination
from .io import jugglebot_throws, load_throws
from .model import WorldModel
from .physics import AimedRelease, BallPhysics
from .regression import BallRegression, CatchPoint, catch_point
from .trajectories import BallTrajectories

__all__ = ["AimedRelease", "BallPhysics", "BallRegression", "BallTrajectories", "CatchPoint",
           "Imagination", "WorldModel", "catch_point", "jugglebot_throws", "load_throws",
           "regression_curves"]
