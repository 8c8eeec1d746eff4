"""torchmi: robot motor-skill learning with mental training, in PyTorch.

``import torchmi as tm`` gives the whole public API (see DESIGN.md); each subpackage can also be
imported on its own (``torchmi.dmp`` never loads Lightning).
"""

from . import errors
from .dmp import *
from .engines import *
from .history import FitHistory
from .io import load, save
from .moe import *
from .momp import *
from .robot import *
from .tasks import *
from .training import *
from .world import *

__version__ = "0.1.0"
