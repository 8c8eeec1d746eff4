"""torchmi.momp: mixture of movement primitives (Muelling et al. 2010) learned with PoWER or by
gradient ascent on a differentiable return."""

from .gradient import GradientLearner
from .mixture import MoMP, MoMPPlan
from .power import PoWERMemory

__all__ = ["GradientLearner", "MoMP", "MoMPPlan", "PoWERMemory"]
