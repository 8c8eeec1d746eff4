"""torchmi.moe: gated mixture of linear experts, fitted by EM or gradient descent (seed §2.3, §5.2).

``torchmi.moe.datasets`` holds the synthetic data of the seed's experiment and the benchmark.
"""

from . import datasets
from .mixture import MixtureOfExperts

__all__ = ["MixtureOfExperts"]
