"""torchmi.momp: mixture of movement primitives (Muelling et al. 2010) learned with PoWER."""

from .mixture import MoMP, MoMPPlan
from .power import PoWERMemory

__all__ = ["MoMP", "MoMPPlan", "PoWERMemory"]
